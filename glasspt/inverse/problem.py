"""The fit's residuals and Jacobians: renders of a fixed number of fitted pixels, compiled once.

Residuals ``r = w * (g * render(theta) - target)`` per pixel and channel (against the render's
luminance for a Y-only target), flattened pixel-major to (M * C,), where ``w`` is the square
root of the mask times the inverse-variance weight (:mod:`glasspt.inverse.weighting`) and ``g``
the pixel's view's gain per channel (exposure times white balance; 1 unless the fit has gain
entries, which follow the material entries in theta, three per view). A pixel id is
``v * npix + y * W + x`` for pixel (x, y) of view v (one view: the film's flat index). Every
render of a fit draws the same number M of pixels (all the fitted ones, or a fresh subset per
step when the object covers more; see :mod:`glasspt.inverse.loop`), so one compiled function
serves the global step, the weights, every loop step and the final film.

Renders use lobe choices made with a material table given as an argument (stop-gradient; the
loop passes its current point), and either lane refill with Russian roulette whose survival
probabilities come from that table too (``roulette="albedo"`` of
:class:`glasspt.integrator.path.TraceConfig`: the default, paths end where they stop carrying
light and free their lane; on one device) or the fixed-length loop without roulette (split
over several local devices). Either way, at a fixed seed the residuals are a smooth function
of theta, except where a path changes its discrete structure (:mod:`glasspt.gradcheck`): no
survival decision depends on theta.

Jacobian columns come from forward mode, except for ior: forward mode leaves out the edges of
the scene seen through the glass that move as ior bends the rays, a bias of several standard
errors in a fit; a difference over ``fd_steps[k]`` at one seed sees them cross pixels. Such a
column is noisy, and a Gauss-Newton step divides by its squared norm, noise included: the step
falls short by |J_k|^2 / (|J_k|^2 + noise) (attenuation, as in a regression on a regressor with
errors). So a difference column is the mean of two forward differences from independent seeds,
c_1 and c_2, and comes with their cross product c_1 . c_2, an unbiased estimate of the
noise-free |J_k|^2 (:func:`attenuation_gain` turns it into the column's correction).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..integrator.caches import LRUCache
from ..mathutil import luminance
from ..params import Param, set_vector

SEPARABLE_FIELDS = ("Kt",)  # fields whose channel c reaches only channel c of the render
CHUNK_PATHS = 1 << 16  # paths per traced chunk, at most (about the fastest size on CPU)
MAX_CHUNK_SPP = 64
GAIN_MIN = 0.05  # least attenuation correction of a difference column
# Vertex from which the fit's lane-refill renders play albedo roulette: later costs less time
# per path and adds less variance (docs/fit.md, experiments/fit_step_efficiency.py).
FIT_RR_DEPTH = 5
# Paths in flight in the fit's lane-refill renders on a CPU. A render of a few hundred pixels
# at 64 spp has only ~20k paths: with the full renderer's 32k lanes every lane starts at once
# and the loop runs the longest path's bounces over lanes that are mostly idle (4x the time);
# on CPU 4096 lanes trace as fast as 32k at 2048 spp (docs/fit.md). Other platforms keep the
# renderer's lane count.
CPU_FIT_LANES = 4096
# With Embree a mesh is traced on the host, one callback per bounce of all lanes, and more lanes
# share that call's fixed cost: on the bunny's 512 pixels a loop step took 28 s with 16k lanes
# against 36 s with 4096, a 64-spp scan render the same (experiments/fit_lanes.py).
CPU_FIT_LANES_HOST_MESH = 16384
# The compiled renders of this many problems are kept: a later model of the same problem (the
# next fit of one scene, from another start or on another target) calls them, not a fresh
# compile of its own, which would also keep its executables' memory maps for the process's life.
SHARED_MODELS = 4
_COMPILED: LRUCache[tuple] = LRUCache(SHARED_MODELS)


def attenuation_gain(cross: np.ndarray, norm2: np.ndarray) -> np.ndarray:
    """(P,) the factor that removes a column's noise from its squared norm:
    ``clip(cross / norm2, GAIN_MIN, 1)`` (1 for a column of zeros). Given sums of several
    steps' ``cross`` and ``norm2`` (each column's |J_k|^2), it is their pooled factor."""
    return np.where(norm2 > 0, np.clip(cross / np.maximum(norm2, 1e-30), GAIN_MIN, 1.0), 1.0)


def residual_of(img: Array, target: Array, w: Array, luminance_only: bool) -> Array:
    """(M * C,) weighted residuals ``w * (model - target)`` of an (M, 3) render."""
    model = luminance(img)[..., None] if luminance_only else img
    return jnp.reshape(w * (model - target), (-1,))


class PixelModel:
    """Compiled renders, residuals and Jacobians of ``pixels`` pixels at a time.

    ``fd_steps`` maps entry index -> difference step (physical units) for the difference
    columns. Renders trace ``chunk`` samples per pixel per pass in a loop whose count is an
    argument, so every spp (rounded up to a multiple of ``chunk``, :meth:`spp_of`) shares a
    compile; pixel ids, targets, weights, seeds and the lobe-choice table are arguments too."""

    def __init__(self, renderer, params: list[Param], fd_steps: dict[int, float], luminance_only: bool,
                 pixels: int, refill: bool | None = None, rr_depth: int = FIT_RR_DEPTH,
                 lanes: int | None = None, gain_views: int = 0) -> None:
        self.renderer = renderer
        # Lane refill runs on the default device; with several, the fixed loop shards its passes.
        self.refill = len(renderer.device_plan.devices) == 1 if refill is None else bool(refill)
        self.refill_cfg = renderer.cfg._replace(rr_depth=int(rr_depth), roulette="albedo")
        on_cpu = all(d.platform == "cpu" for d in renderer.device_plan.devices)
        cpu_lanes = CPU_FIT_LANES_HOST_MESH if renderer.backend_name == "embree" else CPU_FIT_LANES
        self.lanes = int(lanes or (cpu_lanes if on_cpu else max(renderer.lanes, CPU_FIT_LANES)))
        self.params = list(params)
        self.fd_steps = dict(fd_steps)
        self.luminance_only = luminance_only
        self.pixels = int(pixels)
        cap = max(1, CHUNK_PATHS // self.pixels)
        self.chunk = min(MAX_CHUNK_SPP, 1 << (cap.bit_length() - 1))
        self.n_materials = int(sum(p.size for p in params))
        self.gain_views = int(gain_views)
        self.n_entries = self.n_materials + 3 * self.gain_views
        problem = (renderer.config_fingerprint(), tuple(d.id for d in renderer.device_plan.devices),
                   tuple(self.params), tuple(sorted(self.fd_steps.items())), luminance_only, self.pixels,
                   self.refill, self.refill_cfg, self.lanes, self.gain_views)
        self._image: jax.stages.Wrapped
        self._rj: dict[tuple[int, ...], jax.stages.Wrapped]
        self._image, self._rj = _COMPILED.get_or_make(problem, lambda: (jax.jit(self._image_fn), {}))

    def chunks_of(self, spp: int) -> int:
        return max(1, -(-int(spp) // self.chunk))

    def spp_of(self, spp: int) -> int:
        """The spp a render asked for ``spp`` gets (rounded up to a multiple of the chunk)."""
        return self.chunks_of(spp) * self.chunk

    def _render(self, mats, select, ids, seed, n_chunks):
        if self.refill:
            return self.renderer.render_pixels_refill_jax(mats, ids, n_chunks * self.chunk, seed, select,
                                                          cfg=self.refill_cfg, lanes=self.lanes)
        return self.renderer.render_pixels_chunks_jax(mats, ids, self.chunk, n_chunks, seed, select=select)

    def _gain_rows(self, theta, ids):
        """(M, 3) each pixel's view's gain (ones without gain entries)."""
        if not self.gain_views:
            return jnp.ones((ids.shape[0], 3), theta.dtype)
        return jnp.reshape(theta[self.n_materials:], (self.gain_views, 3))[ids // self.renderer.npix]

    def _image_fn(self, theta, select, ids, seed, n_chunks):
        img = self._render(set_vector(self.renderer.materials, self.params, theta), select, ids, seed, n_chunks)
        return self._gain_rows(theta, ids) * img

    def image(self, theta: np.ndarray, select, ids: np.ndarray, seed: int, spp: int) -> np.ndarray:
        """(M, 3) model image (gain times render) of the pixels ``ids`` (M,) at physical ``theta``."""
        return np.asarray(self._image(jnp.asarray(theta, jnp.float32), select, jnp.asarray(ids, jnp.int32),
                                      jnp.uint32(seed), jnp.int32(self.chunks_of(spp))))

    def select_table(self, theta: np.ndarray):
        """The material table whose lobe weights make the lobe choices at ``theta`` (stop-gradient)."""
        return jax.lax.stop_gradient(set_vector(self.renderer.materials, self.params,
                                                jnp.asarray(theta, jnp.float32)))

    def residual_jacobian(self, theta: np.ndarray, select, ids: np.ndarray, target: np.ndarray, w: np.ndarray,
                          seeds: tuple[int, int, int], spp: int, jac_spp: int,
                          entries: tuple[int, ...] | None = None, second: bool = False
                          ) -> tuple[np.ndarray, ...]:
        """Residuals (M * C,) at ``seeds[0]`` and ``spp``, their Jacobian (M * C, P) in physical
        units from renders at ``seeds[1]`` (and ``seeds[2]`` for the second difference) and
        ``jac_spp``, and (P,) each column's noise-free squared norm estimate (c_1 . c_2 for a
        difference column, |J_k|^2 for the others), and the residuals (M * C,) of the render at
        ``seeds[1]`` and ``jac_spp`` (a by-product). Only the columns of ``entries`` (default
        all) are computed; the others are 0. ``target`` and ``w`` are the (M, C) rows of ``ids``.
        With ``second``, a fifth value (M * C, P): the Jacobian with each difference column
        replaced by its second difference c_2 (from ``seeds[2]`` alone; the column is
        (c_1 + c_2) / 2), so that a pixel's own cross products need not square its noise
        (:func:`glasspt.inverse.errors.pixel_normals`).

        Which difference columns are rendered is a run-time choice (their renders get 0 samples
        when left out), so the global step's calls (every entry but the iors) and the loop's
        (all) share one compiled function."""
        wanted = set(range(self.n_entries) if entries is None else entries)
        key = tuple(k for k in range(self.n_entries) if k in wanted and k not in self.fd_steps)
        if key not in self._rj:
            self._rj[key] = jax.jit(lambda *a: self._rj_fn(key, *a))
        jac_chunks = self.chunks_of(jac_spp)
        fd_chunks = [jac_chunks if k in wanted else 0 for k in sorted(self.fd_steps)]
        out = self._rj[key](jnp.asarray(theta, jnp.float32), select, jnp.asarray(ids, jnp.int32),
                            jnp.asarray(target, jnp.float32), jnp.asarray(w, jnp.float32),
                            *(jnp.uint32(s) for s in seeds), jnp.int32(self.chunks_of(spp)),
                            jnp.int32(jac_chunks), jnp.asarray(fd_chunks, jnp.int32).reshape(-1))
        res, jac, norm2, res_jac, jac2 = (np.asarray(o, np.float64) for o in out)
        return (res, jac, norm2, res_jac, jac2) if second else (res, jac, norm2, res_jac)

    def _rj_fn(self, wanted, theta, select, ids, target, w, seed, jac_seed, jac_seed_2, n_chunks, jac_chunks,
               fd_chunks):
        lum = self.luminance_only
        mats = set_vector(self.renderer.materials, self.params, theta)
        gains = self._gain_rows(theta, ids)

        def res(m, sd, n):
            return residual_of(gains * self._render(m, select, ids, sd, n), target, w, lum)

        r = res(mats, seed, n_chunks)
        p = theta.shape[0]
        jac = jnp.zeros((r.shape[0], p), r.dtype)
        cross = jnp.zeros(p, r.dtype)
        channel = jnp.arange(r.shape[0]) % target.shape[-1]
        r_jac = None  # the residuals at jac_seed, a by-product of forward mode
        offsets = np.cumsum([0] + [q.size for q in self.params])
        for param, lo in zip(self.params, offsets[:-1], strict=True):
            cols = [k for k in range(lo, lo + param.size) if k in wanted]  # wanted holds no difference column
            if not cols:
                continue
            # Forward mode in this parameter's own field only: a tangent on the whole vector
            # would reach ior's field too, and every ray's tangent would be computed.
            x0 = theta[lo:lo + param.size]
            of_x = lambda x, param=param: res(set_vector(mats, [param], x), jac_seed, jac_chunks)  # noqa: E731
            if param.field in SEPARABLE_FIELDS and target.shape[-1] == 3:
                # Kt's channel c changes only channel c of the render: one tangent of ones gives
                # all three columns.
                r_jac, t = jax.jvp(of_x, (x0,), (jnp.ones_like(x0),))
                for k in cols:
                    jac = jac.at[:, k].set(jnp.where(channel == k - lo, t, 0.0))
            else:
                eye = jnp.eye(param.size, dtype=theta.dtype)[jnp.asarray([k - lo for k in cols], jnp.int32)]
                prim, tang = jax.vmap(lambda t, of_x=of_x, x0=x0: jax.jvp(of_x, (x0,), (t,)))(eye)
                r_jac = prim[0]
                jac = jac.at[:, jnp.asarray(cols, jnp.int32)].set(tang.T)
        gain_cols = [k for k in range(self.n_materials, self.n_entries) if k in wanted]
        if gain_cols:
            if r_jac is None:
                r_jac = res(mats, jac_seed, jac_chunks)
            # r = w (g m - t) is linear in the gain: d r / d g = w m = (r + w t) / g, in the
            # pixel's view and the gain's channel only.
            view = jnp.repeat(ids // self.renderer.npix, target.shape[-1])
            flat_g = jnp.reshape(gains, (-1,))
            wm = (r_jac + jnp.reshape(w * target, (-1,))) / flat_g
            for k in gain_cols:
                v, c = divmod(k - self.n_materials, 3)
                jac = jac.at[:, k].set(jnp.where((view == v) & (channel == c), wm, 0.0))
        cross = jnp.sum(jac * jac, axis=0)
        jac2 = jac
        for i, (k, h) in enumerate(sorted(self.fd_steps.items())):
            if r_jac is None:
                r_jac = res(mats, jac_seed, jac_chunks)
            n_fd = fd_chunks[i]  # 0: the column is left out (its renders trace no path)
            mats_h = set_vector(mats, self.params, theta.at[k].add(h))
            # Forward differences (not centred): the loss along ior can change its slope
            # sharply a few thousandths from the solution, and a centred pair reaches across.
            c_2 = (res(mats_h, jac_seed_2, n_fd) - res(mats, jac_seed_2, n_fd)) / h
            c_1 = (res(mats_h, jac_seed, n_fd) - r_jac) / h
            on = n_fd > 0
            jac = jac.at[:, k].set(jnp.where(on, 0.5 * (c_1 + c_2), 0.0))
            jac2 = jac2.at[:, k].set(jnp.where(on, c_2, 0.0))
            cross = cross.at[k].set(jnp.where(on, jnp.dot(c_1, c_2), 0.0))
        if r_jac is None:
            r_jac = res(mats, jac_seed, jac_chunks)
        return r, jac, cross, r_jac, jac2
