"""The fit's loop: stochastic Gauss-Newton over every entry, fresh seeds and pixels each step.

Each step renders the residuals of ``max_pixels`` fitted pixels (all of them, or a fresh
stratified draw) at ``step_paths / pixels`` spp and their Jacobian at a ``jacobian_fraction``
of that, from seeds of the step's own named streams (:mod:`glasspt.inverse.seeds`), and the
lobe choices are made at the step's point. Difference columns (ior) are scaled by their
attenuation gain (:mod:`glasspt.inverse.problem`), so a step is a full Gauss-Newton step. The
solver (:class:`glasspt.inverse.solver.StochasticGaussNewton`) works in the internal
coordinates of :mod:`glasspt.inverse.coords`, divided by each entry's step scale.

The renders run in a host callback of the fit's compiled functions (:class:`PixelModel`), so
the solver's loop compiles in a moment and shares the one compiled render. The callback is a
pure function of (point, step): the same step gives the same draw.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .config import FitConfig
from .coords import Coordinates
from .errors import pool
from .pixels import PixelData, draw
from .problem import GAIN_MIN, PixelModel
from .seeds import Stream, rng_of, seed_of
from .solver import StepCap, StochasticGaussNewton


class StepArgs(eqx.Module):
    step: jax.Array


@dataclass
class Iteration:
    step: int
    loss: float  # 0.5 * sum of the step's squared residuals (its own draw), per residual
    theta: list[float]  # the step's proposal (physical)
    step_size: float  # 1: a full Gauss-Newton step; less: capped
    averaged: bool
    wall_s: float


@dataclass
class LoopResult:
    value: np.ndarray  # (P,) physical: the averaged steps' pooled estimate (glasspt.inverse.errors)
    covariance: np.ndarray  # (P, P) physical: its sandwich covariance (NaN when no step was averaged)
    steps: dict  # each averaged step's renders, stacked (see glasspt.inverse.errors)
    late_steps: int
    iterate_cov: np.ndarray  # (P, P) physical: the averaged steps' targets' covariance (render noise)
    targets_mean: np.ndarray  # (P,) physical: the mean of the averaged steps' targets (the loop's last point)
    iterations: list[Iteration] = field(default_factory=list)
    spp: int = 0
    jacobian_spp: int = 0
    pixels: int = 0
    paths: int = 0  # paths traced: per step the residuals', forward mode's (once) and ior's 3 differences' renders


def step_spp(model: PixelModel, config: FitConfig, step: int) -> tuple[int, int]:
    """(residual spp, Jacobian spp) of loop step ``step`` (the ramp's steps render less)."""
    full = max(1, config.step_paths // model.pixels)
    spp = model.spp_of(max(1, full >> max(0, config.ramp - step)))
    return spp, model.spp_of(max(1, int(config.jacobian_fraction * spp)))


def run_loop(model: PixelModel, data: PixelData, coords: Coordinates, theta0: np.ndarray, config: FitConfig,
             progress: Callable[[str], None] | None = None,
             on_iteration: Callable[[Iteration], None] | None = None) -> LoopResult:
    """Run the loop from ``theta0`` (physical); see the module docstring."""
    k_pix, m, c = data.count, model.pixels, data.target.shape[-1]
    p = len(theta0)
    fd = np.zeros(p, bool)
    fd[list(model.fd_steps)] = True
    positions = np.arange(k_pix)
    scale = jnp.asarray(coords.scale, jnp.float32)
    t_start = time.perf_counter()

    def host(theta, step):
        step = int(step)
        spp, jac_spp = step_spp(model, config, step)
        pos, valid = draw(positions, m, rng_of(config.seed, Stream.SUBSET, step) if k_pix > m else None)
        w = data.w[pos] * valid[:, None]
        seeds = tuple(seed_of(config.seed, s, step) for s in (Stream.RESIDUAL, Stream.JACOBIAN, Stream.JACOBIAN_2))
        th = np.asarray(theta, np.float64)
        r, jac, cross, _ = model.residual_jacobian(th, model.select_table(th), data.ids[pos], data.target[pos], w,
                                                seeds, spp, jac_spp)
        return (pos.astype(np.int32), valid.astype(np.float32), r.astype(np.float32), jac.astype(np.float32),
                cross.astype(np.float32))

    shapes = (jax.ShapeDtypeStruct((m,), jnp.int32), jax.ShapeDtypeStruct((m,), jnp.float32),
              jax.ShapeDtypeStruct((m * c,), jnp.float32), jax.ShapeDtypeStruct((m * c, p), jnp.float32),
              jax.ShapeDtypeStruct((p,), jnp.float32))
    fd_mask = jnp.asarray(fd)

    def fn(y, args):
        y_fixed = jax.lax.stop_gradient(y)
        u = y_fixed * scale
        theta = coords.to_theta(u)
        pos, valid, r, jac, cross = jax.pure_callback(host, shapes, theta, args.step)
        norm2 = jnp.sum(jac * jac, axis=0)
        gain = jnp.where(fd_mask & (norm2 > 0), jnp.clip(cross / jnp.maximum(norm2, 1e-30), GAIN_MIN, 1.0), 1.0)
        jac_y = jac * (gain * coords.dtheta_du(u) * scale)[None, :]
        a = jac.T @ jac
        a = jnp.where(jnp.diag(fd_mask), jnp.diag(cross), a)  # a difference column's noise-free |J_k|^2
        aux = {"count": jnp.zeros(k_pix).at[pos].add(valid),
               "r": jnp.zeros((k_pix, c)).at[pos].add(r.reshape(m, c)),
               "jac": jnp.zeros((k_pix, c, p)).at[pos].add(jac.reshape(m, c, p)),
               "theta": theta, "normal": a}
        return r + jac_y @ (y - y_fixed), aux

    iterations: list[Iteration] = []

    def report(step, y_new, loss, size, late):
        theta = np.asarray(coords.to_theta(jnp.asarray(y_new) * scale), np.float64)
        it = Iteration(int(step) + 1, float(loss) / (m * c), theta.tolist(), float(size), bool(late),
                       time.perf_counter() - t_start)
        iterations.append(it)
        if progress is not None:
            vals = "  ".join(f"{v:.5f}" for v in theta)
            progress(f"step {it.step}: loss {it.loss:.6g}  step {it.step_size:.2f}"
                     f"{'  (averaged)' if it.averaged else ''}  {vals}")
        if on_iteration is not None:
            on_iteration(it)

    solver = StochasticGaussNewton(average=config.average, burn_in=config.burn_in, settle=config.settle,
                                   search=StepCap(config.max_step), report=report)
    y0 = jnp.asarray(coords.to_internal(theta0) / coords.scale, jnp.float32)
    sol: optx.Solution = optx.least_squares(fn, solver, y0, StepArgs(jnp.int32(0)), has_aux=True,
                                            max_steps=config.max_steps, throw=False)
    mean_u = np.asarray(sol.value, np.float64) * coords.scale
    targets_mean = np.asarray(coords.to_theta(jnp.asarray(mean_u, jnp.float32)), np.float64)
    d = np.asarray(coords.dtheta_du(jnp.asarray(mean_u, jnp.float32)), np.float64) * coords.scale
    cov_y = np.asarray(sol.stats["late_cov"], np.float64)
    late = int(sol.stats["late_steps"])
    steps = {k: np.asarray(v, np.float64)[:late] for k, v in sol.stats["late_aux"].items()}
    spp, jac_spp = step_spp(model, config, config.ramp)
    n_steps = len(iterations)
    paths = sum(m * (step_spp(model, config, i)[0] + 4 * step_spp(model, config, i)[1]) for i in range(n_steps))
    pooled = pool(steps, m, targets_mean, coords.lo, coords.hi)
    return LoopResult(value=pooled.value, covariance=pooled.covariance, steps=steps, late_steps=late,
                      iterate_cov=cov_y * np.outer(d, d), targets_mean=targets_mean, iterations=iterations,
                      spp=spp, jacobian_spp=jac_spp, pixels=m, paths=paths)
