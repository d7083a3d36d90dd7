"""Inverse rendering: recover material parameters (ior and Kt above all) from a target image.

>>> import glasspt
>>> res = glasspt.fit("scenes/scene1.toml", "target.exr", ["glass_red.ior", "glass_red.Kt"],
...                   spp=8, out_dir="fit_out")
>>> print(res.table())

See :mod:`glasspt.inverse.solver` for the method and :mod:`glasspt.inverse.report` for the output folder.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import UsageError
from ..params import parse_params, set_vector
from ..scene.types import Scene
from .bounds import Bounds, bounds_for
from .inputs import Target, load_mask, load_target, parse_inits, parse_ranges
from .problem import FIT_CHUNK_PATHS, CompiledResiduals, FitProblem, chunk_for
from .solver import FitResult, initial_vector, run_fit

__all__ = ["fit", "fitted_pixels", "FitResult", "Bounds", "Target", "METHODS"]

METHODS = ("gauss-newton", "levenberg-marquardt")
IOR_FD_STEP = 0.01  # forward-difference step of the ior Jacobian column
PILOT_SEED_OFFSET = 7919  # seed of the pilot paths that choose the fitted pixels, after the fit's


def fitted_pixels(renderer, params: list, roi_threshold: float = 0.5, pilot_spp: int = 32,
                  seed: int = 0) -> np.ndarray:
    """(K,) flat ids y * W + x of the pixels a fit without a mask renders: those where at least
    ``roi_threshold`` of ``pilot_spp`` pilot paths (seed ``seed + PILOT_SEED_OFFSET``) touch a
    material of ``params``. The defaults are :func:`fit`'s."""
    bits = 0
    for p in params:
        bits |= 1 << p.index if p.index < 32 else 0
    frac = renderer.touch_fraction(bits, pilot_spp, seed=seed + PILOT_SEED_OFFSET)
    return np.flatnonzero(frac.reshape(-1) >= roi_threshold)


def _as_items(d: dict | None) -> list[str]:
    out = []
    for k, v in (d or {}).items():
        vals = v if isinstance(v, (list, tuple, np.ndarray)) else [v]
        out.append(f"{k}=" + ",".join(str(float(x)) for x in vals))
    return out


def fit(
    scene: Scene | str | Path,
    target: str | Path | np.ndarray,
    fit: list[str],
    *,
    init: dict[str, float | list[float]] | None = None,
    ranges: dict[str, tuple[float, float]] | None = None,
    mask: str | Path | np.ndarray | None = None,
    spp: int = 32,
    seed: int = 0,
    width: int | None = None,
    height: int | None = None,
    max_depth: int | None = None,
    backend: str | None = None,
    devices: str | int | None = None,
    scan_points: int = 16,
    scan_spp: int | None = None,
    max_steps: int = 40,
    roi_threshold: float = 0.5,
    pilot_spp: int = 32,
    method: str = "gauss-newton",
    decorrelate: bool = True,
    ior_jacobian: str = "fd",
    weighted: bool = True,
    polish_spp: int | None = 8192,
    polish_jacobian_spp: int | None = None,
    out_dir: str | Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> FitResult:
    """Fit the material parameters ``fit`` (``MATERIAL.FIELD`` names) so that the render matches
    ``target`` (an EXR path, or an (H, W, 3) / (H, W, 1) linear array) in least squares.

    ``init`` and ``ranges`` are by parameter name (a colour takes 1 or 3 initial numbers); by
    default a parameter starts at the scene's value and ior ranges over (1, 3). ``mask`` (EXR,
    PNG or an (H, W) array in [0, 1]) weights the pixels; without one, the fitted pixels are
    those where at least ``roi_threshold`` of ``pilot_spp`` pilot paths reach a fitted
    material (the others barely depend on it). ``spp`` samples per pixel per render,
    one ``seed`` for the whole solve. The coarse ior scan (``scan_points`` values over the
    range) renders at ``scan_spp`` (default ``spp``), the refining scans at 4x that. With
    ``out_dir`` the report of :mod:`glasspt.inverse.report` is written there.
    ``progress(line)`` receives one line per scan point and solver step.
    ``method`` is ``"gauss-newton"`` or ``"levenberg-marquardt"`` (optimistix solvers);
    ``devices`` (``"all"``, a count, or None for ``GLASSPT_DEVICES`` / the default device)
    are the local devices each render's passes are split over (see
    :mod:`glasspt.integrator.devices`). ``decorrelate`` takes the Jacobian from an independent
    seed (see :meth:`FitProblem.residual_and_jacobian`). ``weighted`` weights each pixel's
    residual by the inverse of its render variance (:mod:`glasspt.inverse.weighting`).
    ``polish_spp`` (0 or None: none) is the spp of the residuals of the polish, the last few
    Gauss-Newton steps of every parameter with fresh seeds that give the estimate and its
    standard errors; ``polish_jacobian_spp`` that of their Jacobians (default an eighth of
    ``polish_spp``, at least ``spp``). See :mod:`glasspt.inverse.solver`.
    """
    from ..api import load_scene
    from ..integrator.render import Renderer
    from .report import HistoryWriter, prepare_folder, write_report

    if not isinstance(scene, Scene):
        scene = load_scene(scene)
    if method not in METHODS:
        raise UsageError(f"--method: expected one of {', '.join(METHODS)}, got {method!r}")
    if spp <= 0:
        raise UsageError(f"--spp: expected a positive integer, got {spp}")
    if polish_spp is not None and polish_spp < 0:
        raise UsageError(f"--polish-spp: expected a non-negative integer, got {polish_spp}")
    if scan_spp is not None and scan_spp <= 0:
        raise UsageError(f"--scan-spp: expected a positive integer, got {scan_spp}")
    if polish_jacobian_spp is not None and polish_jacobian_spp <= 0:
        raise UsageError(f"--polish-jacobian-spp: expected a positive integer, got {polish_jacobian_spp}")
    params = parse_params(list(fit), scene.materials, flag="--fit")
    if not params:
        raise UsageError("--fit: name at least one MATERIAL.FIELD to fit")
    depth = scene.settings.max_depth if max_depth is None else max_depth
    r = Renderer(scene, width=width, height=height, max_depth=depth, backend=backend, rr_depth=depth + 1,
                 devices=devices)

    if isinstance(target, (str, Path)):
        tgt = load_target(target, r.width, r.height)
    else:
        a = np.asarray(target, np.float32)
        a = a[..., None] if a.ndim == 2 else a
        if a.ndim != 3 or a.shape[-1] not in (1, 3) or a.shape[:2] != (r.height, r.width):
            raise UsageError(f"target: expected a ({r.height}, {r.width}, 3) or ({r.height}, {r.width}, 1) "
                             f"array, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise UsageError(f"target: {int(np.count_nonzero(~np.isfinite(a)))} NaN/Inf values")
        tgt = Target("<array>", a)
    if mask is None:
        weights = np.ones((r.height, r.width), np.float32)
    elif isinstance(mask, (str, Path)):
        weights = load_mask(mask, r.width, r.height)
    else:
        weights = np.asarray(mask, np.float32)
        if weights.shape != (r.height, r.width) or np.any(~np.isfinite(weights)) \
                or np.any(weights < 0) or np.any(weights > 1) or not np.any(weights > 0):
            raise UsageError(f"mask: expected a ({r.height}, {r.width}) array in [0, 1], not all zero")

    fields = [p.field for p in params for _ in range(p.size)]
    bounds = bounds_for(fields, parse_ranges(_as_items({k: list(v) for k, v in (ranges or {}).items()}), params))
    inits = parse_inits(_as_items(init), params)
    theta0 = initial_vector(params, r.materials, inits)
    names = [n for p in params for n in p.entry_names()]
    for i, v in enumerate(theta0):
        open_ends = fields[i] == "ior"  # ior = 1 would be no interface at all
        inside = (bounds.lo[i] < v < bounds.hi[i]) if open_ends else (bounds.lo[i] <= v <= bounds.hi[i])
        if not (np.isfinite(v) and inside):
            src = "--init" if any(names[i].startswith(k) for k in inits) else "the scene's value of"
            lo_b, hi_b = ("(", ")") if open_ends else ("[", "]")
            raise UsageError(f"{src} {names[i]}: {v:g} is outside its range "
                             f"{lo_b}{bounds.lo[i]:g}, {bounds.hi[i]:g}{hi_b}")
    scan_entries = [i for i, f in enumerate(fields) if f == "ior" and names[i] not in inits]

    if not 0.0 < roi_threshold <= 1.0:
        raise UsageError(f"--roi-threshold: expected a fraction in (0, 1], got {roi_threshold}")
    if mask is None:
        pixel_ids = fitted_pixels(r, params, roi_threshold, pilot_spp, seed)
        if pixel_ids.size == 0:
            raise UsageError(f"no pixel sees the fitted material(s) {', '.join(p.material for p in params)} "
                             f"(in >= {roi_threshold:g} of its paths); check the camera or give --mask")
    else:
        pixel_ids = np.flatnonzero(weights.reshape(-1) > 0)
    if progress is not None:
        how = "mask > 0" if mask is not None else \
            f">= {roi_threshold:g} of {pilot_spp} pilot paths reach the material"
        progress(f"fitting {pixel_ids.size} of {r.npix} pixels ({how})")
    if ior_jacobian not in ("fd", "autodiff"):
        raise UsageError(f"--ior-jacobian: expected fd or autodiff, got {ior_jacobian!r}")
    fd_steps = {i: IOR_FD_STEP for i, f in enumerate(fields) if f == "ior"} if ior_jacobian == "fd" else {}

    compiled = CompiledResiduals(r, params, fd_steps, tgt.luminance_only,
                                 chunk_for(spp, int(pixel_ids.size), FIT_CHUNK_PATHS))

    def factory(theta_start: np.ndarray, render_spp: int | None = None,
                noise_weights: np.ndarray | None = None, jacobian_spp: int | None = None) -> FitProblem:
        sel = jax.lax.stop_gradient(set_vector(r.materials, params, jnp.asarray(theta_start, jnp.float32)))
        return FitProblem(r, params, bounds, tgt, weights, render_spp or spp, seed, sel, pixel_ids, fd_steps,
                          noise_weights, compiled, jacobian_spp)

    history = None
    if out_dir is not None:
        out = prepare_folder(Path(out_dir))
        history = HistoryWriter(out, names)
    result = run_fit(factory, params, bounds, theta0, scan_entries, scan_points=scan_points, scan_spp=scan_spp,
                     max_steps=max_steps, progress=progress, on_iteration=history, method=method,
                     decorrelate=decorrelate, weighted=weighted, polish_spp=polish_spp,
                     polish_jacobian_spp=polish_jacobian_spp)
    if out_dir is not None:
        settings = {"scene": str(scene.path) if getattr(scene, "path", None) else None,
                    "target": tgt.path, "fit": list(fit), "spp": spp, "seed": seed,
                    "width": r.width, "height": r.height, "max_depth": depth,
                    "scan_points": scan_points, "scan_spp": scan_spp, "max_steps": max_steps,
                    "pixels_fitted": int(pixel_ids.size),
                    "method": method, "decorrelate": decorrelate, "ior_jacobian": ior_jacobian,
                    "polish_spp": polish_spp, "polish_jacobian_spp": result.extra.get("polish_jacobian_spp"),
                    "weighted": weighted,
                    "roi_threshold": roi_threshold if mask is None else None,
                    "ranges": {n: [float(bounds.lo[i]), float(bounds.hi[i])] for i, n in enumerate(names)}}
        result.extra["written"] = [str(p) for p in write_report(out, result, settings)]
    return result
