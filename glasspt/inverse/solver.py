"""The fit: ior placed by scans of an unbiased loss, the other parameters by Gauss-Newton
(optimistix) with forward-mode Jacobians, standard errors from J and r.

1. Prefit. The entries other than ior (Kt, ...) get a few solver steps at the initial ior: a
   scan with a badly wrong Kt can prefer the wrong ior basin.
2. Scan. Refraction makes the loss multimodal in ior (each ior puts the refracted image of the
   scene somewhere else), so each fitted ior is scanned over its range on ``scan_points``
   values, then on 9 points across the best one's neighbours (at 4x the spp; the window moves
   while its lowest point is at one end), and placed at the minimum of a parabola through the
   lowest five. The scanned loss is the cross product
   0.5 mean(r_A r_B) of two independent renders: unbiased for the noise-free loss, unlike the
   same-seed loss, whose render-noise term depends on ior. An ``--init`` ior is not scanned.
3. Solve. Gauss-Newton (default) or Levenberg-Marquardt from optimistix, on the other entries
   with ior held, stepped one iteration at a time from Python so that each iteration is
   reported and recorded as it happens; residuals from the solve's seed and the Jacobian from an
   independent one (see problem.py); no step may change an unconstrained variable by more than
   1.5 (a colour channel from 0.5 to 0.82). It stops when optimistix's own test is met, after two
   accepted steps that move every parameter by less than ``xtol``, or after ``max_steps``.
   Then a last, narrower scan refines each ior at that solution, and the other entries are
   solved once more at the refined ior. ior is not a solver variable:
   its derivative through a render is noisy where edges are seen through the glass (the
   forward-mode one also misses their motion), too noisy for a Gauss-Newton step to move it.
4. Errors. At the solution, from the Jacobian J (N, P) in the physical parameters (ior by a
   central difference) and the residuals r: the classical ``s^2 (J^T J)^-1`` with
   s^2 = |r|^2 / (N - P), and the robust (sandwich) ``A^-1 B A^-1``, A = J^T J,
   B = sum over pixels of g g^T, g = J_pixel^T r_pixel (a pixel's channels share their paths, so
   a pixel is the unit of independent noise). The robust one is reported: render noise is far
   from uniform over an image of glass.
5. Check. The loss at the solution with a fresh seed is reported next to the solve's.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ..params import Param, entry_names, get_vector, set_vector
from .bounds import Bounds
from .problem import FitProblem


@dataclass
class Iteration:
    step: int
    loss: float  # loss at the evaluated point
    accepted_loss: float  # loss at the last accepted point
    theta: list[float]  # the last accepted point (physical)
    accepted: bool
    wall_s: float


@dataclass
class FitResult:
    """What :func:`run_fit` found. Values are physical (ior, Kt channels, ...), by entry name."""

    names: list[str]
    initial: np.ndarray
    start: np.ndarray  # after the scan
    value: np.ndarray
    stderr: np.ndarray  # robust (sandwich)
    stderr_classical: np.ndarray
    covariance: np.ndarray
    loss: float  # at the solution, solve's seed
    check_loss: float  # at the solution, a fresh seed
    iterations: list[Iteration]
    scan: dict[str, dict[str, list[float]]]  # entry name -> {"values": [...], "loss": [...]}
    renders: int  # forward renders (scan, check)
    jacobians: int  # render + Jacobian evaluations (one per solver step)
    wall_s: float
    stop_reason: str
    pixels_fitted: int = 0
    fitted_image: np.ndarray | None = None  # (H, W, 3) whole film at the solution, fresh seed
    residual_image: np.ndarray | None = None  # fitted - target (H, W, C)
    extra: dict = field(default_factory=dict)

    def table(self) -> str:
        rows = [f"{'parameter':<22} {'initial':>9} {'fitted':>10} {'std err':>9}"]
        for i, n in enumerate(self.names):
            rows.append(f"{n:<22} {self.initial[i]:>9.4f} {self.value[i]:>10.5f} {self.stderr[i]:>9.2g}")
        return "\n".join(rows)


def covariance(jac: np.ndarray, r: np.ndarray, channels: int) -> tuple[np.ndarray, np.ndarray]:
    """(robust, classical) covariance of least-squares estimates from J (N, P) and r (N,), with
    rows in pixel-major order of ``channels`` each (see the module docstring)."""
    jac = np.asarray(jac, np.float64)
    r = np.asarray(r, np.float64)
    n, p = jac.shape
    a = jac.T @ jac
    a_inv = np.linalg.pinv(a)
    s2 = float(r @ r) / max(n - p, 1)
    g = (jac * r[:, None]).reshape(-1, channels, p).sum(axis=1)  # per-pixel scores
    b = g.T @ g
    return a_inv @ b @ a_inv, s2 * a_inv


FINE_POINTS = 9
MAX_DZ = 1.5  # largest change of any unconstrained entry in one step
Z_LIMIT = 12.0  # |z| beyond this is within 6e-6 of a range's end: the solve stops there
FINE_SPP_FACTOR = 4  # the refining scans render this many times the solve's spp


def parabola_minimum(x: np.ndarray, y: np.ndarray) -> float:
    """Minimum of the least-squares parabola through the 5 points around the lowest ``y``
    (the lowest point itself if the parabola opens downward or its vertex leaves them)."""
    i = int(np.argmin(y))
    a, b = max(0, i - 2), min(len(x), i + 3)
    xs, ys = np.asarray(x[a:b], np.float64), np.asarray(y[a:b], np.float64)
    if len(xs) >= 3:
        c2, c1, _ = np.polyfit(xs, ys, 2)
        if c2 > 0:
            v = -c1 / (2.0 * c2)
            if xs.min() <= v <= xs.max():
                return float(v)
    return float(x[i])


def _scan_ior(problem: FitProblem, theta: np.ndarray, k: int, values: np.ndarray, jac_seed: int | None,
              progress: Callable[[str], None] | None) -> tuple[np.ndarray, np.ndarray]:
    """Loss at each of ``values`` of entry ``k``. With ``jac_seed`` the loss is the cross
    product 0.5 mean(r_A r_B) of two independent renders, an unbiased estimate of the noise-free
    loss (plus a constant), which the same-seed loss is not (see problem.py)."""
    points = len(values)
    losses = np.zeros(points)
    for i, v in enumerate(values):
        t = theta.copy()
        t[k] = v
        th = jnp.asarray(t, jnp.float32)
        r_a = problem.residual(th)
        r_b = r_a if jac_seed is None else problem.residual(th, seed=jac_seed)
        losses[i] = 0.5 * float(jnp.sum(r_a * r_b)) / problem.n_residuals
        if progress is not None:
            progress(f"scan {i + 1}/{points}: ior {v:.4f}  loss {losses[i]:.6g}")
    return values, losses


def _solve(problem: FitProblem, bounds: Bounds, start: np.ndarray, free: list[int], *, max_steps: int,
           xtol: float, method: str, jac_seed: int | None, names: list[str], t_start: float,
           first_step: int, progress, on_iteration) -> tuple[np.ndarray, list[Iteration], str]:
    """Solve for the entries ``free`` of the parameter vector, the others held at ``start``."""
    free_idx = jnp.asarray(free, jnp.int32)
    z_start = bounds.to_z(start)
    z_full = jnp.asarray(z_start)
    # optimistix's LM damps with lambda * identity. Scaling each unconstrained entry so that its
    # Jacobian column has unit norm at the start makes that Marquardt's scaling (damping in
    # proportion to each parameter's own curvature), so that a parameter with a weak signal
    # (a Kt channel) is not held still by the damping a strong one (ior) needs; it also
    # conditions Gauss-Newton's normal equations.
    _, jac0 = problem.residual_and_jacobian(jnp.asarray(start, jnp.float32), jac_seed)
    jac0_z = np.asarray(jac0, np.float64) * np.asarray(bounds.dtheta_dz(z_full))[None, :]
    norms = np.linalg.norm(jac0_z[:, free], axis=0)
    z_scale = jnp.asarray(np.where(norms > 0, 1.0 / np.maximum(norms, 1e-12), 1.0), jnp.float32)

    def z_of(y):
        return z_full.at[free_idx].set(y * z_scale)

    @jax.custom_jvp
    def residual_y(y):
        return problem.residual(bounds.to_theta(z_of(y)))

    @residual_y.defjvp
    def _(primals, tangents):
        (y,), (dy,) = primals, tangents
        z = z_of(y)
        r, jac = problem.residual_and_jacobian(bounds.to_theta(z), jac_seed)
        jac_y = (jac * bounds.dtheta_dz(z)[None, :])[:, free_idx] * z_scale[None, :]
        return r, jac_y @ dy

    def fn(y, args):
        return residual_y(y), None

    solver = optx.GaussNewton(rtol=1e-6, atol=1e-8) if method == "gauss-newton" else \
        optx.LevenbergMarquardt(rtol=1e-6, atol=1e-8)
    options: dict = {"jac": "fwd"}
    tags: frozenset = frozenset()
    y = jnp.asarray(z_start[free]) / z_scale
    f_struct = jax.ShapeDtypeStruct((problem.n_residuals,), jnp.float32)
    state = solver.init(fn, y, None, options, f_struct, None, tags)
    step = eqx.filter_jit(lambda y, s: solver.step(fn, y, None, options, s, tags))
    terminate = eqx.filter_jit(lambda y, s: solver.terminate(fn, y, None, options, s, tags))

    iterations: list[Iteration] = []
    stop_reason = f"reached max_steps = {max_steps}"
    prev_accepted = None
    small_steps = 0
    for i in range(max_steps):
        y_eval = state.y_eval
        y_prev = y
        y, state, _ = step(y, state)
        done, _result = terminate(y, state)
        z_now = np.asarray(z_of(y))
        if not np.all(np.isfinite(z_now)) or np.any(np.abs(z_now[free]) > Z_LIMIT) \
                or not np.all(np.isfinite(np.asarray(state.y_eval))):
            # A step that runs a parameter into the end of its range (sigmoid saturated) or to
            # NaN: keep the last good point. The noise of a small render can do this.
            y = y_prev
            stop_reason = "stopped: a step ran a parameter to the end of its range"
            break
        # Cap the next step at MAX_DZ in every unconstrained entry (a step from 0.5 to 0.8 in a
        # colour): far from the solution, render noise can make a Gauss-Newton step huge.
        dz = np.abs(np.asarray((state.y_eval - y) * z_scale))
        if np.all(np.isfinite(dz)) and dz.max() > MAX_DZ:
            state = eqx.tree_at(lambda st: st.y_eval, state, y + (state.y_eval - y) * (MAX_DZ / dz.max()))
        theta_acc = np.asarray(bounds.to_theta(z_of(y)), np.float64)
        accepted = bool(jnp.all(y == y_eval))
        loss_acc = float(problem.loss(state.f_info.residual))
        it = Iteration(first_step + i + 1, loss_acc if accepted else float("nan"), loss_acc,
                       theta_acc.tolist(), accepted, time.perf_counter() - t_start)
        iterations.append(it)
        if progress is not None:
            vals = "  ".join(f"{names[k]}={theta_acc[k]:.5f}" for k in free)
            progress(f"step {it.step}: loss {it.accepted_loss:.6g} {'accepted' if accepted else 'rejected'}  {vals}")
        if on_iteration is not None:
            on_iteration(it)
        if bool(done):
            stop_reason = "optimistix: converged"
            break
        if accepted and prev_accepted is not None:
            small = bool(np.all(np.abs(theta_acc - prev_accepted) < xtol))
            small_steps = small_steps + 1 if small else 0
            if small_steps >= 2:
                stop_reason = f"two accepted steps below xtol = {xtol:g} in every parameter"
                break
        if accepted:
            prev_accepted = theta_acc
    return np.asarray(bounds.to_theta(z_of(y)), np.float64), iterations, stop_reason


def run_fit(problem_factory: Callable[..., FitProblem], params: list[Param], bounds: Bounds,
            theta_init: np.ndarray, scan_entries: list[int], *, scan_points: int = 16,
            max_steps: int = 40, xtol: float = 1e-4, check_seed: int | None = None,
            method: str = "gauss-newton", decorrelate: bool = True, prefit_steps: int = 6,
            progress: Callable[[str], None] | None = None,
            on_iteration: Callable[[Iteration], None] | None = None) -> FitResult:
    """Fit the entries of ``params`` from ``theta_init`` (physical, inside ``bounds``).

    ``problem_factory(theta_start, spp_factor=1)`` builds the :class:`FitProblem` whose lobe
    choices are made at ``theta_start``, rendering ``spp_factor`` times the fit's spp.
    ``scan_entries`` are the indices of the ior entries to place by scanning (see the module
    docstring): the other entries get ``prefit_steps`` solver steps at the initial ior, the ior
    is scanned and refined, the other entries are solved with it held, and a last finer scan
    refines the ior at their solution.
    """
    t_start = time.perf_counter()
    names = entry_names(params)
    theta = np.asarray(theta_init, np.float64).copy()
    renders = 0
    scan: dict[str, dict[str, list[float]]] = {}
    iterations: list[Iteration] = []
    base_problem = problem_factory(theta)
    jac_seed = base_problem.seed + 1_000_003 if decorrelate else None
    solves = 0
    kw = dict(xtol=xtol, method=method, jac_seed=jac_seed, names=names, t_start=t_start,
              progress=progress, on_iteration=on_iteration)
    others = [i for i in range(len(names)) if i not in scan_entries]
    per_point = 2 if jac_seed is not None else 1
    fine_problem = problem_factory(theta, FINE_SPP_FACTOR) if scan_entries else None

    def refine(k: int, half_width: float, tag: str) -> None:
        """Scan FINE_POINTS values across theta[k] +- half_width; while the lowest is at an end
        of the window (and the range goes on), move the window there (at most 4 moves)."""
        nonlocal renders
        lo, hi = bounds.lo[k] + 1e-3, bounds.hi[k] - 1e-3
        centre = theta[k]
        all_v, all_l = [], []
        for _ in range(5):
            fine = np.linspace(max(lo, centre - half_width), min(hi, centre + half_width), FINE_POINTS)
            f_values, f_losses = _scan_ior(fine_problem, theta, k, fine, jac_seed, progress)
            renders += FINE_POINTS * per_point
            all_v.append(f_values)
            all_l.append(f_losses)
            i = int(np.argmin(f_losses))
            at_end = (i == 0 and fine[0] > lo) or (i == FINE_POINTS - 1 and fine[-1] < hi)
            if not at_end:
                break
            centre = fine[i]
        theta[k] = parabola_minimum(f_values, f_losses)
        scan.setdefault(names[k], {})[tag] = {"values": np.concatenate(all_v).tolist(),
                                              "loss": np.concatenate(all_l).tolist(), "minimum": float(theta[k])}

    if scan_entries:
        if others and prefit_steps > 0:
            theta, its, _ = _solve(base_problem, bounds, theta, others, max_steps=prefit_steps,
                                   first_step=0, **kw)
            iterations += its
            solves += 1
        scan_problem = problem_factory(theta)
        for k in scan_entries:
            lo, hi = bounds.lo[k], bounds.hi[k]
            values, losses = _scan_ior(scan_problem, theta, k, np.linspace(lo, hi, scan_points + 2)[1:-1],
                                       jac_seed, progress)
            renders += scan_points * per_point
            theta[k] = values[int(np.argmin(losses))]
            scan[names[k]] = {"coarse": {"values": values.tolist(), "loss": losses.tolist()}}
            refine(k, (hi - lo) / (scan_points + 1), "fine")
    start = theta.copy()

    problem = problem_factory(start)
    stop_reason = "ior by scan only"
    if others or not scan_entries:
        free = others if scan_entries else list(range(len(names)))
        theta, its, stop_reason = _solve(problem, bounds, start, free, max_steps=max_steps,
                                         first_step=len(iterations), **kw)
        iterations += its
        solves += 1
    if scan_entries:
        fine_problem = problem_factory(theta, FINE_SPP_FACTOR)
        for k in scan_entries:
            refine(k, 0.25 * (bounds.hi[k] - bounds.lo[k]) / (scan_points + 1), "final")
        if others:  # the other entries again, at the refined ior
            theta, its, stop_reason = _solve(problem, bounds, theta, others,
                                             max_steps=max_steps, first_step=len(iterations), **kw)
            iterations += its
            solves += 1
    value = theta.copy()

    r, jac = problem.residual_and_jacobian(jnp.asarray(value, jnp.float32), jac_seed)
    cov_robust, cov_classical = covariance(np.asarray(jac), np.asarray(r), problem.target.pixels.shape[-1])
    loss = float(problem.loss(r))
    seed_check = problem.seed + 1 if check_seed is None else check_seed
    check_r = problem.residual(jnp.asarray(value, jnp.float32), seed=seed_check)
    mats = set_vector(problem.base, problem.params, jnp.asarray(value, jnp.float32))
    fitted, _ = problem.renderer.render(max(problem.spp, 16), seed_check, materials=mats)
    renders += 2
    model = fitted if not problem.target.luminance_only else (fitted @ np.array([0.2126, 0.7152, 0.0722],
                                                                                 np.float32))[..., None]
    return FitResult(
        names=names, initial=np.asarray(theta_init, np.float64), start=start, value=value,
        stderr=np.sqrt(np.maximum(np.diag(cov_robust), 0.0)),
        stderr_classical=np.sqrt(np.maximum(np.diag(cov_classical), 0.0)),
        covariance=cov_robust, loss=loss, check_loss=float(problem.loss(check_r)),
        iterations=iterations, scan=scan, renders=renders, jacobians=len(iterations) + solves + 1,
        wall_s=time.perf_counter() - t_start, stop_reason=stop_reason,
        pixels_fitted=int(problem.pixel_ids.size), fitted_image=fitted, residual_image=(model - problem.target.pixels).astype(np.float32),
    )


def initial_vector(params: list[Param], base_materials, inits: dict[str, list[float]]) -> np.ndarray:
    """The scene's own values, replaced by ``--init`` values where given."""
    theta = np.asarray(get_vector(base_materials, params), np.float64)
    k = 0
    for p in params:
        if p.name in inits:
            theta[k:k + p.size] = inits[p.name]
        k += p.size
    return theta
