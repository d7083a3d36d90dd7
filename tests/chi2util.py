"""Chi-square goodness of fit of a direction sampler against its pdf (as Mitsuba tests BSDFs).

Directions are binned on a (z, phi) grid over the whole sphere (uniform in z = cos theta, so
every bin has the same solid angle). The expected count of a bin is N times the integral of the
pdf over it, by a midpoint rule with sub x sub points per bin. Invalid samples (pdf 0) fall into
one extra cell whose expected count is N (1 - integral of the pdf). The pdf is discontinuous at
the critical angle, where a midpoint rule errs by up to 1/(2 sub) of a cut bin's mass: sub = 20
keeps that below the Poisson noise of the bins' counts. Bins with an expected count
under 5 are pooled, then Pearson's statistic is compared with the chi-square distribution.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats


def sphere_grid(nz: int, nphi: int, sub: int) -> tuple[np.ndarray, float]:
    """Midpoint directions (nz, nphi, sub*sub, 3) and the solid angle of each sub-cell."""
    zs = -1.0 + (np.arange(nz * sub) + 0.5) * (2.0 / (nz * sub))
    ph = (np.arange(nphi * sub) + 0.5) * (2.0 * math.pi / (nphi * sub))
    z, p = np.meshgrid(zs, ph, indexing="ij")
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    d = np.stack([r * np.cos(p), r * np.sin(p), z], -1)  # (nz*sub, nphi*sub, 3)
    d = d.reshape(nz, sub, nphi, sub, 3).transpose(0, 2, 1, 3, 4).reshape(nz, nphi, sub * sub, 3)
    domega = (2.0 / (nz * sub)) * (2.0 * math.pi / (nphi * sub))
    return d.astype(np.float32), domega


def bin_directions(dirs: np.ndarray, valid: np.ndarray, nz: int, nphi: int) -> np.ndarray:
    """Counts (nz*nphi + 1,): the grid bins, then the invalid cell."""
    z = np.clip(dirs[:, 2], -1.0, 1.0 - 1e-9)
    phi = np.mod(np.arctan2(dirs[:, 1], dirs[:, 0]), 2.0 * math.pi)
    iz = np.clip(((z + 1.0) * 0.5 * nz).astype(int), 0, nz - 1)
    ip = np.clip((phi / (2.0 * math.pi) * nphi).astype(int), 0, nphi - 1)
    idx = np.where(valid, iz * nphi + ip, nz * nphi)
    return np.bincount(idx, minlength=nz * nphi + 1).astype(np.float64)


def chi2_test(observed: np.ndarray, expected: np.ndarray, min_expected: float = 5.0) -> tuple[float, int, float]:
    """Pearson chi-square after pooling small bins: returns (statistic, dof, p-value)."""
    order = np.argsort(expected)
    obs, exp = observed[order], expected[order]
    pooled_o, pooled_e, acc_o, acc_e = [], [], 0.0, 0.0
    for o, e in zip(obs, exp, strict=True):
        acc_o += o
        acc_e += e
        if acc_e >= min_expected:
            pooled_o.append(acc_o)
            pooled_e.append(acc_e)
            acc_o = acc_e = 0.0
    if acc_e > 0 and pooled_e:
        pooled_o[-1] += acc_o
        pooled_e[-1] += acc_e
    o, e = np.array(pooled_o), np.array(pooled_e)
    stat = float(np.sum((o - e) ** 2 / e))
    dof = max(1, len(o) - 1)
    return stat, dof, float(stats.chi2.sf(stat, dof))


def expected_counts(pdf_grid: np.ndarray, domega: float, n: int) -> tuple[np.ndarray, float]:
    """Expected counts (bins + invalid cell) from pdf values (nz, nphi, sub*sub)."""
    per_bin = pdf_grid.sum(axis=-1) * domega
    integral = float(per_bin.sum())
    exp = np.concatenate([per_bin.reshape(-1), [max(0.0, 1.0 - integral)]]) * n
    return exp, integral


def run_chi2(sample_fn, pdf_fn, n: int, nz: int = 32, nphi: int = 64, sub: int = 20, seed: int = 0):
    """sample_fn(u (n,3)) -> (dirs (n,3), pdf (n,)); pdf_fn(dirs (m,3)) -> (m,). Returns p, integral."""
    u = np.asarray(jax.random.uniform(jax.random.PRNGKey(seed), (n, 3)))
    dirs, p = sample_fn(jnp.asarray(u))
    dirs, p = np.asarray(dirs), np.asarray(p)
    obs = bin_directions(dirs, p > 0, nz, nphi)
    grid, domega = sphere_grid(nz, nphi, sub)
    pg = np.asarray(pdf_fn(jnp.asarray(grid.reshape(-1, 3)))).reshape(grid.shape[:-1])
    exp, integral = expected_counts(pg, domega, n)
    stat, dof, pval = chi2_test(obs, exp)
    return pval, integral, stat, dof
