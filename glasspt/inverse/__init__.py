"""Inverse rendering: recover material parameters (ior and Kt above all) from a target image.

>>> import glasspt
>>> res = glasspt.fit("scenes/scene1.toml", "target.exr", ["glass_red.ior", "glass_red.Kt"],
...                   out_dir="fit_out")
>>> print(res.table())

A fit is three stages (:mod:`glasspt.inverse.stages`): the global step puts each free ior in
its basin (:mod:`~glasspt.inverse.basin`), one stochastic least-squares loop then moves every
entry with fresh seeds at each step (:mod:`~glasspt.inverse.loop`), and the estimate and its
errors come from that loop's late iterates (:mod:`~glasspt.inverse.errors`). Every setting is
a field of :class:`FitConfig`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np

from ..errors import UsageError
from ..scene.types import Scene
from .config import FitConfig
from .inputs import Target
from .pixels import fitted_pixels
from .result import FitResult
from .views import View

__all__ = ["fit", "fitted_pixels", "FitConfig", "FitResult", "Target", "View"]


def fit(scene: Scene | str | Path, target: str | Path | np.ndarray | None, fit: list[str], *,
        init: Mapping[str, float | Sequence[float]] | None = None, ranges: Mapping[str, Sequence[float]] | None = None,
        mask: str | Path | np.ndarray | None = None, views: Sequence[View] = (), fit_gain: bool = False,
        target_noise: tuple[float, float] | None = None, config: FitConfig | None = None,
        width: int | None = None, height: int | None = None, max_depth: int | None = None,
        backend: str | None = None, devices: str | int | None = None, out_dir: str | Path | None = None,
        progress: Callable[[str], None] | None = None, **settings) -> FitResult:
    """Fit the material parameters ``fit`` (``MATERIAL.FIELD`` names) so that the render matches
    ``target`` (an image file, EXR, PNG or TIFF, read by :func:`glasspt.io.image.read_image`, or
    an (H, W, 3) / (H, W, 1) linear array) in weighted least squares. The keywords
    ``target_encoding`` (``"auto"``: sRGB for integer files, linear for float ones; ``"linear"``;
    ``"srgb"``) and ``saturation`` (pixels with a stored value at least this are left out;
    default 1.0 for integer files, none for float ones; ``"none"``) are :class:`FitConfig`
    fields.

    ``init`` and ``ranges`` are by parameter name (a colour takes 1 or 3 numbers); by default a
    parameter starts at the scene's value and ior ranges over (1, 3). ``mask`` (an image file as
    above, an (H, W) array in [0, 1], or ``"alpha"``: the target's alpha channel) weights the
    pixels; without one, the fitted pixels are those whose paths reach a fitted material often
    enough. ``views`` (:class:`View`: a camera, its target and mask) are more images of the
    same scene from other cameras, fitted together with ``target`` (which may then be None).
    ``fit_gain`` fits each view's per-channel gain (exposure times white balance: the model
    image is gain times the render) with the materials. ``target_noise`` = (a, b) is the
    targets' own noise, variance a * value + b in the target's linear units (a camera's
    Poisson-Gaussian model), added to each residual's render variance in its weight. ``config``
    (or its fields as keywords, e.g. ``seed=1``) holds every setting of the method
    (:class:`FitConfig`). ``devices`` (``"all"``, a count, or None) are the local devices each
    render is split over. With ``out_dir`` the
    report of :mod:`glasspt.inverse.report` is written there; ``progress(line)`` receives a line
    per scan level and loop step.
    """
    from ..api import load_scene
    from . import stages
    from .report import HistoryWriter, prepare_folder, write_report

    t_start = time.perf_counter()
    try:
        config = dataclasses.replace(config or FitConfig(), **settings)
    except TypeError as e:
        raise UsageError(f"fit: {e}") from None
    if not isinstance(scene, Scene):
        scene = load_scene(scene)
    all_views = ([View(None, target, mask)] if target is not None else []) + list(views)
    if target is None and mask is not None:
        raise UsageError("fit: a mask without a target; give each view's mask in its View")
    setup = stages.prepare(scene, all_views, fit, init, ranges, config, width, height, max_depth, backend,
                           devices, progress, fit_gain=fit_gain, target_noise=target_noise)
    out = prepare_folder(Path(out_dir)) if out_dir is not None else None
    history = HistoryWriter(out, setup.names) if out is not None else None
    t_scan = time.perf_counter()
    start, scan, scan_paths = stages.global_step(setup, config, progress)
    t_loop = time.perf_counter()
    data, loop = stages.weighted_loop(setup, start, config, progress, history)
    t_end = time.perf_counter()
    result = stages.summarise(setup, data, start, loop, scan, scan_paths, config, t_start)
    result.extra["stage_s"] = {"inputs": t_scan - t_start, "global_step": t_loop - t_scan, "loop": t_end - t_loop,
                               "summary": time.perf_counter() - t_end}
    if out is not None:
        settings_out = {"scene": str(scene.path) if getattr(scene, "path", None) else None,
                        "targets": [t.path for t in setup.targets], "views": setup.view_names,
                        "fit_gain": fit_gain, "target_noise": target_noise, "fit": list(fit),
                        "width": setup.renderer.width,
                        "height": setup.renderer.height, "max_depth": setup.renderer.max_depth,
                        "pixels_fitted": result.pixels_fitted, "config": dataclasses.asdict(config),
                        "ranges": {n: [float(setup.coords.lo[i]), float(setup.coords.hi[i])]
                                   for i, n in enumerate(setup.names)}}
        result.extra["written"] = [str(p) for p in write_report(out, result, settings_out)]
    return result
