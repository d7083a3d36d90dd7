"""The fit: ior located by scans of an unbiased loss, the other parameters solved by
Gauss-Newton (optimistix) with forward-mode Jacobians, then all of them polished together at a
high spp; standard errors from J and r.

1. Prefit. The entries other than ior (Kt, ...) get a few solver steps at the initial ior: a
   scan with a badly wrong Kt can prefer the wrong ior basin.
2. Scan. Refraction makes the loss multimodal in ior (each ior puts the refracted image of the
   scene somewhere else), so each fitted ior is scanned over its range on ``scan_points``
   values, then on 9 points across the best one's neighbours (at 4x the spp; the window moves
   while its lowest point is at one end), and placed at the minimum of a parabola through the
   lowest five. The scanned loss is the cross product
   0.5 mean(r_A r_B) of two independent renders: unbiased for the noise-free loss, unlike the
   same-seed loss, whose render-noise term depends on ior. Every scan is profiled over the
   other entries (see _scan_ior; the coarse one with their Jacobian at each point): at fixed
   Kt the minimum in ior moves with Kt's error. An ``--init`` ior is not scanned.
3. Weights. From here on each residual is weighted by the inverse of its render variance,
   estimated from independent renders at the scanned start (generalised least squares, see
   weighting.py): the noisiest pixels (the light's reflection, caustics) no longer dominate.
4. Solve. Gauss-Newton (default) or Levenberg-Marquardt from optimistix, on the other entries
   with ior held, stepped one iteration at a time from Python so that each iteration is
   reported and recorded as it happens; residuals from the solve's seed and the Jacobian from an
   independent one (see problem.py); no step may change an unconstrained variable by more than
   1.5 (a colour channel from 0.5 to 0.82). It stops when optimistix's own test is met, after two
   accepted steps that move every parameter by less than ``xtol``, or after ``max_steps``.
   Then a last, narrower scan refines each ior at that solution (at the refining scans' spp
   when a polish follows, else at ``NO_POLISH_FINAL_SPP``), profiled over the other entries,
   which move with it; without a polish they are solved once more at the refined ior.
5. Polish. With ``polish_spp``, every entry, ior included, gets ``POLISH_STEPS`` (4)
   Gauss-Newton steps whose residuals render at that spp (Gauss-Newton whatever ``method``:
   Levenberg-Marquardt's test of each step would compare losses of different seeds), each
   with fresh seeds, and the estimate is the mean of the proposals of all steps but the first.
   A Gauss-Newton step from near the solution lands on it up to that step's render noise, so
   these proposals are independent estimates and their mean has a third of one's variance.
   That noise is mostly the residuals': a step is A^-1 J^T r, and a column's own noise e
   adds e^T r, whose variance relative to J^T r's is |e|^2 / |J|^2 (about 0.01 for Kt's
   forward-mode columns, 1 / gain - 1, about 2, for ior's differences; its attenuation is
   corrected below). So the Jacobians render at an eighth of the residuals' spp by default
   (experiments/bench_polish_step.py times a step at 8192 / 1024 spp against 2048 / 2048).
   The first step, whose proposal only starts the others, renders its residuals at a
   quarter of ``polish_spp``.
   At one fixed seed the loss along ior is jagged at the scale of a few thousandths (edges
   seen through the glass cross pixels), and Gauss-Newton iterates wander by about that much
   and never settle: the mean over fresh seeds is the estimate that wandering calls for.
   ior's column is the mean of two forward differences from independent seeds, scaled by
   their attenuation gain (see :meth:`FitProblem.residual_and_jacobian`): uncorrected, the
   column's noise inflates its norm and every ior step falls short by about half. From the
   second step on, each forward-mode column's gain comes from its cross product with the
   previous step's column (independent seeds; on scene1 Kt's are 0.98 to 1); ior's keeps its
   own two-seed gain, its slope changing too fast between points for a cross product. ior's
   step is capped at ``POLISH_MAX_IOR_STEP``. (Parabolas through the scans cannot give ior
   its last digit: on scene1 the residuals' squared slope in ior is 6 to 37 times larger just
   below 1.245 than around the true 1.25, and the vertex of a parabola through 5 points
   0.0074 apart sits 0.003 to 0.008 high.)
6. Errors. With a polish: the sandwich ``A^-1 B A^-1`` at its estimate. A is the mean cross
   product J_i^T J_j (i != j) of the averaged polish steps' Jacobians (from independent
   renders; uncorrected), whose expectation is the noise-free J^T J, and B = sum over pixels
   of g g^T, g = J_pixel^T r_pixel (a pixel's channels share their paths, so a pixel is the
   unit of independent noise), with r the mean of the averaged steps' residuals: the render
   noise of all of them and the target's in full, as in the estimate. The classical
   ``s^2 A^-1`` (s^2 = |r|^2 / (N - P)) is kept too. Without a polish, the same from two
   Jacobians at the solution, and a scanned ior's variance is replaced by that of its last
   scan's parabola minimum (:func:`parabola_minimum_stderr`, which holds the target's noise
   and the scan's own), the other entries keeping their distribution given ior.
7. Check. The loss at the solution with a fresh seed (with a polish, at its Jacobians' spp)
   is reported next to the solve's.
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
from .problem import FD_GAIN_MIN, FitProblem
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
    loss: float  # at the solution: of the polish steps' mean residual, else at the solve's seed
    check_loss: float  # at the solution, a fresh seed, check_spp samples per pixel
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
    check_spp: int = 0  # spp of the check render (the polish's Jacobian spp, else the solve's)

    def table(self) -> str:
        rows = [f"{'parameter':<22} {'initial':>9} {'fitted':>10} {'std err':>9}"]
        for i, n in enumerate(self.names):
            rows.append(f"{n:<22} {self.initial[i]:>9.4f} {self.value[i]:>10.5f} {self.stderr[i]:>9.2g}")
        return "\n".join(rows)


def covariance(jac: np.ndarray, r: np.ndarray, channels: int,
               jac_other: np.ndarray | list[np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(robust, classical) covariance of least-squares estimates from J (N, P) and r (N,), with
    rows in pixel-major order of ``channels`` each (see the module docstring).

    With ``jac_other``, one or more further Jacobian estimates (N, P) from renders independent
    of ``jac``'s and of each other, the normal matrix is the mean of the cross products
    J_i^T J_j over all pairs i != j (symmetric) and the scores use the mean Jacobian. A Jacobian
    estimated from a render is noisy (the ior column of finite differences across edges seen
    through the glass above all), and J^T J of one estimate adds that noise's variance to the
    curvature, which makes the standard errors too small; each cross product's expectation is
    the noise-free J^T J, and more pairs make it less noisy."""
    jac = np.asarray(jac, np.float64)
    r = np.asarray(r, np.float64)
    n, p = jac.shape
    if jac_other is None:
        a = jac.T @ jac
        j_mean = jac
    else:
        others = [jac_other] if isinstance(jac_other, np.ndarray) else list(jac_other)
        js = [jac] + [np.asarray(j, np.float64) for j in others]
        total = sum(js)
        # sum over i != j of J_i^T J_j = (sum J)^T (sum J) - sum J_i^T J_i
        a = (total.T @ total - sum(j.T @ j for j in js)) / (len(js) * (len(js) - 1))
        j_mean = total / len(js)
    a_inv = np.linalg.pinv(a)
    s2 = float(r @ r) / max(n - p, 1)
    g = (j_mean * r[:, None]).reshape(-1, channels, p).sum(axis=1)  # per-pixel scores
    b = g.T @ g
    return a_inv @ b @ a_inv, s2 * a_inv


FINE_POINTS = 9
NO_POLISH_FINAL_SPP = 512  # spp of the last ior scan without a polish (with one: the refining scans' spp)
POLISH_JACOBIAN_DIVISOR = 8  # the polish's Jacobians render at polish_spp / this by default
POLISH_FIRST_STEP_DIVISOR = 4  # the polish's first step (not averaged) renders its residuals at polish_spp / this
MAX_DZ = 1.5  # largest change of any unconstrained entry in one step
Z_LIMIT = 12.0  # |z| beyond this is within 6e-6 of a range's end: the solve stops there
FINE_SPP_FACTOR = 4  # the refining scans render this many times the solve's spp
POLISH_MAX_DZ = 1.0  # step cap of the polish, which starts near the solution
POLISH_STEPS = 4  # the polish's steps; the mean of all but the first's proposals is the estimate
FRESH_SEED_STRIDE = 5_000_011  # seed offset between the polish's steps
POLISH_MAX_IOR_STEP = 0.01  # largest change of a scanned ior in one polish step (a third of the last scan's window)
ERROR_SEED_OFFSET = 2_000_029  # the errors' second Jacobian seed, after the solve's jac_seed
PROFILE_SEED_OFFSET = 3_000_017  # seed of the profiled scans' Jacobian, after the solve's seed
WEIGHT_SPP = 64  # spp of each render of the weights' variance estimate
WEIGHT_SEEDS = 16  # renders of the weights' variance estimate


def _parabola_window(y: np.ndarray) -> slice:
    """The (up to) 5 points around the lowest ``y`` that the parabola is fitted to."""
    i = int(np.argmin(y))
    return slice(max(0, i - 2), min(len(y), i + 3))


def parabola_minimum(x: np.ndarray, y: np.ndarray) -> float:
    """Minimum of the least-squares parabola through the 5 points around the lowest ``y``
    (the lowest point itself if the parabola opens downward or its vertex leaves them)."""
    w = _parabola_window(y)
    xs, ys = np.asarray(x[w], np.float64), np.asarray(y[w], np.float64)
    if len(xs) >= 3:
        c2, c1, _ = np.polyfit(xs, ys, 2)
        if c2 > 0:
            v = -c1 / (2.0 * c2)
            if xs.min() <= v <= xs.max():
                return float(v)
    return float(x[int(np.argmin(y))])


def parabola_minimum_stderr(x: np.ndarray, per_pixel: np.ndarray) -> float:
    """Standard error of :func:`parabola_minimum` of the loss ``per_pixel.sum(1)`` along ``x``,
    from its pixels' contributions ``per_pixel`` (points, K) (NaN where there is no vertex).

    The vertex v = -c1 / (2 c2) of the parabola fitted to L = sum over pixels of l_p is, to first
    order, v + a . dL with a = -(M_1 + 2 v M_0) / (2 c2) (M the least-squares map from L to
    (c2, c1, c0)): a sum over pixels of u_p = a . l_p, and the u_p sum to exactly 0 at the
    vertex. Pixels carry independent noise (render and target), so Var(v) is estimated by
    sum_p u_p^2: the sandwich of an M-estimator whose estimating equation is the smoothed
    slope of the loss. It holds every noise the scan sees, the target's included."""
    total = per_pixel.sum(axis=1)
    w = _parabola_window(total)
    xs = np.asarray(x[w], np.float64)
    if len(xs) < 3:
        return float("nan")
    m = np.linalg.pinv(np.stack([xs**2, xs, np.ones_like(xs)], axis=1))  # (3, n): L -> (c2, c1, c0)
    c2, c1, _ = m @ total[w]
    if not c2 > 0:
        return float("nan")
    v = -c1 / (2.0 * c2)
    if not xs.min() <= v <= xs.max():
        return float("nan")
    a = -(m[1] + 2.0 * v * m[0]) / (2.0 * c2)
    u = a @ np.asarray(per_pixel[w], np.float64)
    return float(np.sqrt(np.sum(u**2)))


def bounded_step(jac: np.ndarray, r: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 pinv: np.ndarray | None = None) -> np.ndarray:
    """The step s (F,) minimising |r + J s|^2 with lo <= s <= hi (J (N, F)): the unconstrained
    solution, then entries that leave their range are held at its end and the rest solved
    again (at most F times; an active-set pass that is exact when at most one bound binds)."""
    s = -(pinv @ r) if pinv is not None else -np.linalg.lstsq(jac, r, rcond=None)[0]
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


def _scan_ior(problem: FitProblem, theta: np.ndarray, k: int, values: np.ndarray, jac_seed: int | None,
              progress: Callable[[str], None] | None,
              profile: np.ndarray | Callable[[np.ndarray], np.ndarray] | None = None,
              step_range: tuple[np.ndarray, np.ndarray] | None = None,
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Loss at each of ``values`` of entry ``k``, each fitted pixel's part of it (points, K) and,
    with ``profile``, the step of the other entries at each point (points, F).

    With ``jac_seed`` the loss is the cross product 0.5 mean(r_A r_B) of two independent
    renders, an unbiased estimate of the noise-free loss (plus a constant), which the same-seed
    loss is not (see problem.py). ``profile`` (N, F), the Jacobian of F other entries (from a
    third, independent render; or a function giving it at each point's parameters), makes it
    the profile loss: each residual vector is first
    projected off those columns, r - J (J^+ r), which is the residual after a linearised
    least-squares step J^+ r of the other entries at that point, kept inside ``step_range``
    (the others' ranges less their values; :func:`bounded_step`). Its minimum is then the
    joint estimate of entry ``k``, free of the bias that the others' errors give a scan at
    fixed values (ior and Kt[0] of scene1 correlate at about -0.6). Without the range, a
    linear step could take a Kt channel above 1 and make a wrong ior look good."""
    points = len(values)
    per_pixel = np.zeros((points, problem.pixel_ids.size))
    channels = problem.target.pixels.shape[-1]
    jac_per_point = callable(profile)
    jac = None if profile is None or jac_per_point else np.asarray(profile, np.float64)
    pinv = None if jac is None else np.linalg.pinv(jac)
    steps = None

    def project(r: np.ndarray, i: int) -> np.ndarray:
        if pinv is None:
            return r
        if step_range is None:
            step = -(pinv @ r)
        else:
            step = bounded_step(jac, r, step_range[0], step_range[1], pinv)
        steps[i] += 0.5 * step if jac_seed is not None else step
        return r + jac @ step

    for i, v in enumerate(values):
        t = theta.copy()
        t[k] = v
        th = jnp.asarray(t, jnp.float32)
        if jac_per_point:
            jac = np.asarray(profile(t), np.float64)
            pinv = np.linalg.pinv(jac)
        if jac is not None and steps is None:
            steps = np.zeros((points, jac.shape[1]))
        r_a = np.asarray(problem.residual(th), np.float64)
        r_b = r_a if jac_seed is None else np.asarray(problem.residual(th, seed=jac_seed), np.float64)
        p_a = project(r_a, i)
        p_b = p_a if jac_seed is None else project(r_b, i)
        per_pixel[i] = 0.5 * (p_a * p_b).reshape(-1, channels).sum(axis=1) / problem.n_residuals
        if progress is not None:
            progress(f"scan {i + 1}/{points}: ior {v:.4f}  loss {per_pixel[i].sum():.6g}")
    return values, per_pixel.sum(axis=1), per_pixel, steps


def _solve(problem: FitProblem, bounds: Bounds, start: np.ndarray, free: list[int], *, max_steps: int,
           xtol: float, method: str, jac_seed: int | None, names: list[str], t_start: float,
           first_step: int, progress, on_iteration, max_dz: float = MAX_DZ,
           scale_problem: FitProblem | None = None, small_steps_to_stop: int = 2,
           max_dtheta: dict[int, float] | None = None,
           corrected: bool = False, fresh_seeds: bool = False, first_step_spp: int | None = None,
           record: list[dict] | None = None) -> tuple[np.ndarray, list[Iteration], str]:
    """Solve for the entries ``free`` of the parameter vector, the others held at ``start``.

    The column scaling comes from ``scale_problem``'s Jacobian (default ``problem``'s): a cheaper,
    lower-spp problem does as well, since the scaling only has to be about right.
    ``max_dtheta`` caps the change of some entries (physical units) in one step. With
    ``corrected`` the forward-difference columns are attenuation-corrected (see
    :meth:`FitProblem.residual_and_jacobian`). With ``fresh_seeds``, step i renders with seeds
    offset by ``i * FRESH_SEED_STRIDE`` (residuals and Jacobian alike), so that each step's
    proposal is an independent estimate (see the polish in :func:`run_fit`); ``record`` then
    receives, per evaluation, its residuals, uncorrected Jacobian and gains, and the proposal
    that followed. ``first_step_spp`` renders the first step's residuals at that spp instead
    of the problem's."""
    free_idx = jnp.asarray(free, jnp.int32)
    z_start = bounds.to_z(start)
    z_full = jnp.asarray(z_start)
    # optimistix's LM damps with lambda * identity. Scaling each unconstrained entry so that its
    # Jacobian column has unit norm at the start makes that Marquardt's scaling (damping in
    # proportion to each parameter's own curvature), so that a parameter with a weak signal
    # (a Kt channel) is not held still by the damping a strong one (ior) needs; it also
    # conditions Gauss-Newton's normal equations.
    r0, jac0 = (scale_problem or problem).residual_and_jacobian(jnp.asarray(start, jnp.float32), jac_seed,
                                                                tuple(free), corrected)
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

    def host_residual(theta, seeds):
        return np.asarray(problem.residual(theta, seed=int(seeds[0]), spp=int(seeds[2])), np.float32)

    last_eval: dict[str, np.ndarray] = {}
    # The first step evaluates at the start, where the scaling's Jacobian was just computed (by
    # this problem unless scale_problem is given): reuse it rather than render it again. The
    # start comes back through the z map, so it matches to float32 rounding, not bit for bit.
    first_eval = None if scale_problem is not None else (np.asarray(start, np.float32), r0, jac0)

    def host_residual_and_jacobian(theta, seeds):
        nonlocal first_eval
        if first_eval is not None and np.allclose(theta, first_eval[0], rtol=1e-6, atol=0.0):
            r, jac = first_eval[1:]  # already corrected if ``corrected``
            raw, gain = np.asarray(jac, np.float64), None
        else:
            r, raw, gain = problem.residual_jacobian_gain(theta, int(seeds[1]), tuple(free), seed=int(seeds[0]),
                                                          spp=int(seeds[2]))
            raw, gain = np.asarray(raw, np.float64), np.asarray(gain, np.float64)
            prev = last_eval.get("raw_jac")
            if corrected and fresh_seeds and prev is not None:
                # The previous step's Jacobian came from independent seeds at a nearby point:
                # (J_k . J_k-1) / |J_k|^2 per column is the share of |J_k|^2 that is not J_k's
                # own noise (a forward-mode Kt column of a dim channel is noisy too). The
                # difference columns keep their own gain, from two seeds at this point: ior's
                # slope changes too fast between points for the cross product to measure it.
                cross = np.einsum("np,np->p", raw, np.asarray(prev, np.float64))
                norm2 = np.einsum("np,np->p", raw, raw)
                ok = (norm2 > 0) & ~np.isin(np.arange(raw.shape[1]), list(problem.fd_steps))
                gain[ok] = np.clip(cross[ok] / norm2[ok], FD_GAIN_MIN, 1.0)
            jac = raw * gain[None, :] if corrected else raw
        first_eval = None
        last_eval.update(r=np.asarray(r, np.float32), jac=np.asarray(jac, np.float32),
                         raw_jac=raw.astype(np.float32), gain=gain)
        return last_eval["r"], last_eval["jac"]

    @jax.custom_jvp
    def residual_y(y, seeds):
        return jax.pure_callback(host_residual, r_struct, bounds.to_theta(z_of(y)), seeds)

    @residual_y.defjvp
    def _(primals, tangents):
        (y, seeds), (dy, _) = primals, tangents
        z = z_of(y)
        r, jac = jax.pure_callback(host_residual_and_jacobian, (r_struct, j_struct), bounds.to_theta(z), seeds)
        jac_y = (jac * bounds.dtheta_dz(z)[None, :])[:, free_idx] * z_scale[None, :]
        return r, jac_y @ dy

    def fn(y, args):
        return residual_y(y, args), None

    base_seeds = (problem.seed, problem.seed if jac_seed is None else jac_seed)

    def seeds_of(i: int) -> jax.Array:
        """Step i's (residual seed, Jacobian seed, residual spp)."""
        off = i * FRESH_SEED_STRIDE if fresh_seeds else 0
        spp = first_step_spp if (i == 0 and first_step_spp) else problem.spp
        return jnp.asarray([(base_seeds[0] + off) % 2**32, (base_seeds[1] + off) % 2**32, spp], jnp.uint32)

    solver = optx.GaussNewton(rtol=1e-6, atol=1e-8) if method == "gauss-newton" else \
        optx.LevenbergMarquardt(rtol=1e-6, atol=1e-8)
    options: dict = {"jac": "fwd"}
    tags: frozenset = frozenset()
    y = jnp.asarray(z_start[free]) / z_scale
    f_struct = jax.ShapeDtypeStruct((problem.n_residuals,), jnp.float32)
    state = solver.init(fn, y, seeds_of(0), options, f_struct, None, tags)
    step = eqx.filter_jit(lambda y, s, a: solver.step(fn, y, a, options, s, tags))
    terminate = eqx.filter_jit(lambda y, s, a: solver.terminate(fn, y, a, options, s, tags))

    iterations: list[Iteration] = []
    stop_reason = f"reached max_steps = {max_steps}"
    prev_accepted = None
    small_steps = 0
    for i in range(max_steps):
        y_eval = state.y_eval
        y_prev = y
        y, state, _ = step(y, state, seeds_of(i))
        done, _result = terminate(y, state, seeds_of(i))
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
        if max_dtheta:
            dth = np.abs(np.asarray(bounds.to_theta(z_of(state.y_eval)), np.float64) - theta_acc)
            ratio = max(dth[k] / cap for k, cap in max_dtheta.items())
            if np.isfinite(ratio) and ratio > 1.0:
                state = eqx.tree_at(lambda st: st.y_eval, state, y + (state.y_eval - y) / ratio)
        if record is not None and "r" in last_eval:
            record.append({"r": last_eval["r"], "jac": last_eval["raw_jac"], "gain": last_eval["gain"],
                           "proposal": np.asarray(bounds.to_theta(z_of(state.y_eval)), np.float64)})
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
            scan_spp: int | None = None,
            max_steps: int = 40, xtol: float = 1e-4, check_seed: int | None = None,
            method: str = "gauss-newton", decorrelate: bool = True, prefit_steps: int = 6,
            weighted: bool = True, polish_spp: int | None = None, polish_steps: int = POLISH_STEPS,
            polish_jacobian_spp: int | None = None,
            progress: Callable[[str], None] | None = None,
            on_iteration: Callable[[Iteration], None] | None = None) -> FitResult:
    """Fit the entries of ``params`` from ``theta_init`` (physical, inside ``bounds``).

    ``problem_factory(theta_start, render_spp=None, noise_weights=None, jacobian_spp=None)``
    builds the :class:`FitProblem` whose lobe choices are made at ``theta_start``, rendering
    ``render_spp`` (default: the fit's spp; its Jacobians ``jacobian_spp``, default the same)
    with those residual weights. ``scan_entries`` are the indices of
    the ior entries to place by scanning (see the module docstring; the coarse scan renders at
    ``scan_spp``, default the fit's spp, the refining scans at 4x that): the other entries get
    ``prefit_steps`` solver steps at the initial ior, the ior is scanned and refined, the other
    entries are solved with it held, and a last finer scan refines the ior at their solution.
    With ``weighted``, residuals are weighted by inverse variance from the scanned start on.
    With ``polish_spp``, every entry then gets ``polish_steps`` Gauss-Newton steps whose residuals
    render at that spp, with fresh seeds, and their Jacobians at ``polish_jacobian_spp``
    (default ``polish_spp / POLISH_JACOBIAN_DIVISOR``), the estimate and its errors coming from
    those steps (module docstring, 5 and 6); it needs at least 3 steps.
    """
    t_start = time.perf_counter()
    names = entry_names(params)
    theta = np.asarray(theta_init, np.float64).copy()
    renders = 0
    scan: dict[str, dict[str, list[float]]] = {}
    scan_stderr: dict[int, float] = {}  # entry -> standard error of its last refined scan's minimum
    jacobians = 0  # render + Jacobian evaluations outside the solver steps (the profiled scans')
    iterations: list[Iteration] = []
    base_problem = problem_factory(theta)
    jac_seed = base_problem.seed + 1_000_003 if decorrelate else None
    scale_jacobians = 0  # Jacobians of a solve's column scaling not reused by its first step
    kw = dict(xtol=xtol, method=method, jac_seed=jac_seed, names=names, t_start=t_start,
              progress=progress, on_iteration=on_iteration)
    others = [i for i in range(len(names)) if i not in scan_entries]
    per_point = 2 if jac_seed is not None else 1
    scan_spp = scan_spp or base_problem.spp
    fine_spp = scan_spp * FINE_SPP_FACTOR
    fine_problem = problem_factory(theta, fine_spp) if scan_entries else None

    def step_range(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """How far the other entries may step from ``t`` (their ranges, less a sliver at the ends)."""
        lo_o, hi_o = bounds.lo[others], bounds.hi[others]
        margin = 1e-4 * np.where(np.isfinite(hi_o - lo_o), hi_o - lo_o, 1.0)
        return lo_o + margin - t[others], hi_o - margin - t[others]

    def refine(k: int, half_width: float, tag: str, scan_problem: FitProblem, points: int = FINE_POINTS) -> None:
        """Scan ``points`` values across theta[k] +- half_width, profiled over the other entries
        (see _scan_ior; their Jacobian from one render at the window's centre); while the lowest
        is at an end of the window (and the range goes on), move the window there (at most 4
        moves). theta[k] goes to the parabola's minimum, the others to their step there."""
        nonlocal renders, jacobians
        lo, hi = bounds.lo[k] + 1e-3, bounds.hi[k] - 1e-3
        centre = theta[k]
        all_v, all_l = [], []
        for _ in range(5):
            fine = np.linspace(max(lo, centre - half_width), min(hi, centre + half_width), points)
            profile = None
            if others:
                t = theta.copy()
                t[k] = centre
                _, jac = scan_problem.residual_and_jacobian(jnp.asarray(t, jnp.float32),
                                                            scan_problem.seed + PROFILE_SEED_OFFSET, tuple(others))
                profile = np.asarray(jac, np.float64)[:, others]
                jacobians += 1
            f_values, f_losses, f_pixels, f_steps = _scan_ior(scan_problem, theta, k, fine, jac_seed, progress,
                                                              profile, step_range(theta))
            renders += points * per_point
            all_v.append(f_values)
            all_l.append(f_losses)
            i = int(np.argmin(f_losses))
            at_end = (i == 0 and fine[0] > lo) or (i == points - 1 and fine[-1] < hi)
            if not at_end:
                break
            centre = fine[i]
        theta[k] = parabola_minimum(f_values, f_losses)
        scan_stderr[k] = parabola_minimum_stderr(f_values, f_pixels)
        if f_steps is not None:
            step = np.array([np.interp(theta[k], f_values, f_steps[:, j]) for j in range(len(others))])
            lo_s, hi_s = step_range(theta)
            theta[others] = theta[others] + np.clip(step, lo_s, hi_s)
        scan.setdefault(names[k], {})[tag] = {"values": np.concatenate(all_v).tolist(),
                                              "loss": np.concatenate(all_l).tolist(), "minimum": float(theta[k]),
                                              "stderr": scan_stderr[k], "profiled": f_steps is not None}

    if scan_entries:
        if others and prefit_steps > 0:
            theta, its, _ = _solve(base_problem, bounds, theta, others, max_steps=prefit_steps,
                                   first_step=0, **kw)
            iterations += its
        scan_problem = problem_factory(theta, scan_spp)

        def coarse_profile(t: np.ndarray) -> np.ndarray:
            _, j = scan_problem.residual_and_jacobian(jnp.asarray(t, jnp.float32),
                                                      scan_problem.seed + PROFILE_SEED_OFFSET, tuple(others))
            return np.asarray(j, np.float64)[:, others]

        for k in scan_entries:
            lo, hi = bounds.lo[k], bounds.hi[k]
            values, losses, _, _ = _scan_ior(scan_problem, theta, k, np.linspace(lo, hi, scan_points + 2)[1:-1],
                                             jac_seed, progress, coarse_profile if others else None,
                                             step_range(theta) if others else None)
            renders += scan_points * per_point
            jacobians += scan_points if others else 0
            theta[k] = values[int(np.argmin(losses))]
            scan[names[k]] = {"coarse": {"values": values.tolist(), "loss": losses.tolist()}}
            refine(k, (hi - lo) / (scan_points + 1), "fine", fine_problem)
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
    if scan_entries:
        fine_problem = problem_factory(theta, fine_spp, weights)
        final_spp = fine_spp if polish_spp else max(fine_spp, NO_POLISH_FINAL_SPP)
        final_problem = problem_factory(theta, final_spp, weights) if final_spp != fine_spp else fine_problem
        if progress is not None:
            progress(f"final ior scan at {final_problem.spp} spp")
        for k in scan_entries:
            refine(k, 0.25 * (bounds.hi[k] - bounds.lo[k]) / (scan_points + 1), "final", final_problem)
        if others and not polish_spp:  # the other entries again, at the refined ior (else the polish does)
            theta, its, stop_reason = _solve(problem, bounds, theta, others,
                                             max_steps=max_steps, first_step=len(iterations), **kw)
            iterations += its
    polished = bool(polish_spp)
    polish_evals: list[dict] = []
    if polished:
        jac_spp = polish_jacobian_spp or max(problem.spp, polish_spp // POLISH_JACOBIAN_DIVISOR)
        polish = problem_factory(theta, polish_spp, weights, jacobian_spp=jac_spp)
        free = others + scan_entries
        if progress is not None:
            progress(f"polish: {', '.join(names[k] for k in free)} at {polish.spp} spp (Jacobians at "
                     f"{polish.jacobian_spp}), {polish_steps} steps with fresh seeds")
        theta, its, stop_reason = _solve(polish, bounds, theta, free, max_steps=polish_steps,
                                         first_step=len(iterations), max_dz=POLISH_MAX_DZ,
                                         scale_problem=problem, small_steps_to_stop=polish_steps + 1,
                                         max_dtheta={k: POLISH_MAX_IOR_STEP for k in scan_entries},
                                         corrected=True, fresh_seeds=True, record=polish_evals,
                                         first_step_spp=max(jac_spp, polish_spp // POLISH_FIRST_STEP_DIVISOR),
                                         **{**kw, "method": "gauss-newton"})
        iterations += its
        scale_jacobians += 1
        problem = polish
    averaged = polish_evals[1:] if len(polish_evals) >= 3 else []
    if averaged:
        # Each polish step renders with fresh seeds, so each proposal after the first is an
        # independent Gauss-Newton estimate from the one before (a full step, the columns being
        # attenuation-corrected); their mean has the render noise of all of them.
        value = np.mean([e["proposal"] for e in averaged], axis=0)
        stop_reason = f"mean of the last {len(averaged)} of {len(polish_evals)} polish steps (fresh seeds)"
    else:
        value = theta.copy()
    th_value = jnp.asarray(value, jnp.float32)
    channels = problem.target.pixels.shape[-1]
    if averaged:
        # The averaged estimate's residual is the mean of its steps' residuals (render noise / n,
        # the target's in full); the normal matrix is the mean cross product of those steps'
        # Jacobians, from independent seeds (uncorrected: a cross product has no attenuation).
        r = np.mean([np.asarray(e["r"], np.float64) for e in averaged], axis=0)
        jacs = []
        for e in averaged:
            j = np.zeros((problem.n_residuals, len(names)))
            j[:, free] = np.asarray(e["jac"], np.float64)[:, free]
            jacs.append(j)
        jac, jac_other = jacs[-1], jacs[:-1]
        error_jacobians = 0
    else:
        solved = [k for k in range(len(names)) if k not in scan_entries]
        # Without a polish, a scanned entry's column (forward differences) at the refining
        # scans' spp, the others at the final problem's; ior's column is only needed for the
        # regression of the others on ior (below).
        col_problem = fine_problem if scan_entries else None

        def jacobian_at(seed_j: int | None) -> tuple[np.ndarray, np.ndarray]:
            if solved:
                r_j, j = problem.residual_and_jacobian(th_value, seed_j, tuple(solved))
            else:
                r_j, j = problem.residual(th_value), np.zeros((problem.n_residuals, len(names)))
            j = np.array(j, np.float64)
            if col_problem is not None:
                _, j_scan = col_problem.residual_and_jacobian(th_value, seed_j, tuple(scan_entries))
                j[:, scan_entries] = np.asarray(j_scan, np.float64)[:, scan_entries]
            return np.asarray(r_j, np.float64), j

        r, jac = jacobian_at(jac_seed)
        jac_other = None if jac_seed is None else jacobian_at(jac_seed + ERROR_SEED_OFFSET)[1]
        error_jacobians = 2 if jac_other is not None else 1
    cov_robust, cov_classical = covariance(jac, r, channels, jac_other)
    one_jacobian, _ = covariance(jac, r, channels)
    stderr_jacobian = np.sqrt(np.maximum(np.diag(cov_robust), 0.0))
    # Without a polish of ior, a scanned ior's variance is that of its scan's parabola minimum
    # (parabola_minimum_stderr), not the Jacobian's, which describes a Gauss-Newton estimate
    # that ior never had. The others keep their distribution given ior:
    # C += (v - C_kk) b b^T, b = C[:, k] / C_kk.
    for k in ([] if averaged else scan_entries):
        v = scan_stderr.get(k, float("nan"))
        for cov in (cov_robust, cov_classical):
            if np.isfinite(v) and cov[k, k] > 0:
                b = cov[:, k] / cov[k, k]
                cov += (v**2 - cov[k, k]) * np.outer(b, b)
    loss = float(problem.loss(r))
    seed_check = problem.seed + 1 if check_seed is None else check_seed
    check_spp = problem.jacobian_spp  # with a polish, its Jacobians' spp: a check, not a second estimate
    check_r = problem.residual(jnp.asarray(value, jnp.float32), seed=seed_check, spp=check_spp)
    fitted = problem.render_film(jnp.asarray(value, jnp.float32), seed_check, max(base_problem.spp, 16))
    renders += 2
    model = fitted if not problem.target.luminance_only else np.asarray(luminance(jnp.asarray(fitted)))[..., None]
    return FitResult(
        names=names, initial=np.asarray(theta_init, np.float64), start=start, value=value,
        stderr=np.sqrt(np.maximum(np.diag(cov_robust), 0.0)),
        stderr_classical=np.sqrt(np.maximum(np.diag(cov_classical), 0.0)),
        covariance=cov_robust, loss=loss, check_loss=float(problem.loss(check_r)), check_spp=int(check_spp),
        iterations=iterations, scan=scan, renders=renders,
        jacobians=jacobians + len(iterations) + scale_jacobians + error_jacobians,
        wall_s=time.perf_counter() - t_start, stop_reason=stop_reason,
        pixels_fitted=int(problem.pixel_ids.size), fitted_image=fitted,
        residual_image=(model - problem.target.pixels).astype(np.float32),
        extra={"stderr_one_jacobian": np.sqrt(np.maximum(np.diag(one_jacobian), 0.0)).tolist(),
               "stderr_jacobian": stderr_jacobian.tolist(),
               "stderr_scan": {names[k]: scan_stderr.get(k, float("nan")) for k in scan_entries},
               # the spread of the averaged polish proposals over their fresh seeds: render noise
               # only (the target's is common to them), a check on the sandwich's render part
               "stderr_polish_seeds": (np.std([e["proposal"] for e in averaged], axis=0, ddof=1)
                                       / np.sqrt(len(averaged))).tolist() if averaged else None,
               "polish_jacobian_spp": problem.jacobian_spp if polished else None,
               # per polish step, the attenuation gain applied to each Jacobian column (1: none)
               "polish_gains": [None if e["gain"] is None else np.asarray(e["gain"]).tolist()
                                for e in polish_evals]},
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
