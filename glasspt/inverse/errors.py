"""The loop's estimate and its standard errors, from the averaged steps' own renders.

Each of the n averaged steps renders M of the K fitted pixels at its own point theta_i. The
estimate (:func:`pool`) is the point where the scores sum to zero: with G_p =
Jbar_p^T sum_i r_ip, the sum over the steps i that drew pixel p of its residuals (moved from
the step's point to the estimate along the pixel's Jacobian), times its mean Jacobian over
those steps, it is theta - A^-1 (K / (n M)) sum_p G_p, with A the noise-free normal matrix of
all K pixels. (The mean of the steps' own targets, where the loop's point goes, is the same
to first order but with each step's own Jacobian, whose noise enters times that step's
residuals.) Pixels carry independent noise (the target's and each step's render noise;
a pixel's channels share their paths, so the pixel is the unit), so the covariance is the
sandwich

    A^-1 B A^-1,   B = (K / (n M))^2 sum_p G_p G_p^T / (1 - h_p)^2,

which holds the render noise of all the averaged steps once each and what they share (the
target's noise, the model's misfit) in full. Scores are made with the mean Jacobian, not each
step's: ior's difference column has heavy-tailed per-pixel noise (a few paths that change
structure across the difference step), and scores of single steps made the sandwich's own
scatter over seeds larger than the errors it estimates (measured on the tests' small scene:
ior s.e. from 0.004 to 0.046 over 8 seeds). The move to the estimate uses the mean of the
*other* steps' Jacobians of the pixel, so that no column's noise is squared. h_p is the pixel's
leverage (:func:`leverage`): a pixel that holds much of an entry's information pulls the
estimate towards itself, so its residual at the estimate understates its noise (the HC3
correction of a least-squares sandwich; on scene1's coverage targets the largest leverage of
a single pixel is 0.05 to 0.54).

A must be the noise-free normal matrix: a column's own squared norm holds its noise too (for
ior's difference column about as much as its signal). Each pixel drawn by two or more steps
contributes the mean of the cross products J_ip^T J_jp over pairs of distinct steps (each
unbiased; the steps' renders are independent); the sum over those pixels is scaled up to
all K (they are a random share of them). When no pixel was drawn twice (an object far larger than a step's
draw), the steps' own normal matrices are used, their difference diagonals from the halves'
cross products, scaled by K / M.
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

    The estimate is ``start - A^-1 sum_p G_p(start)``: the least-squares solution of every
    averaged step's residuals linearised along each pixel's mean Jacobian (``start``, physical,
    is where they are moved to first: the mean of the steps' targets), kept inside [``lo``,
    ``hi``]. A step's own target uses its own Jacobian, whose noise (ior's difference column
    carries about as much noise as signal) enters each target times the step's residuals; the
    mean Jacobian holds 1 / n of it. With no averaged step the value is ``start`` and the
    covariance NaN."""
    n, k = steps["count"].shape
    start = np.asarray(start, np.float64)
    if n == 0:  # the loop never settled: no averaged step to estimate the errors from
        return Pooled(start, np.full((start.size, start.size), np.nan))
    share = k / min(pixels_per_step, k)
    a_inv = np.linalg.pinv(normal_matrix(steps, share))
    value = start
    for _ in range(2):  # the moves use the other steps' Jacobians, so one step is not exact
        value = value - a_inv @ scores(steps, share, value).sum(axis=0)
    span = np.asarray(hi, np.float64) - np.asarray(lo, np.float64)
    value = np.clip(value, lo + 1e-6 * span, hi - 1e-6 * span)
    g = scores(steps, share, value) / (1.0 - leverage(steps, a_inv))[:, None]
    return Pooled(value, a_inv @ (g.T @ g) @ a_inv)


def scores(steps: dict, share: float, theta_hat: np.ndarray) -> np.ndarray:
    """(K, P) each pixel's score G_p at ``theta_hat``: its mean Jacobian times its residuals
    summed over the steps that drew it, moved to ``theta_hat`` along the other steps' mean
    Jacobian of the pixel (its own where no other step drew it), times ``share / n``."""
    count, r, jac = steps["count"], steps["r"], steps["jac"]
    n = count.shape[0]
    drawn = count.sum(axis=0)
    others = np.maximum(drawn[None, :] - count, 1.0)
    jac_others = (jac.sum(axis=0)[None] - jac) / others[..., None, None]  # (n, K, C, P)
    lone = (drawn[None, :] - count) < 1  # a pixel no other step drew: its own Jacobian
    jac_move = np.where(lone[..., None, None], jac, jac_others)
    moved = r + np.einsum("ikcp,ip->ikc", jac_move, theta_hat[None, :] - steps["theta"]) * count[..., None]
    jac_mean = jac.sum(axis=0) / np.maximum(drawn, 1.0)[:, None, None]
    return np.einsum("kcp,kc->kp", jac_mean, moved.sum(axis=0)) * (share / n)


def leverage(steps: dict, a_inv: np.ndarray) -> np.ndarray:
    """(K,) each pixel's leverage h_p = sum_c J_pc A^-1 J_pc^T, at most MAX_LEVERAGE: the mean
    over pairs of distinct steps where two or more drew the pixel (unbiased for the noise-free
    leverage, as A is: the noise of a difference column would raise a pixel's leverage, most
    where a firefly sits), its own where one did. The leverages of all K pixels sum to about
    the number of entries."""
    h = _distinct_pairs(steps, lambda x, y: np.einsum("...kcp,pq,...kcq->...k", x, a_inv, y))
    return np.clip(h, 0.0, MAX_LEVERAGE)


def normal_matrix(steps: dict, share: float) -> np.ndarray:
    """(P, P) noise-free estimate of J^T J over all K pixels (module docstring): the mean over
    pairs of distinct steps of every pixel drawn twice or more, scaled up to all K pixels; the
    steps' own normal matrices times ``share`` where no pixel was drawn twice."""
    drawn = steps["count"].sum(axis=0)
    twice = drawn >= 2
    if not twice.any():
        return steps["normal"].mean(axis=0) * share
    pairs = _distinct_pairs(steps, lambda x, y: np.einsum("...kcp,...kcq->...kpq", x, y))
    return pairs[twice].sum(axis=0) * (drawn.size / twice.sum())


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
