"""The global step: the basin of each free ior, found coarse to fine, with few samples.

Refraction makes the loss multimodal in ior (each ior puts the refracted image of the scene
somewhere else): a sharp true minimum, and shallow false ones. Each free ior is scanned over
candidate values in levels. A level compares the candidates' residuals summed over square
blocks of pixels (``scan_block`` a side at the coarsest level, halved at each finer one, to
single pixels): a refracted image that moves within a block barely changes the block's sum,
so the coarse loss is wide and smooth in ior, and its true basin is found before the fine
loss's narrow one is searched.

At every candidate the other entries it is given (the caller's choice: every non-ior entry,
less the gains that :mod:`glasspt.inverse.stages` holds) are profiled: a linearised
least-squares step of theirs (kept inside their ranges), from their Jacobian at that candidate,
in the internal coordinates of :mod:`glasspt.inverse.coords`. (At fixed Kt the ior minimum
moves with Kt's error.) Each level moves the others to its best candidate's profiled step.
Where the best candidate's step is longer than the loop's ``max_step`` (in step scales), the
profile was linearised too far from where the others go (Kt from a start of 0.2 where the truth
is 0.9): the level is rendered again with every candidate's others at its own profiled point
(at most ``MAX_RELINEARISE`` levels of one scan). The loss is the cross product 0.5 sum R_A .
R_B of two independent renders, an unbiased estimate of the noise-free loss, each render moved
by the same step, fitted to R_A alone: that is R_A (I - P) R_B with P the projection onto the
Jacobian's columns, unbiased for the profiled loss when R_A's noise is independent of the rest.
(The Jacobian comes from R_B's own forward-mode render, so a firefly path spikes both at one
pixel. A step fitted to the mean of the two renders cancels that pixel's mean and splits it
into about +F/2 and -F/2: a loss of -F^2/4 that the two renders' same-seed losses, being equal,
do not count as noise, so a wrong candidate won a fine level at a margin of many times its
noise; docs/fit_results.md.) Every candidate of a level is rendered with the same two seeds
(common random numbers), so their differences carry less noise than each loss.

A level starts at ``scan_spp`` and doubles its samples (new seeds, averaged in) until every
candidate of every other basin lies more than ``scan_z`` times its own margin's noise above the
best (or ``scan_max_spp`` is reached); the best basin is the run of candidates
around the best along which the loss climbs, so a window whose loss is seen to climb both
ways from its best costs one round. The next level's window covers the
best basin and every candidate whose loss is within ``scan_z`` noise of the best: two basins
the noise cannot yet tell apart are both searched at the finer scale. The scan ends when that
window lies within the loop's first capped step of the best (``max_step`` step scales of
:mod:`glasspt.inverse.coords`): the loop finds the minimum from anywhere in it, and a finer
level would only spend samples on a noise-split basin (measured on scene1 and the bunny:
docs/fit.md). That noise is measured from the two
renders: each gives a same-seed margin per block, D_A and D_B, whose difference is pure noise,
E[(D_A - D_B)^2] = 2 Var(D); the cross product's margin carries about half of Var(D) (its
first-order noise is the mean of two independent ones), so Var(margin) ~ sum (D_A - D_B)^2 / 4
over the blocks.

A single-pixel level that cannot tell its basins apart at ``scan_max_spp`` ends the scan at its
best candidate: a further level at the same scale and budget would only draw the same precision
again.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from .config import FitConfig
from .coords import STEP_SCALE, Coordinates
from .pixels import PixelData, draw
from .problem import PixelModel
from .seeds import Stream, rng_of, seed_of

FINE_POINTS = 9  # least candidates of a level after the first
MAX_POINTS = 33  # most candidates of a level after the first
FINEST_SPACING = 0.0125  # the last level's candidates are at most this far apart in ior
MAX_SHIFTS = 3  # re-centrings of a level whose best candidate is at an end of its window
MAX_LEVELS = 12  # levels of one scan at most (noise that keeps two basins plausible ends here)
MAX_RELINEARISE = 2  # levels of one scan rendered again, each candidate at its profiled others


@dataclass
class Level:
    """One level of a scan: its candidates, their profiled loss, and how sure it was."""

    block: int
    values: list[float]
    loss: list[float]
    spp: int
    best: float
    margin_z: float
    moved: float = 0.0  # the best candidate's profiled step of the others, largest entry, in step scales


def bounded_step(jac: np.ndarray, r: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The step s (F,) minimising |r + J s|^2 with lo <= s <= hi (J (N, F)): the unconstrained
    least-squares solution, then entries that leave their range are held at its end and the
    rest solved again (at most F times; exact when at most one bound binds)."""
    s = -np.linalg.lstsq(jac, r, rcond=None)[0]
    held = np.zeros(s.shape, bool)
    for _ in range(s.size):
        out = ~held & ((s < lo) | (s > hi))
        if not out.any():
            break
        s = np.clip(s, lo, hi)
        held |= out
        if held.all():
            break
        s[~held] = -np.linalg.lstsq(jac[:, ~held], r + jac[:, held] @ s[held], rcond=None)[0]
    return np.clip(s, lo, hi)


def block_sums(rows: np.ndarray, unit: np.ndarray, units: int) -> np.ndarray:
    """(U, ...) sums of ``rows`` (M, ...) over the block ``unit`` (M,) each row belongs to."""
    out = np.zeros((units,) + rows.shape[1:])
    np.add.at(out, unit, rows)
    return out


def pair_noise(d_a: np.ndarray, d_b: np.ndarray, best: int) -> np.ndarray:
    """(N,) the noise (standard deviation) of each candidate's cross-product loss margin over
    the best, from the two renders' same-seed per-block losses ``d_a``, ``d_b`` (N, U)
    (module docstring)."""
    diff = (d_a - d_a[best]) - (d_b - d_b[best])
    return np.sqrt(np.sum(diff**2, axis=1) / 4.0)


def best_basin(loss: np.ndarray, best: int) -> np.ndarray:
    """(N,) which candidates lie in the best one's basin: walking out from the best, the loss
    climbs; any fall starts another basin (under noise a basin may look split in two: the
    margin between the two halves is then small, and the level renders more samples)."""
    inside = np.zeros(loss.size, bool)
    inside[best] = True
    for step in (-1, 1):
        j = best + step
        while 0 <= j < loss.size and loss[j] >= loss[j - step]:
            inside[j] = True
            j += step
    return inside


def margin(loss: np.ndarray, d_a: np.ndarray, d_b: np.ndarray, best: int) -> tuple[float, np.ndarray, np.ndarray]:
    """(z, noise, basin): the best basin's margin over the other basins, the least over their
    candidates of each one's loss gap to the best in units of that gap's noise (inf when the
    window holds one basin), each candidate's margin noise (N,) and the best basin's
    candidates (N,) (see :func:`best_basin`). A candidate with a large gap may carry a large
    noise too, so it is not enough to look at the other basins' lowest loss."""
    noise = pair_noise(d_a, d_b, best)
    basin = best_basin(loss, best)
    gap = loss - loss[best]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(noise > 0, gap / noise, np.where(gap > 0, np.inf, 0.0))
    z[basin] = np.inf
    return float(z.min()), noise, basin


class Scan:
    """The scans of one fit's free iors (see the module docstring)."""

    def __init__(self, model: PixelModel, data: PixelData, coords: Coordinates, width: int, config: FitConfig,
                 progress: Callable[[str], None] | None = None, names: list[str] | None = None,
                 npix: int | None = None) -> None:
        """``width`` and ``npix`` are a view's film width and pixel count (default: one view
        holding every id)."""
        self.model, self.data, self.coords, self.config, self.progress = model, data, coords, config, progress
        self.names = names or [f"entry {k}" for k in range(len(coords.fields))]
        npix = npix or (int(data.ids.max()) // width + 1) * width
        local = data.ids % npix
        self.xy = np.stack([local % width, local // width], axis=1)
        self.view = data.ids // npix  # a block never spans two views
        self.width, self.height = width, npix // width
        self.paths = 0

    def find(self, theta: np.ndarray, k: int, others: list[int], positions: np.ndarray
             ) -> tuple[np.ndarray, list[Level]]:
        """``theta`` with entry ``k`` (an ior) in its best basin, within one capped loop step of
        its minimum (``max_step`` step scales), and the others
        at their profiled step there; ``positions`` are the data rows of the pixels that see
        ior ``k``'s material."""
        cfg, m = self.config, self.model.pixels
        rng = rng_of(cfg.seed, Stream.SCAN_PIXELS, k) if positions.size > m else None
        pos, valid = draw(positions, m, rng)
        theta = np.asarray(theta, np.float64).copy()
        lo, hi = self.coords.lo[k] + 1e-3, self.coords.hi[k] - 1e-3
        grid = np.linspace(lo, hi, cfg.scan_points)
        levels: list[Level]
        block, levels, shifts, redone = cfg.scan_block, [], 0, 0
        reach = cfg.max_step * STEP_SCALE["ior"]
        base = None
        while True:
            spacing = grid[1] - grid[0]
            level, theta, plausible, profiled = self._level(theta, k, others, grid, block, pos, valid, len(levels),
                                                            base, redone < MAX_RELINEARISE)
            levels.append(level)
            base = profiled if level.moved > cfg.max_step and redone < MAX_RELINEARISE else None
            if base is not None:
                redone += 1
                if self.progress is not None:
                    self.progress(f"scan {self.names[k]}: level {len(levels)} moved the others {level.moved:.1f} "
                                  "step scales: again, each candidate linearised at its profiled point")
                continue
            i = int(np.argmin(level.loss))
            at_end = (i == 0 and grid[0] > lo + 1e-9) or (i == grid.size - 1 and grid[-1] < hi - 1e-9)
            if at_end and len(levels) > 1 and shifts < MAX_SHIFTS:
                shifts += 1
                grid = np.clip(grid + (grid[i] - grid[grid.size // 2]), lo, hi)
                continue
            # At single pixels the scan ends once the candidates are finely spaced, or when the
            # whole budget left it undecided: a next level would draw the same precision again.
            if (block == 1 and (spacing <= FINEST_SPACING + 1e-12 or level.margin_z < cfg.scan_z)) \
                    or len(levels) >= MAX_LEVELS:
                return theta, levels
            # The next window: two steps either side of the best, and every candidate of another
            # basin that the noise leaves plausible, at half the spacing.
            a = min(grid[i] - 2.0 * spacing, grid[plausible].min() - spacing)
            b = max(grid[i] + 2.0 * spacing, grid[plausible].max() + spacing)
            a, b = max(lo, a), min(hi, b)
            if max(grid[i] - a, b - grid[i]) <= reach:
                return theta, levels  # the loop's first step reaches all of it
            block = max(1, block // 2)
            points = int(np.clip(np.ceil((b - a) / (0.5 * spacing)) + 1, FINE_POINTS, MAX_POINTS))
            grid = np.linspace(a, b, points)

    def _level(self, theta, k, others, grid, block, pos, valid, index, base=None, may_redo=False
               ) -> tuple[Level, np.ndarray, np.ndarray, np.ndarray]:
        """One level over ``grid``: (its record, ``theta`` moved to the best candidate and its
        profiled others, which candidates stay plausible (N,), each candidate's profiled others
        (N, F) internal). Candidate j renders with the others at ``base[j]`` (internal; default
        theta's). With ``may_redo``, a round whose best candidate's others move more than
        ``max_step`` ends the level there: it will be rendered again, and more samples of a
        profile linearised too far away would be spent on the wrong loss."""
        cfg, model, data = self.config, self.model, self.data
        c = data.target.shape[-1]
        ids, target, w = data.ids[pos], data.target[pos], data.w[pos] * valid[:, None]
        bx = self.xy[pos] // block
        nbx, nby = self.width // block + 1, self.height // block + 1
        unit = (self.view[pos] * nby + bx[:, 1]) * nbx + bx[:, 0]
        uniq, unit = np.unique(unit, return_inverse=True)
        n, f = grid.size, len(others)
        sum_a, sum_b = np.zeros((n, uniq.size, c)), np.zeros((n, uniq.size, c))
        sum_j = np.zeros((n, uniq.size, c, f))
        select = model.select_table(theta)
        u0 = self.coords.to_internal(theta)
        base = np.repeat(u0[None, others], n, axis=0) if base is None else np.asarray(base, np.float64)
        points = []
        for j, v in enumerate(grid):
            u = u0.copy()
            u[others] = base[j]
            t = np.asarray(self.coords.to_theta(jnp.asarray(u, jnp.float32)), np.float64)
            t[k] = v
            points.append(t)
        total, spp, rnd = 0, model.spp_of(cfg.scan_spp), 0
        while True:
            seeds = [seed_of(cfg.seed, s, (k * 64 + index) * 64 + rnd) for s in (Stream.SCAN_A, Stream.SCAN_B)]
            for j, t in enumerate(points):
                if others:
                    r_a, jac, _, r_b = model.residual_jacobian(t, select, ids, target, w,
                                                               (seeds[0], seeds[1], seeds[1]), spp, spp, tuple(others))
                    jac_u = jac[:, others] * np.asarray(self.coords.dtheta_du(
                        jnp.asarray(self.coords.to_internal(t), jnp.float32)), np.float64)[others]
                    sum_j[j] += spp * block_sums(jac_u.reshape(-1, c, f), unit, uniq.size)
                    self.paths += 3 * spp * model.pixels
                else:
                    r_a, r_b = (((model.image(t, select, ids, s, spp) - target) * w).reshape(-1) for s in seeds)
                    self.paths += 2 * spp * model.pixels
                sum_a[j] += spp * block_sums(r_a.reshape(-1, c), unit, uniq.size)
                sum_b[j] += spp * block_sums(r_b.reshape(-1, c), unit, uniq.size)
            total += spp
            loss, d_a, d_b, steps = self._profile(base, others, sum_a / total, sum_b / total, sum_j / total)
            best = int(np.argmin(loss))
            z, noise, basin = margin(loss, d_a, d_b, best)
            if self.progress is not None:
                self.progress(f"scan {self.names[k]}: level {index + 1} (blocks of {block} px), {grid.size} values "
                              f"{grid[0]:.4f}..{grid[-1]:.4f} at {total} spp: best {grid[best]:.4f}, margin z {z:.1f}")
            moved = float(np.max(np.abs(steps[best]) / self.coords.scale[others])) if others else 0.0
            if z >= cfg.scan_z or total * 2 > cfg.scan_max_spp or (may_redo and moved > cfg.max_step):
                break
            spp, rnd = model.spp_of(total), rnd + 1
        profiled = base + steps
        theta = theta.copy()
        theta[k] = grid[best]
        if others:
            u = u0.copy()
            u[others] = profiled[best]
            theta[others] = np.asarray(self.coords.to_theta(jnp.asarray(u, jnp.float32)), np.float64)[others]
        plausible = (~basin & (loss <= loss[best] + cfg.scan_z * noise))
        plausible[best] = True
        level = Level(block, grid.tolist(), loss.tolist(), total, float(grid[best]), float(z), moved)
        return level, theta, plausible, profiled

    def _profile(self, base, others, mean_a, mean_b, mean_j):
        """Each candidate's profiled cross-product loss (N,), same-seed per-block losses (N, U)
        of the two renders, and the others' step (N, F) in internal units from each
        candidate's linearisation point ``base`` (N, F) internal."""
        n, units = mean_a.shape[:2]
        f = len(others)
        steps = np.zeros((n, f))
        loss, d_a, d_b = np.zeros(n), np.zeros((n, units)), np.zeros((n, units))
        for j in range(n):
            ra, rb = mean_a[j].reshape(-1), mean_b[j].reshape(-1)
            if f:
                u = base[j]
                lo_s = self.coords.u_lo[others] - u
                hi_s = np.minimum(self.coords.u_hi[others], u + 40.0) - u
                jac = mean_j[j].reshape(-1, f)
                steps[j] = bounded_step(jac, 0.5 * (ra + rb), lo_s, hi_s)  # where the others go
                move = jac @ bounded_step(jac, ra, lo_s, hi_s)  # what the loss sees (module docstring)
                ra, rb = ra + move, rb + move
            loss[j] = 0.5 * float(ra @ rb)
            d_a[j] = 0.5 * np.sum(ra.reshape(units, -1) ** 2, axis=1)
            d_b[j] = 0.5 * np.sum(rb.reshape(units, -1) ** 2, axis=1)
        return loss, d_a, d_b, steps
