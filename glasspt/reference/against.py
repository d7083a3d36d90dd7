"""``glasspt bench --against mitsuba``: glasspt and Mitsuba 3 on the same scene, timed side by side.

Both render the same scene (Mitsuba through :func:`~glasspt.reference.mitsuba_scene.
mitsuba_scene_dict`), at the same resolution, spp and depth, in rounds that alternate the two
renderers (glasspt, Mitsuba, glasspt, Mitsuba, ...) after one untimed warm-up render each
(glasspt's compilation, Mitsuba's kernel JIT). Each timed render has its own seed, so the
rounds are independent replicates.

- Depth: ``max_depth`` is glasspt's (scattering events); Mitsuba is given ``max_depth + 1``
  (it counts path segments), so both stop a path at the same vertex.
- Models: a scene with glasspt's Phong NDF or Schlick Fresnel is rendered with Beckmann of the
  same width and the exact Fresnel term in *both* renderers (Mitsuba has neither of the
  former), so that the dielectrics are the same BSDF. Opaque Lambert + Schlick mixes stay
  glasspt's own; Mitsuba renders its nearest ``roughplastic`` (close, not equal).
- Samples/s counts camera paths per wall-clock second of one render (median and range over
  the rounds).
- Glass pixels: those where at least half of 8 pilot glasspt paths hit a dielectric (a
  material with Kt > 0) at some vertex.
- Efficiency on the glass pixels: ``1 / (variance x time)``, in 1/s per unit radiance^2, where
  ``variance`` is the mean over the glass pixels and RGB channels of the variance of one
  render's pixel value (the sample variance over the rounds' independent replicates) and
  ``time`` is the mean seconds of one render. At equal spp it is the figure of merit that does
  not depend on the spp: a renderer twice as efficient reaches the same noise in half the time.
"""

from __future__ import annotations

import dataclasses
import os
import statistics
import time
from collections.abc import Callable

import numpy as np

from ..errors import GlassptError
from ..scene.types import Scene

PILOT_SPP = 8
GLASS_THRESHOLD = 0.5


@dataclasses.dataclass
class RendererRuns:
    """One renderer's timed renders: ``seconds`` (R,) wall-clock time of each, ``images``
    (R, H, W, 3) float32 linear RGB, each the mean of ``spp`` samples per pixel."""

    name: str
    seconds: list[float]
    images: np.ndarray
    spp: int

    def samples_per_s(self) -> list[float]:
        """Camera paths per second of each render."""
        _, h, w, _ = self.images.shape
        return [h * w * self.spp / s for s in self.seconds]


@dataclasses.dataclass
class Efficiency:
    """Noise and time on a set of pixels: ``variance`` (mean per-pixel variance of one render,
    radiance^2), its relative standard error over the pixels, ``seconds`` (mean time of one
    render) and ``value`` = 1 / (variance x seconds)."""

    variance: float
    variance_rel_se: float
    seconds: float
    mean: float  # mean radiance over the pixels and channels, to check the two images agree

    @property
    def value(self) -> float:
        return 1.0 / (self.variance * self.seconds) if self.variance > 0 else float("inf")


def efficiency(images: np.ndarray, seconds: list[float], mask: np.ndarray) -> Efficiency:
    """:class:`Efficiency` of replicate ``images`` (R >= 2, H, W, 3) rendered in ``seconds`` (R,),
    on the pixels where ``mask`` (H, W) is true. Pixels are independent (their paths are), so
    the standard error of the mean variance is the spread of the per-pixel variances over the
    root of their count."""
    if images.shape[0] < 2:
        raise GlassptError("bench --against: efficiency needs at least 2 rounds (independent replicates)")
    px = images[:, mask, :].astype(np.float64)  # (R, P, 3)
    if px.shape[1] == 0:
        raise GlassptError("bench --against: no glass pixels to measure the efficiency on")
    var_px = px.var(axis=0, ddof=1).mean(axis=-1)  # (P,)
    var = float(var_px.mean())
    rel_se = float(var_px.std(ddof=1) / np.sqrt(len(var_px)) / var) if var > 0 and len(var_px) > 1 else 0.0
    return Efficiency(var, rel_se, float(np.mean(seconds)), float(px.mean()))


@dataclasses.dataclass
class AgainstReport:
    """What :func:`bench_against_mitsuba` measured; :meth:`table` prints it."""

    scene: str
    width: int
    height: int
    spp: int
    max_depth: int  # glasspt's convention (scattering events); Mitsuba's is one more
    models: str
    variant: str
    backend: str
    glasspt: RendererRuns
    mitsuba: RendererRuns
    glass_mask: np.ndarray  # (H, W) bool
    glasspt_eff: Efficiency | None
    mitsuba_eff: Efficiency | None

    @property
    def speed_ratio(self) -> float:
        """glasspt's median samples/s over Mitsuba's."""
        return statistics.median(self.glasspt.samples_per_s()) / statistics.median(self.mitsuba.samples_per_s())

    @property
    def efficiency_ratio(self) -> float | None:
        if self.glasspt_eff is None or self.mitsuba_eff is None:
            return None
        return self.glasspt_eff.value / self.mitsuba_eff.value

    def as_dict(self) -> dict:
        """JSON-ready numbers (no images)."""
        def runs(r: RendererRuns) -> dict:
            return {"name": r.name, "seconds": r.seconds, "samples_per_s": r.samples_per_s()}

        def eff(e: Efficiency | None) -> dict | None:
            return None if e is None else {**dataclasses.asdict(e), "value": e.value}

        return {"scene": self.scene, "width": self.width, "height": self.height, "spp": self.spp,
                "max_depth_glasspt": self.max_depth, "max_depth_mitsuba": self.max_depth + 1,
                "models": self.models, "variant": self.variant, "backend": self.backend,
                "glasspt": runs(self.glasspt), "mitsuba": runs(self.mitsuba),
                "glass_pixels": int(self.glass_mask.sum()), "speed_ratio": self.speed_ratio,
                "glasspt_efficiency": eff(self.glasspt_eff), "mitsuba_efficiency": eff(self.mitsuba_eff),
                "efficiency_ratio": self.efficiency_ratio}

    def table(self) -> str:
        """The report as printed by the command."""
        lines = [
            f"{self.scene}: {self.width}x{self.height}, {self.spp} spp, max depth {self.max_depth} "
            f"(Mitsuba max_depth {self.max_depth + 1}), {len(self.glasspt.seconds)} alternating rounds; "
            f"models {self.models}; glasspt backend {self.backend}, Mitsuba {self.variant}",
            f"{'renderer':<22} {'samples/s (median)':>19} {'min':>12} {'max':>12} {'glass var':>11} "
            f"{'glass mean':>10} {'efficiency':>11}",
        ]
        for runs, eff in ((self.glasspt, self.glasspt_eff), (self.mitsuba, self.mitsuba_eff)):
            sps = runs.samples_per_s()
            tail = (f" {eff.variance:>11.4g} {eff.mean:>10.4g} {eff.value:>11.4g}" if eff is not None
                    else f" {'n/a':>11} {'n/a':>10} {'n/a':>11}")
            lines.append(f"{runs.name:<22} {statistics.median(sps):>19,.0f} {min(sps):>12,.0f} {max(sps):>12,.0f}"
                         + tail)
        lines.append(f"samples/s ratio glasspt / Mitsuba: {self.speed_ratio:.3f}")
        er, g_eff, m_eff = self.efficiency_ratio, self.glasspt_eff, self.mitsuba_eff
        if er is None or g_eff is None or m_eff is None:  # er is None exactly when either is
            lines.append("efficiency on the glass pixels: n/a (no glass pixels)")
        else:
            rel = float(np.hypot(g_eff.variance_rel_se, m_eff.variance_rel_se))
            lines.append(f"efficiency ratio on the {int(self.glass_mask.sum())} glass pixels, glasspt / Mitsuba: "
                         f"{er:.3f} (+- {er * rel:.3f} from the variances' standard errors)")
        return "\n".join(lines)


def check_mitsuba(variant: str) -> None:
    """Raise a one-line :class:`GlassptError` when Mitsuba 3, or for an ``llvm`` variant a
    usable libLLVM, is missing; before anything is imported or rendered."""
    import importlib.util

    try:
        found = importlib.util.find_spec("mitsuba") is not None
    except (ImportError, ValueError):  # a module set to None in sys.modules
        found = False
    if not found:
        raise GlassptError("bench --against mitsuba: Mitsuba 3 is not installed (pip install -e '.[reference]')")
    if variant.startswith("llvm"):
        from .mitsuba_render import llvm19_path

        path = os.environ.get("DRJIT_LIBLLVM_PATH")
        if path is not None and not os.path.exists(path):
            raise GlassptError(f"bench --against mitsuba: DRJIT_LIBLLVM_PATH={path} does not exist "
                               f"(Mitsuba's {variant} needs libLLVM 19)")
        if path is None and llvm19_path() is None:
            raise GlassptError(f"bench --against mitsuba: Mitsuba's {variant} needs libLLVM 19, which is not "
                               "installed (Debian: apt-get install libllvm19; or set DRJIT_LIBLLVM_PATH; "
                               "--variant scalar_rgb needs none)")


def mitsuba_models(scene: Scene) -> tuple[Scene, str]:
    """The scene with the NDF and Fresnel models Mitsuba also has (see the module doc), and a
    word on what was changed."""
    from .speed import with_models

    st = scene.settings
    ndf = st.ndf if st.ndf in ("ggx", "beckmann") else "beckmann"
    if (ndf, st.fresnel) == (st.ndf, "exact"):
        return scene, f"{ndf}/exact (the scene's)"
    return with_models(scene, ndf, "exact"), f"{ndf}/exact in both (the scene has {st.ndf}/{st.fresnel})"


def glass_pixels(renderer, pilot_spp: int = PILOT_SPP, threshold: float = GLASS_THRESHOLD) -> np.ndarray:
    """(H, W) bool: pixels where at least ``threshold`` of ``pilot_spp`` pilot paths hit a
    dielectric material (Kt > 0) at some vertex."""
    kt = np.asarray(renderer.scene.materials.Kt)
    glass = np.flatnonzero(np.max(kt, axis=1) > 0)
    if glass.size == 0:
        return np.zeros((renderer.height, renderer.width), bool)
    return renderer.touch_fraction(glass, pilot_spp, seed=104729) >= threshold


def bench_against_mitsuba(
    scene: Scene,
    *,
    width: int | None = None,
    height: int | None = None,
    spp: int | None = None,
    max_depth: int | None = None,
    rounds: int = 3,
    variant: str = "llvm_ad_rgb",
    backend: str | None = None,
    progress: Callable[[str], None] | None = None,
) -> AgainstReport:
    """Time glasspt and Mitsuba on ``scene`` in ``rounds`` alternating rounds (see the module
    doc); film, spp and ``max_depth`` (glasspt's convention) default to the scene's."""
    from ..integrator.render import Renderer
    from .mitsuba_render import use_variant
    from .mitsuba_scene import mitsuba_scene_dict

    if rounds < 1:
        raise GlassptError("bench --against: --rounds must be at least 1")
    check_mitsuba(variant)
    scene, models = mitsuba_models(scene)
    say = progress or (lambda _msg: None)
    r = Renderer(scene, width=width, height=height, max_depth=max_depth, backend=backend)
    w, h, depth = r.width, r.height, r.cfg.max_depth
    spp = int(spp or scene.settings.spp)
    mi = use_variant(variant)
    ms = mi.load_dict(mitsuba_scene_dict(scene, width=w, height=h, max_depth=depth, aligned=False), optimize=False)

    def run_glasspt(seed: int) -> tuple[float, np.ndarray]:
        t0 = time.perf_counter()
        img, _ = r.render(spp, seed)
        return time.perf_counter() - t0, img

    def run_mitsuba(seed: int) -> tuple[float, np.ndarray]:
        t0 = time.perf_counter()
        img = np.array(mi.render(ms, seed=seed, spp=spp), np.float32)[..., :3]  # forces Dr.Jit's lazy render
        return time.perf_counter() - t0, img

    say("warm-up: glasspt (compiles)")
    run_glasspt(1_000_003)
    say("warm-up: Mitsuba (JIT)")
    run_mitsuba(1_000_003)
    g_t, g_img, m_t, m_img = [], [], [], []
    for k in range(rounds):
        t, img = run_glasspt(k)
        g_t.append(t)
        g_img.append(img)
        t, img = run_mitsuba(k)
        m_t.append(t)
        m_img.append(img)
        say(f"round {k + 1}/{rounds}: glasspt {g_t[-1]:.2f} s, Mitsuba {m_t[-1]:.2f} s")
    mask = glass_pixels(r)
    g = RendererRuns(f"glasspt ({r.backend_name})", g_t, np.stack(g_img), spp)
    m = RendererRuns(f"Mitsuba {variant}", m_t, np.stack(m_img), spp)
    has_eff = rounds >= 2 and bool(mask.any())
    return AgainstReport(scene.file_label, w, h, spp, depth, models, variant, r.backend_name, g, m, mask,
                         efficiency(g.images, g.seconds, mask) if has_eff else None,
                         efficiency(m.images, m.seconds, mask) if has_eff else None)
