"""The public Python API: load a scene, render it, write images.

>>> import glasspt
>>> scene = glasspt.load_scene("scenes/scene1.toml")
>>> img = glasspt.render(scene, spp=16, seed=0)      # (H, W, 3) float32 linear RGB
>>> glasspt.write_exr("out/scene1.exr", img)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .integrator.render import Renderer, enable_compilation_cache
from .scene import load_scene as _load_scene
from .scene.types import Scene

enable_compilation_cache()


def load_scene(path: str | Path, approximate: bool = False) -> Scene:
    """Read and validate a TOML scene file or a glTF 2.0 file (``.gltf``/``.glb``, see
    :func:`glasspt.scene.load_scene`); raises :class:`glasspt.errors.SceneError`."""
    return _load_scene(path, approximate=approximate)


def render(
    scene: Scene | str | Path,
    spp: int | None = None,
    seed: int | None = None,
    *,
    width: int | None = None,
    height: int | None = None,
    max_depth: int | None = None,
    mis: str | None = None,
    backend: str | None = None,
) -> np.ndarray:
    """Render to a linear RGB (H, W, 3) float32 array, the mean of ``spp`` samples per pixel.

    ``scene`` is a loaded :class:`Scene` or a path to a scene file. Arguments left as None take
    the scene's own settings. The same (scene, spp, seed) always gives the same bytes.
    """
    if not isinstance(scene, Scene):
        scene = load_scene(scene)
    r = Renderer(scene, width=width, height=height, max_depth=max_depth, mis=mis, backend=backend)
    img, _ = r.render(spp or scene.settings.spp, scene.settings.seed if seed is None else seed)
    return img
