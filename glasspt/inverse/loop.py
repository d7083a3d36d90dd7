"""The fit's loop: stochastic Gauss-Newton over every entry, fresh seeds and pixels each step.

Each step renders the residuals of ``max_pixels`` fitted pixels (all of them, or a fresh
stratified draw) at ``step_paths / pixels`` spp and their Jacobian at a ``jacobian_fraction``
of that, from seeds of the step's own named streams (:mod:`glasspt.inverse.seeds`), and the
lobe choices are made at the step's point. Difference columns (ior) are scaled by their
attenuation gain (:mod:`glasspt.inverse.problem`), so a step is a full Gauss-Newton step. One
step's gain is noisy (its cross product can be near 0 or below it, and the gain's floor then
makes a step 1 / GAIN_MIN times too long), so it is pooled over the last ``GAIN_WINDOW`` steps
rendered at the same Jacobian spp. The
solver (:class:`glasspt.inverse.solver.StochasticGaussNewton`) works in the internal
coordinates of :mod:`glasspt.inverse.coords`, divided by each entry's step scale.

The loop drives the solver through optimistix's ``init``/``step``/``terminate`` interface:
before each step it renders at the solver's point, and the step's ``args`` (:class:`Draw`)
hold those renders, so the objective is a pure function of (point, draw). The renders run
between the compiled steps, not in a host callback inside them: XLA's CPU runtime runs the
computations that a callback launches on one thread (measured on scene1: a step's renders took
12 s at 1.0 cores in a callback, 7 to 9 s at 1.9 cores outside). The objective
(:class:`DrawResiduals`) and the solver hold only sizes and settings, so fits of one shape share
one compiled step; progress is reported between steps, from the draw and the solver's state.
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
from .problem import PixelModel, attenuation_gain
from .seeds import Stream, rng_of, seed_of
from .solver import StepCap, StochasticGaussNewton

GAIN_WINDOW = 4  # steps whose difference columns' cross products and norms are pooled into a gain


class Draw(eqx.Module):
    """One step's renders at the internal point ``y`` (the solver's ``args``): pixel rows
    ``pos`` (M,) and their validity, residuals (M * C,), Jacobian (M * C, P) in physical units,
    the same with each difference column's second difference ``jac2`` (M * C, P), each
    column's noise-free squared norm (P,) (:meth:`PixelModel.residual_jacobian`) and
    the columns' attenuation gains (P,); the point's physical values ``theta`` (P,) and
    d theta / d y there (P,), and which columns are differences ``fd`` (P,)."""

    step: jax.Array
    y: jax.Array
    pos: jax.Array
    valid: jax.Array
    r: jax.Array
    jac: jax.Array
    jac2: jax.Array
    cross: jax.Array
    gain: jax.Array
    theta: jax.Array
    dtheta_dy: jax.Array
    fd: jax.Array


class DrawResiduals(eqx.Module):
    """The solver's objective: residuals linearised about the draw's point, ``r + J (y - y_draw)``
    in the solver's coordinates, with the aux each averaged step keeps for
    :mod:`glasspt.inverse.errors` (per fitted pixel, ``pixels`` of them, scattered from the
    draw's rows). A module of static sizes, so that every fit of one shape runs one compiled
    step."""

    pixels: int = eqx.field(static=True)

    def __call__(self, y: jax.Array, args: Draw) -> tuple[jax.Array, dict]:
        m, p = args.pos.size, y.size
        c = args.r.size // m
        jac_y = args.jac * (args.gain * args.dtheta_dy)[None, :]
        a = args.jac.T @ args.jac
        a = jnp.where(jnp.diag(args.fd), jnp.diag(args.cross), a)  # a difference column's noise-free |J_k|^2
        aux = {"count": jnp.zeros(self.pixels).at[args.pos].add(args.valid),
               "r": jnp.zeros((self.pixels, c)).at[args.pos].add(args.r.reshape(m, c)),
               "jac": jnp.zeros((self.pixels, c, p)).at[args.pos].add(args.jac.reshape(m, c, p)),
               "jac2": jnp.zeros((self.pixels, c, p)).at[args.pos].add(args.jac2.reshape(m, c, p)),
               "fd": args.fd, "theta": args.theta, "normal": a}
        return args.r + jac_y @ (y - args.y), aux


@eqx.filter_jit
def _solver_step(solver: StochasticGaussNewton, fn: DrawResiduals, y: jax.Array, state, args: Draw):
    return solver.step(fn, y, args, {}, state, frozenset())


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


def pooled_gain(history: list[tuple[int, np.ndarray, np.ndarray]]) -> np.ndarray:
    """(P,) the attenuation gain of the last step of ``history`` (each step's (Jacobian spp,
    cross (P,), |J_k|^2 (P,))), pooled over the last ``GAIN_WINDOW`` steps at its spp."""
    same = [h for h in history[-GAIN_WINDOW:] if h[0] == history[-1][0]]
    return attenuation_gain(np.sum([h[1] for h in same], 0), np.sum([h[2] for h in same], 0))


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
    history: list[tuple[int, np.ndarray, np.ndarray]] = []  # each step's (Jacobian spp, cross, |J_k|^2)

    def render(y: jax.Array, step: int) -> Draw:
        u = jnp.asarray(y) * scale
        theta = np.asarray(coords.to_theta(u), np.float64)
        spp, jac_spp = step_spp(model, config, step)
        pos, valid = draw(positions, m, rng_of(config.seed, Stream.SUBSET, step) if k_pix > m else None)
        w = data.w[pos] * valid[:, None]
        seeds = (seed_of(config.seed, Stream.RESIDUAL, step), seed_of(config.seed, Stream.JACOBIAN, step),
                 seed_of(config.seed, Stream.JACOBIAN_2, step))
        r, jac, cross, _, jac2 = model.residual_jacobian(theta, model.select_table(theta), data.ids[pos],
                                                         data.target[pos], w, seeds, spp, jac_spp, second=True)
        history.append((jac_spp, cross, np.einsum("np,np->p", jac, jac)))
        gain = np.where(fd, pooled_gain(history), 1.0)
        f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
        return Draw(jnp.int32(step), y, jnp.asarray(pos, jnp.int32), f32(valid), f32(r), f32(jac), f32(jac2),
                    f32(cross), f32(gain), f32(theta), coords.dtheta_du(u) * scale, jnp.asarray(fd))

    iterations: list[Iteration] = []

    def report(args: Draw, y_new: jax.Array, size: float, late: bool) -> None:
        theta = np.asarray(coords.to_theta(jnp.asarray(y_new) * scale), np.float64)
        loss = 0.5 * float(jnp.sum(args.r ** 2))  # the residuals at the draw's point, where the step linearises
        it = Iteration(int(args.step) + 1, loss / (m * c), theta.tolist(), size, late, time.perf_counter() - t_start)
        iterations.append(it)
        if progress is not None:
            vals = "  ".join(f"{v:.5f}" for v in theta)
            progress(f"step {it.step}: loss {it.loss:.6g}  step {it.step_size:.2f}"
                     f"{'  (averaged)' if it.averaged else ''}  {vals}")
        if on_iteration is not None:
            on_iteration(it)

    solver = StochasticGaussNewton(average=config.average, burn_in=config.burn_in, settle=config.settle,
                                   search=StepCap(config.max_step))
    fn = DrawResiduals(k_pix)
    y = jnp.asarray(coords.to_internal(theta0) / coords.scale, jnp.float32)
    args = render(y, 0)
    options: dict = {}
    tags: frozenset = frozenset()
    f_struct, aux_struct = eqx.filter_eval_shape(fn, y, args)
    state = solver.init(fn, y, args, options, f_struct, aux_struct, tags)
    for i in range(config.max_steps):
        if i > 0:
            args = render(y, i)
        n_late = int(state.n_late)
        y, state, aux = _solver_step(solver, fn, y, state, args)
        report(args, y, float(state.search_state), int(state.n_late) > n_late)
        if bool(solver.terminate(fn, y, args, options, state, tags)[0]):
            break
    value, _, stats = solver.postprocess(fn, y, aux, args, options, state, tags, optx.RESULTS.successful)
    return _result(model, coords, config, np.asarray(value, np.float64), stats, iterations)


def _result(model: PixelModel, coords: Coordinates, config: FitConfig, mean_y: np.ndarray, stats: dict,
            iterations: list[Iteration]) -> LoopResult:
    """The loop's result from the solver's mean of targets ``mean_y`` (internal, scaled) and stats."""
    m = model.pixels
    mean_u = jnp.asarray(mean_y * coords.scale, jnp.float32)
    targets_mean = np.asarray(coords.to_theta(mean_u), np.float64)
    d = np.asarray(coords.dtheta_du(mean_u), np.float64) * coords.scale
    cov_y = np.asarray(stats["late_cov"], np.float64)
    late = int(stats["late_steps"])
    steps = {k: np.asarray(v, np.float64)[:late] for k, v in stats["late_aux"].items()}
    spp, jac_spp = step_spp(model, config, config.ramp)
    paths = sum(m * (s + 4 * j) for s, j in (step_spp(model, config, i) for i in range(len(iterations))))
    pooled = pool(steps, m, targets_mean, coords.lo, coords.hi)
    return LoopResult(value=pooled.value, covariance=pooled.covariance, steps=steps, late_steps=late,
                      iterate_cov=cov_y * np.outer(d, d), targets_mean=targets_mean, iterations=iterations,
                      spp=spp, jacobian_spp=jac_spp, pixels=m, paths=paths)
