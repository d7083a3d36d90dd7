"""glasspt against Mitsuba 3 on the same scene, resolution, spp and depth, in one process.

Both are timed after a warm-up render (glasspt's compilation, Mitsuba's kernel JIT) and the best
of ``repeats`` renders is kept. Samples/s counts camera paths. Mitsuba renders its translation
of the scene (:func:`~glasspt.reference.mitsuba_scene.mitsuba_scene_dict`, ``aligned=False``
where the scene has models Mitsuba lacks), so the two trace the same geometry, lights and depth
but not always the same BSDFs.
"""

from __future__ import annotations

import dataclasses
import time

from ..integrator.render import Renderer
from ..scene.types import Scene
from .mitsuba_render import use_variant
from .mitsuba_scene import mitsuba_scene_dict


@dataclasses.dataclass
class SpeedResult:
    renderer: str
    samples_per_s: float
    warmup_s: float  # the first render, compilation included


def with_models(scene: Scene, ndf: str, fresnel: str) -> Scene:
    """A copy of ``scene`` rendered with other NDF / Fresnel models: every material takes
    ``ndf``, and ``fresnel`` unless its own is ``none`` (an opaque lobe without Fresnel)."""
    m = scene.materials
    n = len(m.names)
    own = list(m.fresnel) or [scene.settings.fresnel] * n
    mats = dataclasses.replace(m, ndf=[ndf] * n, fresnel=[f if f == "none" else fresnel for f in own])
    return dataclasses.replace(scene, settings=dataclasses.replace(scene.settings, ndf=ndf, fresnel=fresnel),
                               materials=mats)


def time_glasspt(scene: Scene, size: int, spp: int, max_depth: int, repeats: int = 2) -> SpeedResult:
    r = Renderer(scene, width=size, height=size, max_depth=max_depth)
    t0 = time.perf_counter()
    r.render(spp, 0)
    warm = time.perf_counter() - t0
    best = max(r.render(spp, 1 + k)[1].samples_per_s for k in range(repeats))
    return SpeedResult(f"glasspt ({r.backend_name})", best, warm)


def time_mitsuba(scene: Scene, size: int, spp: int, max_depth: int, repeats: int = 2,
                 variant: str = "llvm_ad_rgb") -> SpeedResult:
    mi = use_variant(variant)
    ms = mi.load_dict(mitsuba_scene_dict(scene, width=size, height=size, max_depth=max_depth, aligned=False),
                      optimize=False)
    t0 = time.perf_counter()
    mi.render(ms, seed=0, spp=spp)
    warm = time.perf_counter() - t0
    best = 0.0
    for k in range(repeats):
        t0 = time.perf_counter()
        img = mi.render(ms, seed=1 + k, spp=spp)
        float(img.array[0])  # Dr.Jit is lazy: force the render before stopping the clock
        best = max(best, size * size * spp / (time.perf_counter() - t0))
    return SpeedResult(f"Mitsuba {variant}", best, warm)
