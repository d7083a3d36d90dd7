"""The least-squares problem of a fit: weighted per-pixel residuals of a render against a target.

Residuals ``r = sqrt(mask) * (render(theta) - target)`` per fitted pixel and channel (against
the render's luminance for a Y-only target), flattened to (N,). Only the fitted pixels are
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

    def __post_init__(self) -> None:
        c = self.target.pixels.shape[-1]
        ids = np.asarray(self.pixel_ids, np.int64)
        self._ids = jnp.asarray(ids, jnp.int32)
        self._target = jnp.asarray(self.target.pixels.reshape(-1, c)[ids])
        self._w = jnp.asarray(np.sqrt(self.mask.reshape(-1)[ids])[:, None] * np.ones((1, c), np.float32))
        self.n_residuals = int(ids.size * c)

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
        return self.residual_of_image(self.image(theta, seed, spp))

    def residual_and_jacobian(self, theta: Array, jac_seed: int | None = None) -> tuple[Array, Array]:
        """Residuals (N,) and their Jacobian (N, P) in theta, by forward mode.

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
        p = theta.shape[0]
        fd = [k for k in range(p) if k in self.fd_steps]
        ad = [k for k in range(p) if k not in self.fd_steps]

        def column(t, seed):
            return jax.jvp(lambda th: self.residual(th, seed=seed), (theta,), (t,))

        eye = jnp.eye(p, dtype=theta.dtype)[jnp.asarray(ad, jnp.int32)]
        if jac_seed is None:
            r, cols = jax.vmap(lambda t: column(t, None), out_axes=(None, 0))(eye)
        else:
            r = self.residual(theta)
            cols = jax.vmap(lambda t: column(t, jac_seed)[1])(eye)
        jac = jnp.zeros((r.shape[0], p), r.dtype).at[:, jnp.asarray(ad, jnp.int32)].set(cols.T) if ad else \
            jnp.zeros((r.shape[0], p), r.dtype)
        for k in fd:
            h = self.fd_steps[k]
            e = jnp.zeros(p, theta.dtype).at[k].set(h)
            seed = jac_seed
            col = (self.residual(theta + e, seed=seed) - self.residual(theta - e, seed=seed)) / (2.0 * h)
            jac = jac.at[:, k].set(col)
        return r, jac

    def loss(self, residual: Array) -> Array:
        """0.5 * mean of the squared residuals over the N = K * C fitted entries."""
        return 0.5 * jnp.sum(residual**2) / self.n_residuals
