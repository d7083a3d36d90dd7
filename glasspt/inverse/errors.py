"""The loop's estimate and its standard errors, from the averaged steps' own renders.

Each of the n averaged steps renders M of the K fitted pixels at its own point theta_i. The
estimate (:func:`pool`) is where the scores sum to zero. Pixel p's score is G_p = (K / (n M))
(Jbar_p^T sum_i r_ip + P_p sum_i (theta - theta_i)), over the d_p steps i that drew it: its
mean Jacobian over those steps times its residuals, each moved from its step's point to theta
along P_p, the pixel's noise-free J_p^T J_p (:func:`pixel_normals`: cross products of
distinct steps' Jacobians). The scores are linear in theta, with slope A = sum_p (K / (n M))
d_p P_p (the noise-free normal matrix of all K pixels where every step draws every pixel), so
the estimate is one step theta_0 - A^-1 sum_p G_p(theta_0) from the mean of the steps'
targets theta_0. Moving the
residuals along the other steps' Jacobians instead makes the slope Jbar_p times those
Jacobians, which squares their noise. Where a step draws a share of the pixels, each is drawn
by few steps, and ior's difference column is mostly noise, that slope's ior entry was 6.9
times A's on the bunny (1118 pixels drawn 512 at a time over 10 steps): the step overshot, and
iterating it diverged (0.024 off in ior where theta_0 was 0.001 off). (theta_0 itself is the
same estimate to first order but with each step's own Jacobian, whose noise enters times that
step's residuals.)
Pixels carry independent noise (the target's and each step's render noise;
a pixel's channels share their paths, so the pixel is the unit), so the covariance is the
sandwich

    A^-1 B A^-1,   B = (K / (n M))^2 sum_p G_p G_p^T / (1 - h_p)^2,

which holds the render noise of all the averaged steps once each and what they share (the
target's noise, the model's misfit) in full. Scores are made with the mean Jacobian, not each
step's: ior's difference column has heavy-tailed per-pixel noise (a few paths that change
structure across the difference step), and scores of single steps made the sandwich's own
scatter over seeds larger than the errors it estimates (measured on the tests' small scene:
ior s.e. from 0.004 to 0.046 over 8 seeds). h_p is the pixel's
leverage (:func:`leverage`): a pixel that holds much of an entry's information pulls the
estimate towards itself, so its residual at the estimate understates its noise (the HC3
correction of a least-squares sandwich; on scene1's coverage targets the largest leverage of
a single pixel is 0.05 to 0.54).

A must be the noise-free normal matrix: a column's own squared norm holds its noise too (for
ior's difference column about as much as its signal, on the photo bunny 25 times). Each pixel's
P_p is the mean of its Jacobian's products over every pair of renders that share no seed: of
distinct steps, and of a step's two independent halves of each difference column
(:func:`half_normals`). Each is unbiased, and a pixel drawn once has one such pair, so every
drawn pixel enters A and the leverages.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

MAX_LEVERAGE = 0.95  # a pixel's leverage is capped here, so that no score is scaled past 20x


@dataclass(frozen=True)
class Pooled:
    """The loop's estimate and its covariance (physical units, P entries)."""

    value: np.ndarray  # (P,)
    covariance: np.ndarray  # (P, P); NaN when no step was averaged


def pool(steps: dict, pixels_per_step: int, start: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> Pooled:
    """The estimate and its sandwich covariance from the n averaged steps' renders, stacked (see
    :func:`glasspt.inverse.loop.run_loop`): ``count`` (n, K) 1 where the step drew the pixel,
    ``r`` (n, K, C), ``jac`` (n, K, C, P) (0 where not drawn), ``theta`` (n, P) the step's
    point and ``normal`` (n, P, P).

    The estimate is ``start - A^-1 sum_p G_p(start)`` (module docstring; ``start``, physical,
    is the mean of the steps' targets), kept inside [``lo``, ``hi``]. With no averaged step the
    value is ``start`` and the covariance NaN."""
    n, k = steps["count"].shape
    start = np.asarray(start, np.float64)
    if n == 0:  # the loop never settled: no averaged step to estimate the errors from
        return Pooled(start, np.full((start.size, start.size), np.nan))
    share = k / min(pixels_per_step, k)
    normals = pixel_normals(steps)
    a_inv = np.linalg.pinv(normal_matrix(steps, share, normals))
    span = np.asarray(hi, np.float64) - np.asarray(lo, np.float64)
    step = a_inv @ scores(steps, share, start, normals).sum(axis=0)
    value = np.clip(start - step, lo + 1e-6 * span, hi - 1e-6 * span)
    g = scores(steps, share, value, normals) / (1.0 - leverage(steps, a_inv, normals))[:, None]
    return Pooled(value, a_inv @ (g.T @ g) @ a_inv)


def scores(steps: dict, share: float, theta_hat: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
    """(K, P) each pixel's score G_p at ``theta_hat``: its mean Jacobian times its residuals
    summed over the steps that drew it, each moved from its step's point to ``theta_hat``
    along the pixel's noise-free curvature ``normals`` ((K, P, P), :func:`pixel_normals` of
    ``steps`` when not given), times ``share / n``."""
    count, r, jac = steps["count"], steps["r"], steps["jac"]
    n = count.shape[0]
    drawn = count.sum(axis=0)
    jac_mean = jac.sum(axis=0) / np.maximum(drawn, 1.0)[:, None, None]
    moves = drawn[:, None] * theta_hat[None, :] - np.einsum("ik,ip->kp", count, steps["theta"])  # sum_i theta - theta_i
    normals = pixel_normals(steps) if normals is None else normals
    g = np.einsum("kcp,kc->kp", jac_mean, r.sum(axis=0)) + np.einsum("kpq,kq->kp", normals, moves)
    return g * (share / n)


def leverage(steps: dict, a_inv: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
    """(K,) each pixel's leverage h_p = sum_c J_pc A^-1 J_pc^T = trace(A^-1 P_p), at most
    MAX_LEVERAGE, from its noise-free normal P_p (:func:`pixel_normals`, computed when
    ``normals`` is not given): the noise of a difference column would raise a pixel's leverage,
    most where a firefly sits. The leverages of all K pixels sum to about the number of
    entries."""
    normals = pixel_normals(steps) if normals is None else normals
    return np.clip(np.einsum("kpq,pq->k", normals, a_inv), 0.0, MAX_LEVERAGE)


def pixel_normals(steps: dict) -> np.ndarray:
    """(K, P, P) each pixel's noise-free J_p^T J_p over its channels, 0 where no step drew it.

    With the steps' second differences (``jac2``, ``fd``; :func:`half_normals`) every pair of
    independent renders of the pixel enters, a step's own two halves included. Without them,
    the mean over pairs of distinct steps that drew it, or where one step drew it that step's
    own J_p^T J_p, noise included."""
    if "jac2" in steps:
        return half_normals(steps["count"], steps["jac"], steps["jac2"], np.asarray(steps["fd"][0], bool))
    return _distinct_pairs(steps, lambda x, y: np.einsum("...kcp,...kcq->...kpq", x, y))


def half_normals(count: np.ndarray, jac: np.ndarray, jac2: np.ndarray, fd: np.ndarray) -> np.ndarray:
    """(K, P, P) J_p^T J_p per pixel from all its independent renders, without any column's
    noise squared. ``count`` (n, K), ``jac`` and ``jac2`` (n, K, C, P) as the loop keeps them
    (0 where a step did not draw the pixel), ``fd`` (P,) the difference columns.

    A step's difference column is the mean of two differences from independent seeds, c_1
    (from the seed of the step's other columns, so its noise is correlated with theirs) and
    c_2 (``jac2``'s column): c_1 = 2 jac - jac2. A pixel drawn by d steps has 2d independent
    halves of each difference column and d draws of each other column. Each entry is the mean
    of its products over the pairs whose factors share no seed: for two difference columns
    all 2d (2d - 1) ordered pairs of distinct halves; for a difference column and another,
    the d (2d - 1) pairs other than a step's c_1 with its own column; for two other columns
    the d (d - 1) pairs of distinct steps (where d = 1, the step's own product: forward-mode
    columns carry little noise). Every such product is unbiased for the noise-free one. A
    step's own halves matter most where a step draws a small share of the pixels: at 512 of
    the photo bunny's 4397, pairs of distinct steps met in 1436 pixels, and ior's entry from
    those alone was a fourteenth of the steps' own (docs/fit.md, section 3)."""
    half_1 = np.where(fd, 2.0 * jac - jac2, jac)
    half_2 = np.where(fd, jac2, 0.0)
    form = lambda x, y: np.einsum("...kcp,...kcq->...kpq", x, y)  # noqa: E731
    halves, draws = (half_1 + half_2).sum(axis=0), jac.sum(axis=0)
    d = count.sum(axis=0)[:, None, None]
    both_fd = (form(halves, halves) - form(half_1, half_1).sum(axis=0) - form(half_2, half_2).sum(axis=0)) \
        / np.maximum(2.0 * d * (2.0 * d - 1.0), 1.0)
    fd_other = (form(halves, draws) - form(half_1, jac).sum(axis=0)) / np.maximum(d * (2.0 * d - 1.0), 1.0)
    own = form(jac, jac).sum(axis=0)
    neither = np.where(d >= 2, (form(draws, draws) - own) / np.maximum(d * (d - 1.0), 1.0), own)
    fd_p, fd_q = fd[:, None], fd[None, :]
    out = np.where(fd_p & fd_q, both_fd, np.where(fd_p, fd_other, np.where(fd_q, np.swapaxes(fd_other, 1, 2),
                                                                           neither)))
    return np.where(d >= 1, out, 0.0)


def normal_matrix(steps: dict, share: float, normals: np.ndarray | None = None) -> np.ndarray:
    """(P, P) the scores' noise-free slope in theta, an estimate of J^T J over all K pixels
    (module docstring): sum_p (share / n) d_p P_p. Without second differences (``jac2``) a
    pixel drawn once has only its noisy own P_p, so the sum runs over the pixels drawn twice
    or more, scaled up to all draws, or where none was, the steps' own normal matrices times
    ``share``. ``normals`` is :func:`pixel_normals` of ``steps``, computed when not given."""
    n = steps["count"].shape[0]
    drawn = steps["count"].sum(axis=0)
    if "jac2" not in steps and not (drawn >= 2).any():
        return steps["normal"].mean(axis=0) * share
    normals = pixel_normals(steps) if normals is None else normals
    if "jac2" in steps:
        return np.einsum("k,kpq->pq", drawn * (share / n), normals)
    twice = drawn >= 2
    weight = drawn[twice] * (share / n)
    return np.einsum("k,kpq->pq", weight, normals[twice]) * (drawn.sum() / drawn[twice].sum())


def _distinct_pairs(steps: dict, form: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> np.ndarray:
    """Per pixel, the mean of ``form(J_i, J_j)`` over ordered pairs of distinct steps i != j
    that drew it (the whole sum's form minus each step's own, over d (d - 1) pairs); where one
    step drew it, that step's own form (0 where none did). ``form`` maps two (..., K, C, P)
    Jacobians to (..., K, ...) per pixel."""
    jac, drawn = steps["jac"], steps["count"].sum(axis=0)
    total = jac.sum(axis=0)
    whole = form(total, total)
    own = form(jac, jac).sum(axis=0)
    d = drawn.reshape((-1,) + (1,) * (whole.ndim - 1))
    return np.where(d >= 2, (whole - own) / np.maximum(d * (d - 1.0), 1.0), own)
