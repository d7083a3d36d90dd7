"""The least-squares problem of a fit: weighted per-pixel residuals of a render against a target.

Residuals ``r = sqrt(mask * w) * (render(theta) - target)`` per fitted pixel and channel
(against the render's luminance for a Y-only target), flattened to (N,); ``w`` are the
inverse-variance weights of :mod:`glasspt.inverse.weighting` (1 where none are given). Only the fitted pixels are
rendered (:meth:`Renderer.render_pixels_jax`): those of the mask, by default the pixels whose
paths reach the fitted materials often enough (see :func:`glasspt.fit`); the others do not
depend on the parameters at fixed random numbers and would only cost time. The render uses common random
numbers: one seed for the whole solve, lobe choices made with a fixed material table (the
solve's starting point, stop-gradient), and no Russian roulette (in the fixed-length loop it
saves no work and only adds noise). At a fixed seed the residuals are then a smooth function of
theta except where a path changes its discrete structure (see :mod:`glasspt.gradcheck`).

Jacobians come from forward mode: one ``jax.jvp`` of the render per parameter entry, vmapped
(ior by forward differences by default, see :meth:`FitProblem.residual_and_jacobian`). The
solver (:mod:`glasspt.inverse.solver`) wraps residuals and Jacobian in a ``jax.custom_jvp`` so
that optimistix's linearisation stores the (N, P) Jacobian, not the path tracer's intermediates.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..integrator.device_scene import DeviceMaterials
from ..mathutil import luminance
from ..params import Param, set_vector
from .bounds import Bounds
from .inputs import Target


SEPARABLE_FIELDS = ("Kt",)  # fields whose channel c reaches only channel c of the render
FIT_CHUNK_PATHS = 1 << 16  # most paths per traced chunk of a fit's renders (about the fastest size on CPU)
FD_SECOND_SEED_OFFSET = 4_000_037  # seed of a forward-difference column's second, independent estimate
FD_GAIN_MIN = 0.05  # least attenuation correction of a forward-difference column (see FitProblem)


def chunk_for(spp: int, pixels: int, max_paths: int) -> int:
    """Samples per pixel traced at a time by a fit of ``pixels`` pixels whose base spp is ``spp``:
    the largest divisor of ``spp`` that keeps a chunk within ``max_paths`` paths."""
    cap = max(1, max_paths // max(pixels, 1))
    return max(d for d in range(1, spp + 1) if spp % d == 0 and d <= cap)


def residual_of(img: Array, target: Array, w: Array, luminance_only: bool) -> Array:
    """(K * C,) weighted residuals ``w * (model - target)`` of a (K, 3) render, the model being
    its luminance for a Y-only target."""
    model = luminance(img)[..., None] if luminance_only else img
    return jnp.reshape(w * (model - target), (-1,))


class CompiledResiduals:
    """The jit-compiled residual and residual-with-Jacobian functions of one fit, shared by every
    :class:`FitProblem` of the fit (the scans, the solves, the weights, the errors).

    Renders trace ``chunk`` samples per pixel at a time in a loop whose count is an argument
    (:meth:`Renderer.render_pixels_chunks_jax`), so one compile serves every spp of the fit; a
    stage's spp is rounded up to a multiple of ``chunk`` (:meth:`spp_of`). The data (lobe-choice
    table, target, weights, pixel ids, seeds) are arguments too, not constants, so a new stage
    does not recompile and the persistent compilation cache serves a fit of another target."""

    def __init__(self, renderer, params: list[Param], fd_steps: dict, luminance_only: bool, chunk: int) -> None:
        self.renderer = renderer
        self.params = list(params)
        self.fd_steps = dict(fd_steps)
        self.luminance_only = luminance_only
        self.chunk = int(chunk)
        self._cache: dict[tuple, object] = {}

    def chunks_of(self, spp: int) -> int:
        """Number of chunks of a render of at least ``spp`` samples per pixel."""
        return max(1, -(-int(spp) // self.chunk))

    def spp_of(self, spp: int) -> int:
        """The spp a render asked for ``spp`` gets: rounded up to a multiple of the chunk."""
        return self.chunks_of(spp) * self.chunk

    def _residual_fn(self):
        """``(mats, select, ids, target, w, seed, n_chunks) -> r``: the residuals of a render with
        the material table ``mats``."""
        r, lum, chunk = self.renderer, self.luminance_only, self.chunk

        def residual(mats, select, ids, target, w, seed, n_chunks):
            img = r.render_pixels_chunks_jax(mats, ids, chunk, n_chunks, seed, select=select)
            return residual_of(img, target, w, lum)

        return residual

    def image(self):
        """jit of ``(theta (P,), select, ids (K,), seed, n_chunks) -> (K, 3)``: the fitted pixels'
        render (the residuals are a few array operations on it, see :func:`residual_of`)."""
        if "image" not in self._cache:
            r, params, chunk = self.renderer, self.params, self.chunk
            self._cache["image"] = jax.jit(lambda theta, select, ids, seed, n_chunks: r.render_pixels_chunks_jax(
                set_vector(r.materials, params, theta), ids, chunk, n_chunks, seed, select=select))
        return self._cache["image"]

    def residual_and_jacobian(self, entries: tuple[int, ...] | None = None):
        """jit of ``(theta, select, ids, target, w, seed, jac_seed, n_chunks, jac_chunks) -> (r (N,),
        J (N, P), gain (P,))``: r at ``seed`` from ``n_chunks`` chunks, J from renders of
        ``jac_chunks`` chunks at ``jac_seed`` (forward mode; for the entries
        of ``fd_steps``, the mean of two forward differences from independent seeds, and their
        attenuation gain; see :meth:`FitProblem.residual_and_jacobian`). Only the columns of
        ``entries`` (default all) are computed; the others are 0."""
        key = ("rj", entries)
        if key in self._cache:
            return self._cache[key]
        residual = self._residual_fn()
        fd_steps, params = self.fd_steps, self.params
        offsets = np.cumsum([0] + [q.size for q in params])

        def fn(theta, select, ids, target, w, seed, jac_seed, n_chunks, jac_chunks):
            p = theta.shape[0]
            wanted = range(p) if entries is None else entries
            mats = set_vector(self.renderer.materials, params, theta)
            res = lambda m, sd: residual(m, select, ids, target, w, sd, jac_chunks)  # noqa: E731
            r = residual(mats, select, ids, target, w, seed, n_chunks)
            jac = jnp.zeros((r.shape[0], p), r.dtype)
            r_jac = None  # the residuals at jac_seed (and the Jacobian's spp), a by-product of forward mode
            channel = jnp.arange(r.shape[0]) % target.shape[-1]
            for param, lo in zip(params, offsets[:-1]):
                cols = [k for k in range(lo, lo + param.size) if k in wanted and k not in fd_steps]
                if not cols:
                    continue
                # Forward mode in this parameter's own field only: a tangent on the whole vector
                # would reach ior's field too (as zeros, not symbolic zeros), and the tangents of
                # every ray and hit point would then be computed, about 3.5x the cost.
                x0 = theta[lo:lo + param.size]
                of_x = lambda x, param=param: res(set_vector(mats, [param], x), jac_seed)  # noqa: E731
                if param.field in SEPARABLE_FIELDS and target.shape[-1] == 3:
                    # Kt's channel c changes only channel c of every path's throughput (Beer's
                    # law per channel; lobe choices come from the frozen table): one tangent of
                    # ones gives all three columns.
                    r_jac, t = jax.jvp(of_x, (x0,), (jnp.ones_like(x0),))
                    for k in cols:
                        jac = jac.at[:, k].set(jnp.where(channel == k - lo, t, 0.0))
                    continue
                eye = jnp.eye(param.size, dtype=theta.dtype)[jnp.asarray([k - lo for k in cols], jnp.int32)]
                prim, tang = jax.vmap(lambda t, of_x=of_x, x0=x0: jax.jvp(of_x, (x0,), (t,)))(eye)
                r_jac = prim[0]
                jac = jac.at[:, jnp.asarray(cols, jnp.int32)].set(tang.T)
            gain = jnp.ones(p, r.dtype)
            for k, h in fd_steps.items():
                if k not in wanted:
                    continue
                if r_jac is None:
                    r_jac = res(mats, jac_seed)
                e = jnp.zeros(p, theta.dtype).at[k].set(h)
                seed_2 = jac_seed + jnp.uint32(FD_SECOND_SEED_OFFSET)
                # Two forward differences, not a centred pair: on scene1 the squared slope of
                # the residuals in ior is 6 to 37 times larger over [1.235, 1.245] than around
                # the true 1.25 (the same on both sides there; experiments/fit_ior_slopes.py),
                # and a backward difference from 1.25 reaches into that.
                mats_h = set_vector(mats, params, theta + e)
                c_1 = (res(mats_h, jac_seed) - r_jac) / h
                c_2 = (res(mats_h, seed_2) - res(mats, seed_2)) / h
                col = 0.5 * (c_1 + c_2)
                # E[c_1 . c_2] is the noise-free |J_k|^2; |col|^2 adds half the columns' noise.
                gain = gain.at[k].set(jnp.clip(jnp.dot(c_1, c_2) / jnp.maximum(jnp.dot(col, col), 1e-30),
                                               FD_GAIN_MIN, 1.0))
                jac = jac.at[:, k].set(col)
            return r, jac, gain

        self._cache[key] = jax.jit(fn)
        return self._cache[key]


@dataclass
class FitProblem:
    """``renderer`` must be built with ``rr_depth > max_depth`` (no roulette) for a smooth loss."""

    renderer: object  # glasspt.integrator.render.Renderer
    params: list[Param]
    bounds: Bounds
    target: Target
    mask: np.ndarray  # (H, W) weights in [0, 1]
    spp: int
    seed: int
    select: DeviceMaterials  # the material table that makes the lobe choices
    pixel_ids: np.ndarray  # (K,) flat indices y * W + x of the pixels fitted (mask > 0)
    fd_steps: dict = field(default_factory=dict)  # entry -> forward-difference step (see below)
    noise_weights: np.ndarray | None = None  # (K, C) inverse-variance weights, mean 1 (weighting.py)
    compiled: CompiledResiduals | None = None  # shared by the fit's problems; made here if None
    jacobian_spp: int | None = None  # spp of the Jacobian's renders (default: spp, the residuals')

    def __post_init__(self) -> None:
        c = self.target.pixels.shape[-1]
        ids = np.asarray(self.pixel_ids, np.int64)
        self._ids = jnp.asarray(ids, jnp.int32)
        self._target = jnp.asarray(self.target.pixels.reshape(-1, c)[ids])
        w2 = self.mask.reshape(-1)[ids][:, None] * np.ones((1, c), np.float32)
        if self.noise_weights is not None:
            w2 = w2 * np.asarray(self.noise_weights, np.float32).reshape(ids.size, c)
        self._w = jnp.asarray(np.sqrt(w2), jnp.float32)
        self.n_residuals = int(ids.size * c)
        if self.compiled is None:
            self.compiled = CompiledResiduals(self.renderer, self.params, self.fd_steps, self.target.luminance_only,
                                              chunk_for(self.spp, ids.size, FIT_CHUNK_PATHS))
        self.spp = self.compiled.spp_of(self.spp)
        self.jacobian_spp = self.compiled.spp_of(self.jacobian_spp or self.spp)

    @property
    def base(self) -> DeviceMaterials:
        return self.renderer.materials

    def image(self, theta: Array, seed: int | None = None, spp: int | None = None) -> Array:
        """(K, 3) render of the fitted pixels at physical parameters ``theta``."""
        return self.compiled.image()(jnp.asarray(theta, jnp.float32), self.select, self._ids,
                                     jnp.uint32(self.seed if seed is None else seed),
                                     jnp.int32(self.compiled.chunks_of(spp or self.spp)))

    def residual_of_image(self, img: Array) -> Array:
        """Residuals (K * C,) of a render (K, 3) of the fitted pixels."""
        return residual_of(img, self._target, self._w, self.target.luminance_only)

    def residual(self, theta: Array, seed: int | None = None, spp: int | None = None) -> Array:
        """Residuals (N,) at physical parameters ``theta``, from a render at ``seed`` (default the
        solve's) and ``spp`` (default the problem's)."""
        return self.residual_of_image(self.image(theta, seed, spp))

    def render_film(self, theta: Array, seed: int, spp: int | None = None) -> np.ndarray:
        """(H, W, 3) render of the whole film at ``theta``, by the fit's compiled pixel render run
        over blocks of as many pixels as are fitted (no compile of its own)."""
        r = self.renderer
        k = int(self._ids.shape[0])
        out = np.zeros((r.npix, 3), np.float32)
        fn, th = self.compiled.image(), jnp.asarray(theta, jnp.float32)
        n = jnp.int32(self.compiled.chunks_of(spp or self.spp))
        for a in range(0, r.npix, k):
            ids = np.minimum(np.arange(a, a + k), r.npix - 1)
            block = np.asarray(fn(th, self.select, jnp.asarray(ids, jnp.int32), jnp.uint32(seed), n))
            out[a:a + k] = block[:min(k, r.npix - a)]
        return out.reshape(r.height, r.width, 3)

    def residual_and_jacobian(self, theta: Array, jac_seed: int | None = None,
                              entries: tuple[int, ...] | None = None,
                              corrected: bool = False, seed: int | None = None) -> tuple[Array, Array]:
        """Residuals (N,) and their Jacobian (N, P) in theta, by forward mode; only the columns
        of ``entries`` (default all) are computed, the others are 0.

        Entries in ``fd_steps`` (ior, by default) get differences of the residuals over that
        step, with the same seed at both ends, instead of forward mode: the forward-mode
        derivative in ior leaves out the edges (of the scene seen through the glass) that move as
        ior bends the rays, a bias that pulls a fit off by several standard errors; a
        difference across a step sees those edges cross pixels. The column is the mean of two
        forward differences from independent seeds (``jac_seed``, and that plus
        ``FD_SECOND_SEED_OFFSET``; 3 renders, forward mode's render at theta being one). Such a
        column is noisy, and |J_k|^2 then holds its noise too: a Gauss-Newton step in that entry
        falls short by the factor |J_k|^2 / (|J_k|^2 + noise) (attenuation, as in a regression
        on a regressor with errors; about 0.2 to 0.4 for scene1's ior at 1024 spp). With
        ``corrected`` the column is scaled by ``(c_1 . c_2) / |mean|^2`` (clipped to
        [FD_GAIN_MIN, 1]), whose numerator estimates the noise-free |J_k|^2 without bias: the
        full step is restored. The polish uses it; the standard errors do not (their normal
        matrix is made of cross products of independent Jacobians).

        With ``jac_seed`` the Jacobian comes from an independent render (that seed), the
        residuals from the solve's seed (or ``seed``); the Jacobian's renders have
        ``jacobian_spp`` samples per pixel, the residuals' ``spp``. Then J^T r is an unbiased
        estimate of the gradient of
        0.5 |E[render] - target|^2: with one seed for both, the render noise's own dependence on
        theta adds 0.5 d Var[render] / d theta, which pulls a fit toward parameters that render
        with less noise (darker glass, in scene1, by far more than the standard errors).
        """
        r, jac, gain = self.residual_jacobian_gain(theta, jac_seed, entries, seed)
        return (r, jac * gain[None, :]) if corrected else (r, jac)

    def residual_jacobian_gain(self, theta: Array, jac_seed: int | None = None,
                               entries: tuple[int, ...] | None = None,
                               seed: int | None = None, spp: int | None = None) -> tuple[Array, Array, Array]:
        """:meth:`residual_and_jacobian` uncorrected, with the attenuation gain (P,) of each
        column (1 but for the difference columns); the residuals at ``spp`` (default the
        problem's)."""
        fn = self.compiled.residual_and_jacobian(None if entries is None else tuple(entries))
        return fn(jnp.asarray(theta, jnp.float32), self.select, self._ids, self._target, self._w,
                  jnp.uint32(self.seed if seed is None else seed),
                  jnp.uint32(self.seed if jac_seed is None else jac_seed),
                  jnp.int32(self.compiled.chunks_of(spp or self.spp)),
                  jnp.int32(self.compiled.chunks_of(self.jacobian_spp)))

    def loss(self, residual: Array) -> Array:
        """0.5 * mean of the squared residuals over the N = K * C fitted entries."""
        return 0.5 * jnp.sum(residual**2) / self.n_residuals
