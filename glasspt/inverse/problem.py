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
(ior by central differences by default, see :meth:`FitProblem.residual_and_jacobian`). The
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


class CompiledResiduals:
    """The jit-compiled residual and residual-with-Jacobian functions of one fit, compiled once
    per spp and shared by every :class:`FitProblem` of the fit (the scans, the solves, the
    errors). The data (lobe-choice table, target, weights, pixel ids, seeds) are arguments, not
    constants, so a new stage does not recompile and the persistent compilation cache serves
    a fit of another target."""

    def __init__(self, renderer, params: list[Param], fd_steps: dict, luminance_only: bool) -> None:
        self.renderer = renderer
        self.params = list(params)
        self.fd_steps = dict(fd_steps)
        self.luminance_only = luminance_only
        self._cache: dict[tuple, object] = {}

    def _residual_fn(self, spp: int):
        r, params, lum = self.renderer, self.params, self.luminance_only

        def residual(theta, select, ids, target, w, seed):
            img = r.render_pixels_jax(set_vector(r.materials, params, theta), ids, spp, seed, select=select)
            model = luminance(img)[..., None] if lum else img
            return jnp.reshape(w * (model - target), (-1,))

        return residual

    def residual(self, spp: int):
        """jit of ``(theta (P,), select, ids (K,), target (K, C), w (K, C), seed) -> r (K * C,)``."""
        key = ("r", spp)
        if key not in self._cache:
            self._cache[key] = jax.jit(self._residual_fn(spp))
        return self._cache[key]

    def residual_and_jacobian(self, spp: int, entries: tuple[int, ...] | None = None):
        """jit of ``(theta, select, ids, target, w, seed, jac_seed) -> (r (N,), J (N, P))``: r at
        ``seed``, J from renders at ``jac_seed`` (forward mode, central differences for the
        entries of ``fd_steps``; see :meth:`FitProblem.residual_and_jacobian`). Only the
        columns of ``entries`` (default all) are computed; the others are 0."""
        key = ("rj", spp, entries)
        if key in self._cache:
            return self._cache[key]
        residual = self._residual_fn(spp)
        fd_steps = self.fd_steps

        def fn(theta, select, ids, target, w, seed, jac_seed):
            p = theta.shape[0]
            wanted = range(p) if entries is None else entries
            ad = [k for k in wanted if k not in fd_steps]
            res = lambda th, sd: residual(th, select, ids, target, w, sd)  # noqa: E731
            r = res(theta, seed)
            jac = jnp.zeros((r.shape[0], p), r.dtype)
            if ad:
                eye = jnp.eye(p, dtype=theta.dtype)[jnp.asarray(ad, jnp.int32)]
                cols = jax.vmap(lambda t: jax.jvp(lambda th: res(th, jac_seed), (theta,), (t,))[1])(eye)
                jac = jac.at[:, jnp.asarray(ad, jnp.int32)].set(cols.T)
            for k, h in fd_steps.items():
                if k not in wanted:
                    continue
                e = jnp.zeros(p, theta.dtype).at[k].set(h)
                jac = jac.at[:, k].set((res(theta + e, jac_seed) - res(theta - e, jac_seed)) / (2.0 * h))
            return r, jac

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
    fd_steps: dict = field(default_factory=dict)  # entry -> central-difference step (see below)
    noise_weights: np.ndarray | None = None  # (K, C) inverse-variance weights, mean 1 (weighting.py)
    compiled: CompiledResiduals | None = None  # shared by the fit's problems; made here if None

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
            self.compiled = CompiledResiduals(self.renderer, self.params, self.fd_steps, self.target.luminance_only)

    @property
    def base(self) -> DeviceMaterials:
        return self.renderer.materials

    def image(self, theta: Array, seed: int | None = None, spp: int | None = None) -> Array:
        """(K, 3) render of the fitted pixels at physical parameters ``theta`` (differentiable)."""
        mats = set_vector(self.base, self.params, theta)
        return self.renderer.render_pixels_jax(mats, self._ids, spp or self.spp,
                                               self.seed if seed is None else seed, select=self.select)

    def residual_of_image(self, img: Array) -> Array:
        """Residuals (K * C,) of a render (K, 3) of the fitted pixels."""
        model = luminance(img)[..., None] if self.target.luminance_only else img
        return jnp.reshape(self._w * (model - self._target), (-1,))

    def residual(self, theta: Array, seed: int | None = None, spp: int | None = None) -> Array:
        fn = self.compiled.residual(spp or self.spp)
        return fn(jnp.asarray(theta, jnp.float32), self.select, self._ids, self._target, self._w,
                  jnp.uint32(self.seed if seed is None else seed))

    def residual_and_jacobian(self, theta: Array, jac_seed: int | None = None,
                              entries: tuple[int, ...] | None = None) -> tuple[Array, Array]:
        """Residuals (N,) and their Jacobian (N, P) in theta, by forward mode; only the columns
        of ``entries`` (default all) are computed, the others are 0.

        Entries in ``fd_steps`` (ior, by default) get central differences of the residuals at
        that step, with the same seed at both ends, instead of forward mode: the forward-mode
        derivative in ior leaves out the edges (of the scene seen through the glass) that move as
        ior bends the rays, a bias that pulls a fit off by several standard errors; a
        difference across a step sees those edges cross pixels.

        With ``jac_seed`` the Jacobian comes from an independent render (that seed), the
        residuals from the solve's seed. Then J^T r is an unbiased estimate of the gradient of
        0.5 |E[render] - target|^2: with one seed for both, the render noise's own dependence on
        theta adds 0.5 d Var[render] / d theta, which pulls a fit toward parameters that render
        with less noise (darker glass, in scene1, by far more than the standard errors).
        """
        fn = self.compiled.residual_and_jacobian(self.spp, None if entries is None else tuple(entries))
        return fn(jnp.asarray(theta, jnp.float32), self.select, self._ids, self._target, self._w,
                  jnp.uint32(self.seed), jnp.uint32(self.seed if jac_seed is None else jac_seed))

    def loss(self, residual: Array) -> Array:
        """0.5 * mean of the squared residuals over the N = K * C fitted entries."""
        return 0.5 * jnp.sum(residual**2) / self.n_residuals
