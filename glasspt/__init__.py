"""glasspt: a differentiable path tracer in JAX that renders glass and recovers its ior and Kt.

Public API::

    scene = glasspt.load_scene("scenes/scene1.toml")
    img = glasspt.render(scene, spp=64, seed=0)        # (H, W, 3) float32 linear RGB
    glasspt.write_exr("out/scene1.exr", img)
    glasspt.write_png("out/scene1.png", img)
    res = glasspt.fit(scene, "target.exr", ["glass_red.ior", "glass_red.Kt"], out_dir="fit_out")

:class:`glasspt.Renderer` keeps the compiled renderer of one scene for repeated renders.
"""

from ._xla import apply_xla_flags

apply_xla_flags()

from .api import load_scene, render  # noqa: E402 - after the XLA flags
from .errors import GlassptError, ImageError, SceneError, UsageError  # noqa: E402
from .integrator.render import Renderer, RenderStats  # noqa: E402
from .inverse import FitConfig, FitResult, View, fit  # noqa: E402
from .io import read_exr, read_exr_rgb, write_exr, write_png  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "FitConfig", "FitResult", "GlassptError", "ImageError", "Renderer", "RenderStats", "SceneError", "UsageError",
    "View",
    "fit", "load_scene", "read_exr", "read_exr_rgb", "render", "write_exr", "write_png",
]
