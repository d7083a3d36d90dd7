"""The stages of a fit, in the order :func:`glasspt.fit` calls them: read and check the inputs,
find each free ior's basin, weight the pixels, run the loop, and summarise."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Mapping

import jax.numpy as jnp
import numpy as np

from ..errors import UsageError
from ..mathutil import luminance
from ..params import Param, entry_names, get_vector, parse_params, set_vector
from ..scene.types import Scene
from .basin import Scan
from .bounds import ranges_for
from .config import FitConfig
from .coords import Coordinates
from .errors import sandwich_covariance
from .inputs import ALPHA_MASK, Target, alpha_mask, drop_saturated, load_mask, parse_inits, parse_ranges, target_of
from .loop import LoopResult, run_loop
from .pixels import PixelData, fitted_pixels
from .problem import PixelModel
from .result import FitResult
from .seeds import Stream, seed_of
from .weighting import noise_weights, render_all

if TYPE_CHECKING:
    from ..integrator.render import Renderer

FILM_SPP = 16  # samples per pixel of the fitted film (a picture of the fit, not used in its numbers)


@dataclass
class Setup:
    """A fit's checked inputs and the objects every stage shares."""

    renderer: Renderer
    params: list[Param]
    names: list[str]
    coords: Coordinates
    theta0: np.ndarray  # (P,) physical start
    target: Target
    data: PixelData  # the fitted pixels (mask weights only)
    model: PixelModel
    scan_positions: dict[int, np.ndarray]  # ior entry -> data rows of the pixels its material reaches


def _as_items(d: Mapping | None) -> list[str]:
    out = []
    for k, v in (d or {}).items():
        vals = v if isinstance(v, (list, tuple, np.ndarray)) else [v]
        out.append(f"{k}=" + ",".join(str(float(x)) for x in vals))
    return out


def _target_of(target, width: int, height: int, config: FitConfig) -> Target:
    return target_of(target, width, height, config.target_encoding, config.saturation)


def _mask_of(mask, width: int, height: int, target: Target) -> np.ndarray | None:
    if mask is None:
        return None
    if isinstance(mask, str) and mask == ALPHA_MASK:
        return alpha_mask(target, width, height)
    if isinstance(mask, (str, Path)):
        return load_mask(mask, width, height)
    w = np.asarray(mask, np.float32)
    if w.shape != (height, width) or np.any(~np.isfinite(w)) or np.any(w < 0) or np.any(w > 1) \
            or not np.any(w > 0):
        raise UsageError(f"mask: expected a ({height}, {width}) array in [0, 1], not all zero")
    return w


def _start(params: list[Param], renderer, inits: dict, lo: np.ndarray, hi: np.ndarray, names: list[str],
           fields: list[str]) -> np.ndarray:
    theta = np.asarray(get_vector(renderer.materials, params), np.float64)
    k = 0
    for p in params:
        if p.name in inits:
            theta[k:k + p.size] = inits[p.name]
        k += p.size
    for i, v in enumerate(theta):
        open_ends = fields[i] == "ior"  # ior = 1 would be no interface at all
        inside = (lo[i] < v < hi[i]) if open_ends else (lo[i] <= v <= hi[i])
        if not (np.isfinite(v) and inside):
            src = "--init" if any(names[i].startswith(n) for n in inits) else "the scene's value of"
            a, b = ("(", ")") if open_ends else ("[", "]")
            raise UsageError(f"{src} {names[i]}: {v:g} is outside its range {a}{lo[i]:g}, {hi[i]:g}{b}")
    return theta


def prepare(scene: Scene, target, fit: list[str], init: Mapping | None, ranges: Mapping | None, mask,
            config: FitConfig, width: int | None, height: int | None, max_depth: int | None,
            backend: str | None, devices, progress: Callable[[str], None] | None) -> Setup:
    """Check every input (one-line errors) and choose the fitted pixels."""
    from ..integrator.render import Renderer

    params = parse_params(list(fit), scene.materials, flag="--fit")
    if not params:
        raise UsageError("--fit: name at least one MATERIAL.FIELD to fit")
    depth = scene.settings.max_depth if max_depth is None else max_depth
    r = Renderer(scene, width=width, height=height, max_depth=depth, backend=backend, rr_depth=depth + 1,
                 devices=devices)
    tgt = _target_of(target, r.width, r.height, config)
    weights = _mask_of(mask, r.width, r.height, tgt)
    fields = [p.field for p in params for _ in range(p.size)]
    names = entry_names(params)
    lo, hi = ranges_for(fields, parse_ranges(_as_items({k: list(v) for k, v in (ranges or {}).items()}), params))
    inits = parse_inits(_as_items(init), params)
    theta0 = _start(params, r, inits, lo, hi, names, fields)
    pilot = seed_of(config.seed, Stream.PILOT)
    if weights is None:
        ids = fitted_pixels(r, params, config.roi_threshold, config.pilot_spp, pilot)
        if ids.size == 0:
            raise UsageError(f"no pixel sees the fitted material(s) {', '.join(p.material for p in params)} "
                             f"(in >= {config.roi_threshold:g} of its paths); check the camera or give --mask")
        how = f">= {config.roi_threshold:g} of {config.pilot_spp} pilot paths reach the material"
    else:
        ids = np.flatnonzero(weights.reshape(-1) > 0)
        how = "mask > 0"
    ids, saturated = drop_saturated(tgt, ids)  # a clipped pixel's value is unknown: it never enters a residual
    if tgt.saturation is not None:
        how += f"; {saturated} left out as saturated, a stored value >= {tgt.saturation:g}"
    c = tgt.pixels.shape[-1]
    mask_w = np.ones(r.npix, np.float32) if weights is None else weights.reshape(-1)
    data = PixelData(ids, tgt.pixels.reshape(-1, c)[ids].astype(np.float32),
                     np.repeat(np.sqrt(mask_w[ids])[:, None], c, axis=1).astype(np.float32))
    if progress is not None:
        progress(f"fitting {ids.size} of {r.npix} pixels ({how})")
    offsets = np.cumsum([0] + [p.size for p in params])
    iors = {int(offsets[i]): p for i, p in enumerate(params) if p.field == "ior"}
    fd = {k: config.ior_step for k in iors}
    model = PixelModel(r, params, fd, tgt.luminance_only, min(ids.size, config.max_pixels))
    scan_positions = {}
    for k, p in iors.items():
        frac = r.touch_fraction([p.index], config.pilot_spp, seed=pilot).reshape(-1)
        rows = np.flatnonzero(frac[ids] >= config.roi_threshold)
        scan_positions[k] = rows if rows.size else np.arange(ids.size)
    return Setup(r, params, names, Coordinates(tuple(fields), lo, hi), theta0, tgt, data, model, scan_positions)


def global_step(setup: Setup, config: FitConfig, progress) -> tuple[np.ndarray, dict, int]:
    """The start of the loop: each free ior in its basin (:mod:`glasspt.inverse.basin`)."""
    theta = setup.theta0.copy()
    if not config.global_step or not setup.scan_positions:
        return theta, {}, 0
    scan = Scan(setup.model, setup.data, setup.coords, setup.renderer.width, config, progress, setup.names)
    levels = {}
    for k, positions in setup.scan_positions.items():
        others = [i for i, f in enumerate(setup.coords.fields) if f != "ior"]
        theta, found = scan.find(theta, k, others, positions)
        levels[setup.names[k]] = [asdict(lv) for lv in found]
    return theta, levels, scan.paths


def weighted_loop(setup: Setup, theta: np.ndarray, config: FitConfig, progress, on_iteration
                  ) -> tuple[PixelData, LoopResult]:
    """Inverse-variance weights at ``theta`` (:mod:`glasspt.inverse.weighting`), then the loop;
    returns the weighted pixels and the loop's result."""
    data = setup.data
    if config.weighted:
        data = data.with_weights(noise_weights(setup.model, data, theta, config.seed, config.weight_renders,
                                               config.weight_spp))
        if progress is not None:
            progress(f"weights: inverse variance from {config.weight_renders} renders of {config.weight_spp} spp")
    return data, run_loop(setup.model, data, setup.coords, theta, config, progress, on_iteration)


def summarise(setup: Setup, data: PixelData, start: np.ndarray, loop: LoopResult, scan: dict, scan_paths: int,
              config: FitConfig, t_start: float) -> FitResult:
    """Errors, the check render and the fitted film at the loop's estimate (``data``: the
    weighted pixels the loop ran on)."""
    model, r = setup.model, setup.renderer
    value = loop.value
    cov = sandwich_covariance(loop.steps, model.pixels, value)
    stderr = np.sqrt(np.maximum(np.diag(cov), 0.0))
    is_kt = np.array([f == "Kt" for f in setup.coords.fields])
    sigma = np.where(is_kt, -np.log(np.maximum(value, 1e-30)), np.nan)
    sigma_se = np.where(is_kt, stderr / np.maximum(value, 1e-30), np.nan)
    check_seed = seed_of(config.seed, Stream.CHECK)
    check = render_all(model, data.ids, value, check_seed, loop.jacobian_spp)
    c = data.target.shape[-1]
    model_rows = np.asarray(luminance(jnp.asarray(check)))[..., None] if c == 1 else check
    check_loss = 0.5 * float(np.mean(((model_rows - data.target) * data.w) ** 2))
    film, _ = r.render(FILM_SPP, seed=check_seed, materials=set_vector(r.materials, setup.params,
                                                                      jnp.asarray(value, jnp.float32)))
    fitted = np.asarray(luminance(jnp.asarray(film)))[..., None] if c == 1 else film
    averaged = [it for it in loop.iterations if it.averaged]
    paths = (scan_paths + loop.paths + data.count * (config.weight_renders * config.weight_spp * config.weighted
                                                     + loop.jacobian_spp) + FILM_SPP * r.npix)
    if loop.late_steps >= config.average:
        stop = f"mean of {loop.late_steps} averaged steps' targets after {len(loop.iterations)} steps"
    elif loop.late_steps > 0:
        stop = (f"--max-steps {config.max_steps} reached with {loop.late_steps} of {config.average} steps "
                "averaged: the loop did not settle (errors are from those)")
    else:
        stop = (f"--max-steps {config.max_steps} reached before the loop settled: no step was averaged; the "
                "value is the last step's point and its errors are unknown (NaN)")
    return FitResult(
        names=setup.names, initial=setup.theta0, start=start, value=value, stderr=stderr, covariance=cov,
        sigma=sigma, sigma_stderr=sigma_se,
        loss=float(np.mean([it.loss for it in averaged])) if averaged else float("nan"),
        check_loss=check_loss, check_spp=loop.jacobian_spp, iterations=loop.iterations, scan=scan, paths=paths,
        wall_s=time.perf_counter() - t_start, stop_reason=stop, pixels_fitted=data.count, fitted_image=film,
        residual_image=(fitted - setup.target.pixels).astype(np.float32),
        averaged_steps=loop.steps,
        extra={"stderr_iterates": np.sqrt(np.maximum(np.diag(loop.iterate_cov), 0.0) / max(loop.late_steps, 1)
                                          ).tolist(),
               "spp": loop.spp, "jacobian_spp": loop.jacobian_spp, "pixels_per_step": loop.pixels})
