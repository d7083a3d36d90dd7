"""The loop's estimate and its standard errors, from the averaged steps' own renders.

Each of the n averaged steps renders M of the K fitted pixels at its own point theta_i. The
estimate (:func:`pooled_estimate`) is the point where the scores sum to zero: with G_p =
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

import numpy as np

MAX_LEVERAGE = 0.95  # a pixel's leverage is capped here, so that no score is scaled past 20x


def _scores(steps: dict, share: float, theta_hat: np.ndarray) -> np.ndarray:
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


def pooled_estimate(steps: dict, pixels_per_step: int, start: np.ndarray, lo: np.ndarray, hi: np.ndarray
                    ) -> np.ndarray:
    """(P,) the point whose scores sum to zero: ``start - A^-1 sum_p G_p(start)``, the
    least-squares solution of every averaged step's residuals linearised along each pixel's
    mean Jacobian (``start``, physical, is where they are moved to first: the mean of the
    steps' targets), kept inside [``lo``, ``hi``]. It is the estimator whose covariance
    :func:`sandwich_covariance` gives: a step's own target uses its own Jacobian, whose noise
    (ior's difference column carries about as much noise as signal) enters each target times
    the step's residuals; the mean Jacobian holds 1 / n of it. Returns ``start`` when no step
    was averaged."""
    n, k = steps["count"].shape
    if n == 0:
        return np.asarray(start, np.float64)
    share = k / min(pixels_per_step, k)
    a_inv = np.linalg.pinv(_normal_matrix(steps, share))
    value = np.asarray(start, np.float64)
    for _ in range(2):  # the moves use the other steps' Jacobians, so one step is not exact
        value = value - a_inv @ _scores(steps, share, value).sum(axis=0)
    span = np.asarray(hi, np.float64) - np.asarray(lo, np.float64)
    return np.clip(value, lo + 1e-6 * span, hi - 1e-6 * span)


def sandwich_covariance(steps: dict, pixels_per_step: int, theta_hat: np.ndarray) -> np.ndarray:
    """(P, P) covariance of the loop's estimate ``theta_hat`` from its n averaged steps'
    renders, stacked (see :func:`glasspt.inverse.loop.run_loop`; NaN when n = 0): ``count`` (n, K) 1 where
    the step drew the pixel, ``r`` (n, K, C), ``jac`` (n, K, C, P) (0 where not drawn),
    ``theta`` (n, P) the step's point and ``normal`` (n, P, P)."""
    n, k = steps["count"].shape
    if n == 0:  # the loop never settled: no averaged step to estimate the errors from
        return np.full((theta_hat.size, theta_hat.size), np.nan)
    share = k / min(pixels_per_step, k)
    a_inv = np.linalg.pinv(_normal_matrix(steps, share))
    g = _scores(steps, share, theta_hat) / (1.0 - leverage(steps, a_inv))[:, None]
    return a_inv @ (g.T @ g) @ a_inv


def leverage(steps: dict, a_inv: np.ndarray) -> np.ndarray:
    """(K,) each pixel's leverage h_p = sum_c J_pc A^-1 J_pc^T, at most MAX_LEVERAGE. A pixel
    drawn by two or more steps takes the mean of J_ip A^-1 J_jp^T over pairs of distinct steps
    (unbiased for the noise-free leverage, as A is: the noise of a difference column would
    raise a pixel's leverage, most where a firefly sits); a pixel drawn once, its own. The
    leverages of all K pixels sum to about the number of entries."""
    jac, count = steps["jac"], steps["count"]
    drawn = count.sum(axis=0)
    total = jac.sum(axis=0)
    own = np.einsum("ikcp,pq,ikcq->k", jac, a_inv, jac)
    whole = np.einsum("kcp,pq,kcq->k", total, a_inv, total)
    pairs = (whole - own) / np.maximum(drawn * (drawn - 1.0), 1.0)
    return np.clip(np.where(drawn >= 2, pairs, own), 0.0, MAX_LEVERAGE)


def _normal_matrix(steps: dict, share: float) -> np.ndarray:
    """(P, P) noise-free estimate of J^T J over all K pixels (module docstring)."""
    count, jac, normal = steps["count"], steps["jac"], steps["normal"]
    n, k = count.shape
    drawn = count.sum(axis=0)
    twice = drawn >= 2
    if not twice.any():
        return normal.mean(axis=0) * share
    total = jac.sum(axis=0)[twice]  # (K2, C, P)
    own = np.einsum("ikcp,ikcq->kpq", jac[:, twice], jac[:, twice])
    pairs = np.einsum("kcp,kcq->kpq", total, total) - own
    d = drawn[twice]
    a = np.sum(pairs / (d * (d - 1.0))[:, None, None], axis=0)
    return a * (k / twice.sum())
