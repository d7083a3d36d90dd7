"""The least-squares problem of a scene1 fit, built as glasspt.fit builds it, for experiments
that render the red sphere's fitted pixels directly (fixed loop, no roulette, lobe choices
frozen at the truth)."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

import glasspt
from glasspt.integrator.render import Renderer
from glasspt.inverse import fitted_pixels
from glasspt.inverse.bounds import bounds_for
from glasspt.inverse.inputs import Target
from glasspt.inverse.problem import FIT_CHUNK_PATHS, CompiledResiduals, FitProblem, chunk_for
from glasspt.params import parse_params, set_vector

ROOT = Path(__file__).resolve().parent.parent
TRUTH = (1.25, 0.9, 0.1, 0.1)  # the red sphere's ior and Kt in scenes/scene1.toml


def scene1_problems(size: int, fd_steps: dict, target: np.ndarray | None = None
                    ) -> Callable[..., FitProblem]:
    """``make(spp, seed=0, weights=None, jacobian_spp=None)``: (size x size) FitProblems of
    scene1's ``glass_red.ior`` and ``glass_red.Kt`` against ``target`` (default zeros: the
    residuals are then the render), with the fit's default pixels and chunking, all sharing
    one renderer and one set of compiled functions."""
    scene = glasspt.load_scene(ROOT / "scenes" / "scene1.toml")
    depth = scene.settings.max_depth
    r = Renderer(scene, width=size, height=size, max_depth=depth, rr_depth=depth + 1)
    params = parse_params(["glass_red.ior", "glass_red.Kt"], scene.materials)
    ids = fitted_pixels(r, params)
    sel = jax.lax.stop_gradient(set_vector(r.materials, params, jnp.asarray(TRUTH, jnp.float32)))
    compiled = CompiledResiduals(r, params, fd_steps, False, chunk_for(32, ids.size, FIT_CHUNK_PATHS))
    bounds = bounds_for(["ior", "Kt", "Kt", "Kt"], {})
    pixels = np.zeros((size, size, 3), np.float32) if target is None else np.asarray(target, np.float32)
    tgt = Target("<zeros>" if target is None else "<target>", pixels)
    mask = np.ones((size, size), np.float32)

    def make(spp: int, seed: int = 0, weights: np.ndarray | None = None,
             jacobian_spp: int | None = None) -> FitProblem:
        return FitProblem(r, params, bounds, tgt, mask, spp, seed, sel, ids, fd_steps, weights, compiled,
                          jacobian_spp)

    return make
