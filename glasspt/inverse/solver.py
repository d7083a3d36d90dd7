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
3. Weights. From here on each residual is weighted by the inverse of its render variance,
   estimated from independent renders at the scanned start (generalised least squares, see
   weighting.py): the noisiest pixels (the light's reflection, caustics) no longer dominate.
4. Solve. Gauss-Newton (default) or Levenberg-Marquardt from optimistix, on the other entries
   with ior held, stepped one iteration at a time from Python so that each iteration is
   reported and recorded as it happens; residuals from the solve's seed and the Jacobian from an
   independent one (see problem.py); no step may change an unconstrained variable by more than
   1.5 (a colour channel from 0.5 to 0.82). It stops when optimistix's own test is met, after two
   accepted steps that move every parameter by less than ``xtol``, or after ``max_steps``.
   Then a last, narrower scan refines each ior at that solution, and the other entries are
   solved once more at the refined ior. ior is not a solver variable:
   its derivative through a render is noisy where edges are seen through the glass (the
   forward-mode one also misses their motion), too noisy for a Gauss-Newton step to move it.
5. Polish. With ``polish_spp``, the other entries get a few more steps at that spp (only the
   fitted pixels are rendered, so many spp are affordable): the solve's own render noise sets
   the error of a weakly absorbing channel (Kt near 1), and it falls as 1/sqrt(spp).
6. Errors. At the solution, from the Jacobian in the physical parameters (ior by a central
   difference) and the residuals r: the classical ``s^2 A^-1`` with s^2 = |r|^2 / (N - P), and
   the robust (sandwich) ``A^-1 B A^-1``, B = sum over pixels of g g^T, g = J_pixel^T r_pixel
   (a pixel's channels share their paths, so a pixel is the unit of independent noise). A is
   the symmetrised cross product of two Jacobians from independent renders, (J_1^T J_2 +
   J_2^T J_1) / 2, whose expectation is the noise-free J^T J; J^T J of one render's Jacobian
   adds the Jacobian's own noise and makes the errors too small (ior's above all: its column of
   finite differences is noisy). The robust one is reported:
   render noise is far from uniform over an image of glass.
7. Check. The loss at the solution with a fresh seed is reported next to the solve's.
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

from ..mathutil import luminance
from ..params import Param, entry_names, get_vector
from .bounds import Bounds
from .problem import FitProblem
from .weighting import noise_weights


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


def covariance(jac: np.ndarray, r: np.ndarray, channels: int,
               jac_other: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(robust, classical) covariance of least-squares estimates from J (N, P) and r (N,), with
    rows in pixel-major order of ``channels`` each (see the module docstring).

    With ``jac_other``, a second Jacobian estimate from renders independent of ``jac``'s, the
    normal matrix is the symmetrised cross product (J_1^T J_2 + J_2^T J_1) / 2 and the scores use
    their mean. A Jacobian estimated from a render is noisy (the ior column of finite
    differences across edges seen through the glass above all), and J^T J of one estimate adds
    that noise's variance to the curvature, which makes the standard errors too small; the
    cross product's expectation is the noise-free J^T J."""
    jac = np.asarray(jac, np.float64)
    r = np.asarray(r, np.float64)
    n, p = jac.shape
    if jac_other is None:
        a = jac.T @ jac
        j_mean = jac
    else:
        j2 = np.asarray(jac_other, np.float64)
        cross = jac.T @ j2
        a = 0.5 * (cross + cross.T)
        j_mean = 0.5 * (jac + j2)
    a_inv = np.linalg.pinv(a)
    s2 = float(r @ r) / max(n - p, 1)
    g = (j_mean * r[:, None]).reshape(-1, channels, p).sum(axis=1)  # per-pixel scores
    b = g.T @ g
    return a_inv @ b @ a_inv, s2 * a_inv


FINE_POINTS = 9
MAX_DZ = 1.5  # largest change of any unconstrained entry in one step
Z_LIMIT = 12.0  # |z| beyond this is within 6e-6 of a range's end: the solve stops there
FINE_SPP_FACTOR = 4  # the refining scans render this many times the solve's spp
POLISH_MAX_DZ = 0.5  # step cap of the polish, which starts near the solution
POLISH_STEPS = 6
ERROR_SEED_OFFSET = 2_000_029  # the errors' second Jacobian seed, after the solve's jac_seed
WEIGHT_SPP = 64  # spp of each render of the weights' variance estimate
WEIGHT_SEEDS = 16  # renders of the weights' variance estimate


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
           first_step: int, progress, on_iteration, max_dz: float = MAX_DZ,
           scale_problem: FitProblem | None = None,
           small_steps_to_stop: int = 2) -> tuple[np.ndarray, list[Iteration], str]:
    """Solve for the entries ``free`` of the parameter vector, the others held at ``start``.

    The column scaling comes from ``scale_problem``'s Jacobian (default ``problem``'s): a cheaper,
    lower-spp problem does as well, since the scaling only has to be about right."""
    free_idx = jnp.asarray(free, jnp.int32)
    z_start = bounds.to_z(start)
    z_full = jnp.asarray(z_start)
    # optimistix's LM damps with lambda * identity. Scaling each unconstrained entry so that its
    # Jacobian column has unit norm at the start makes that Marquardt's scaling (damping in
    # proportion to each parameter's own curvature), so that a parameter with a weak signal
    # (a Kt channel) is not held still by the damping a strong one (ior) needs; it also
    # conditions Gauss-Newton's normal equations.
    _, jac0 = (scale_problem or problem).residual_and_jacobian(jnp.asarray(start, jnp.float32), jac_seed,
                                                               tuple(free))
    jac0_z = np.asarray(jac0, np.float64) * np.asarray(bounds.dtheta_dz(z_full))[None, :]
    norms = np.linalg.norm(jac0_z[:, free], axis=0)
    z_scale = jnp.asarray(np.where(norms > 0, 1.0 / np.maximum(norms, 1e-12), 1.0), jnp.float32)

    def z_of(y):
        return z_full.at[free_idx].set(y * z_scale)

    # The renders run as host callbacks of problem's own jit-compiled functions: optimistix's
    # step then compiles in a moment, and every stage of the fit shares one compiled render
    # per spp (see CompiledResiduals) instead of tracing the path tracer into each solve.
    n_res, n_par = problem.n_residuals, len(z_start)
    r_struct = jax.ShapeDtypeStruct((n_res,), jnp.float32)
    j_struct = jax.ShapeDtypeStruct((n_res, n_par), jnp.float32)

    def host_residual(theta):
        return np.asarray(problem.residual(theta), np.float32)

    def host_residual_and_jacobian(theta):
        r, jac = problem.residual_and_jacobian(theta, jac_seed, tuple(free))
        return np.asarray(r, np.float32), np.asarray(jac, np.float32)

    @jax.custom_jvp
    def residual_y(y):
        return jax.pure_callback(host_residual, r_struct, bounds.to_theta(z_of(y)))

    @residual_y.defjvp
    def _(primals, tangents):
        (y,), (dy,) = primals, tangents
        z = z_of(y)
        r, jac = jax.pure_callback(host_residual_and_jacobian, (r_struct, j_struct), bounds.to_theta(z))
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
        # Cap the next step at max_dz in every unconstrained entry (MAX_DZ: a step from 0.5 to
        # 0.8 in a colour): far from the solution, render noise can make a Gauss-Newton step huge.
        dz = np.abs(np.asarray((state.y_eval - y) * z_scale))
        if np.all(np.isfinite(dz)) and dz.max() > max_dz:
            state = eqx.tree_at(lambda st: st.y_eval, state, y + (state.y_eval - y) * (max_dz / dz.max()))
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
            if small_steps >= small_steps_to_stop:
                stop_reason = f"{small_steps} accepted step(s) below xtol = {xtol:g} in every parameter"
                break
        if accepted:
            prev_accepted = theta_acc
    return np.asarray(bounds.to_theta(z_of(y)), np.float64), iterations, stop_reason


def run_fit(problem_factory: Callable[..., FitProblem], params: list[Param], bounds: Bounds,
            theta_init: np.ndarray, scan_entries: list[int], *, scan_points: int = 16,
            max_steps: int = 40, xtol: float = 1e-4, check_seed: int | None = None,
            method: str = "gauss-newton", decorrelate: bool = True, prefit_steps: int = 6,
            weighted: bool = True, polish_spp: int | None = None, polish_steps: int = POLISH_STEPS,
            progress: Callable[[str], None] | None = None,
            on_iteration: Callable[[Iteration], None] | None = None) -> FitResult:
    """Fit the entries of ``params`` from ``theta_init`` (physical, inside ``bounds``).

    ``problem_factory(theta_start, render_spp=None, noise_weights=None)`` builds the
    :class:`FitProblem` whose lobe choices are made at ``theta_start``, rendering ``render_spp``
    (default: the fit's spp) with those residual weights. ``scan_entries`` are the indices of
    the ior entries to place by scanning (see the module docstring): the other entries get
    ``prefit_steps`` solver steps at the initial ior, the ior is scanned and refined, the other
    entries are solved with it held, and a last finer scan refines the ior at their solution.
    With ``weighted``, residuals are weighted by inverse variance from the scanned start on.
    With ``polish_spp``, the entries other than ior then get up to ``polish_steps`` more
    solver steps at that spp, and the errors come from renders at that spp.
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
    fine_spp = base_problem.spp * FINE_SPP_FACTOR
    fine_problem = problem_factory(theta, fine_spp) if scan_entries else None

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

    # Inverse-variance weights, from independent renders at the scanned start (weighting.py).
    weights = None
    if weighted:
        weights = noise_weights(problem_factory(start, WEIGHT_SPP), start, WEIGHT_SEEDS)
        renders += WEIGHT_SEEDS
        if progress is not None:
            progress(f"weights: inverse variance from {WEIGHT_SEEDS} renders of {WEIGHT_SPP} spp")
    problem = problem_factory(start, None, weights)
    stop_reason = "ior by scan only"
    if others or not scan_entries:
        free = others if scan_entries else list(range(len(names)))
        theta, its, stop_reason = _solve(problem, bounds, start, free, max_steps=max_steps,
                                         first_step=len(iterations), **kw)
        iterations += its
        solves += 1
    if scan_entries:
        fine_problem = problem_factory(theta, fine_spp, weights)
        for k in scan_entries:
            refine(k, 0.25 * (bounds.hi[k] - bounds.lo[k]) / (scan_points + 1), "final")
        if others:  # the other entries again, at the refined ior
            theta, its, stop_reason = _solve(problem, bounds, theta, others,
                                             max_steps=max_steps, first_step=len(iterations), **kw)
            iterations += its
            solves += 1
    if polish_spp and polish_spp != problem.spp:
        polish = problem_factory(theta, polish_spp, weights)
        free = others if scan_entries else list(range(len(names)))
        if free:
            if progress is not None:
                progress(f"polish: {', '.join(names[k] for k in free)} at {polish_spp} spp")
            theta, its, stop_reason = _solve(polish, bounds, theta, free, max_steps=polish_steps,
                                             first_step=len(iterations), max_dz=POLISH_MAX_DZ,
                                             scale_problem=problem, small_steps_to_stop=1, **kw)
            iterations += its
            solves += 1
        problem = polish
    value = theta.copy()

    th_value = jnp.asarray(value, jnp.float32)
    r, jac = problem.residual_and_jacobian(th_value, jac_seed)
    jac_other = None
    if jac_seed is not None:
        _, jac_other = problem.residual_and_jacobian(th_value, jac_seed + ERROR_SEED_OFFSET)
    channels = problem.target.pixels.shape[-1]
    cov_robust, cov_classical = covariance(np.asarray(jac), np.asarray(r), channels,
                                           None if jac_other is None else np.asarray(jac_other))
    one_jacobian, _ = covariance(np.asarray(jac), np.asarray(r), channels)
    loss = float(problem.loss(r))
    seed_check = problem.seed + 1 if check_seed is None else check_seed
    check_r = problem.residual(jnp.asarray(value, jnp.float32), seed=seed_check)
    fitted = problem.render_film(jnp.asarray(value, jnp.float32), seed_check, max(base_problem.spp, 16))
    renders += 2
    model = fitted if not problem.target.luminance_only else np.asarray(luminance(jnp.asarray(fitted)))[..., None]
    return FitResult(
        names=names, initial=np.asarray(theta_init, np.float64), start=start, value=value,
        stderr=np.sqrt(np.maximum(np.diag(cov_robust), 0.0)),
        stderr_classical=np.sqrt(np.maximum(np.diag(cov_classical), 0.0)),
        covariance=cov_robust, loss=loss, check_loss=float(problem.loss(check_r)),
        iterations=iterations, scan=scan, renders=renders,
        jacobians=len(iterations) + solves + (2 if jac_other is not None else 1),
        wall_s=time.perf_counter() - t_start, stop_reason=stop_reason,
        pixels_fitted=int(problem.pixel_ids.size), fitted_image=fitted,
        residual_image=(model - problem.target.pixels).astype(np.float32),
        extra={"stderr_one_jacobian": np.sqrt(np.maximum(np.diag(one_jacobian), 0.0)).tolist()},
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
