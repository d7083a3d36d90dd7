"""The stages of a fit, in the order :func:`glasspt.fit` calls them: read and check the inputs,
find each free ior's basin, weight the pixels, run the loop, and summarise."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import jax.numpy as jnp
import numpy as np

from ..errors import UsageError
from ..mathutil import luminance
from ..params import Param, entry_names, get_vector, parse_params, set_vector
from ..scene.types import Scene
from .basin import Scan
from .bounds import GAIN_RANGE, ranges_for
from .config import FitConfig
from .coords import Coordinates
from .inputs import ALPHA_MASK, Target, alpha_mask, drop_saturated, load_mask, parse_inits, parse_ranges, target_of
from .loop import LoopResult, run_loop, step_spp
from .pixels import PixelData, draw
from .problem import PixelModel
from .result import FitResult
from .seeds import Stream, rng_of, seed_of
from .views import View, check_sizes, gain_names, resolve_cameras
from .weighting import noise_weights, render_all

if TYPE_CHECKING:
    from ..integrator.render import Renderer

FILM_SPP = 16  # samples per pixel of the fitted film (a picture of the fit, not used in its numbers)
# Least context pixels (ones no fitted material reaches) that set a view's start gain by
# themselves; a view with fewer starts from all its fitted pixels.
MIN_CONTEXT = 16


@dataclass
class Setup:
    """A fit's checked inputs and the objects every stage shares."""

    renderer: Renderer  # the model's renderer (the views' cameras stacked when there are several)
    params: list[Param]
    names: list[str]  # entry names: the materials' entries, then the gains' (3 per view) if fitted
    coords: Coordinates
    theta0: np.ndarray  # (P,) physical start
    targets: list[Target]  # one per view
    view_names: list[str]
    view_renderers: list[Renderer]  # each view's camera alone (its whole-film renders)
    data: PixelData  # the fitted pixels of every view (ids v * npix + pixel), mask weights only
    model: PixelModel
    scan_positions: dict[int, np.ndarray]  # ior entry -> data rows of the pixels its material reaches
    gain_entries: int = 0  # the last entries of theta are the views' gains (3 per view)
    gains_from_context: bool = False  # every view's start gain came from its context pixels (held in the scan)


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


def _view_pixels(renderer: Renderer, params: list[Param], target: Target, weights: np.ndarray | None,
                 config: FitConfig, view: int, context: int, label: str
                 ) -> tuple[np.ndarray, np.ndarray, str, np.ndarray | None]:
    """One view's fitted pixels: flat ids (K,), their mask weights (K,), how they were chosen,
    and the pilot's touch fraction of the fitted materials (H * W,) (None with a mask); without
    a mask, up to ``context`` pixels that no fitted material reaches are added (drawn evenly
    over them: a gain's context). Pixels the target has saturated are left out
    (a clipped value is unknown). ``label`` names the view in errors."""
    frac = None
    if weights is None:
        pilot = seed_of(config.seed, Stream.PILOT, view)
        frac = renderer.touch_fraction(sorted({p.index for p in params}), config.pilot_spp, seed=pilot).reshape(-1)
        ids = np.flatnonzero(frac >= config.roi_threshold)
        if ids.size == 0:
            raise UsageError(f"no pixel{label} sees the fitted material(s) {', '.join(p.material for p in params)} "
                             f"(in >= {config.roi_threshold:g} of its paths); check the camera or give a mask")
        how = f">= {config.roi_threshold:g} of {config.pilot_spp} pilot paths reach the material"
        if context > 0:
            # Unsaturated ones only: the pixels no path takes to the material are often the lamp's.
            untouched = np.flatnonzero((frac == 0.0) & ~target.saturated.reshape(-1))
            extra, valid = draw(untouched, min(context, untouched.size), rng_of(config.seed, Stream.GAIN_CONTEXT, view))
            ids = np.union1d(ids, extra[valid])
            how += f", and {int(valid.sum())} it never reaches for the gain"
    else:
        ids = np.flatnonzero(weights.reshape(-1) > 0)
        how = "mask > 0"
    ids, saturated = drop_saturated(target, ids)
    if target.saturation is not None:
        how += f"; {saturated} left out as saturated, a stored value >= {target.saturation:g}"
    mask_w = np.ones(ids.size, np.float32) if weights is None else weights.reshape(-1)[ids]
    return ids, mask_w, how, frac


def _initial_gains(model: PixelModel, data: PixelData, theta: np.ndarray, views: int, npix: int,
                   seeds: tuple[int, int], spp: int, context: np.ndarray) -> tuple[np.ndarray, bool]:
    """(V * 3,) each view's least-squares gain per channel at ``theta`` (gains of 1), inside
    the gain range, and whether every view's came from its context rows (``context`` (K,): rows
    that no fitted material reaches). Those rows see only the known scene, so their gain is
    right whatever the material's start; a view with fewer than ``MIN_CONTEXT`` of them uses all
    its rows, where the gain also absorbs the start material's error (in Kt above all).

    The gain is sum(w^2 t m) / sum(w^2 m_A m_B) over two independent renders m_A, m_B (m their
    mean): with one render's sum(w^2 m^2) below, its noise would add to the denominator and pull
    the gain low (measured in docs/fit.md, "Gains")."""
    view = data.ids // npix
    own = np.array([np.sum(context & (view == v)) >= MIN_CONTEXT for v in range(views)], bool)
    rows = np.flatnonzero(np.where(own[view], context, True))
    m_a, m_b = (render_all(model, data.ids[rows], theta, s, spp).astype(np.float64) for s in seeds)
    w2 = data.w[rows].astype(np.float64) ** 2
    t = data.target[rows].astype(np.float64)
    out = np.ones((views, 3))
    for v in range(views):
        sel = view[rows] == v
        num = np.sum(w2[sel] * 0.5 * (m_a[sel] + m_b[sel]) * t[sel], axis=0)
        den = np.sum(w2[sel] * m_a[sel] * m_b[sel], axis=0)
        out[v] = np.where(den > 0, num / np.maximum(den, 1e-30), 1.0)
    return np.clip(out, GAIN_RANGE[0], GAIN_RANGE[1]).reshape(-1), bool(own.all())


def prepare(scene: Scene, views: list[View], fit: list[str], init: Mapping | None, ranges: Mapping | None,
            config: FitConfig, width: int | None, height: int | None, max_depth: int | None,
            backend: str | None, devices, progress: Callable[[str], None] | None, fit_gain: bool = False,
            target_noise: tuple[float, float] | None = None) -> Setup:
    """Check every input (one-line errors) and choose the fitted pixels of every view."""
    from ..integrator.render import Renderer

    if not views:
        raise UsageError("fit: give a target (or at least one --view)")
    params = parse_params(list(fit), scene.materials, flag="--fit")
    if not params:
        raise UsageError("--fit: name at least one MATERIAL.FIELD to fit")
    depth = scene.settings.max_depth if max_depth is None else max_depth
    base = Renderer(scene, width=width, height=height, max_depth=depth, backend=backend, rr_depth=depth + 1,
                    devices=devices)
    cameras, view_names = resolve_cameras(views, scene)
    check_sizes(cameras, view_names, base.width, base.height)
    view_renderers = [base if v.camera is None else base.with_cameras([c]) for v, c in
                      zip(views, cameras, strict=True)]
    targets = [_target_of(v.target, base.width, base.height, config) for v in views]
    channels = {t.pixels.shape[-1] for t in targets}
    if len(channels) > 1:
        raise UsageError("--view: every view's target must be RGB, or every one luminance (Y) only")
    c = channels.pop()
    if fit_gain and c == 1:
        raise UsageError(f"--fit-gain: the target {targets[0].path} is luminance (Y) only; a gain per channel "
                         "needs an RGB target")
    if target_noise is not None and not (all(np.isfinite(target_noise)) and min(target_noise) >= 0
                                         and max(target_noise) > 0):
        raise UsageError(f"--target-noise: expected GAIN,READ with both >= 0 and not both 0, got {target_noise}")
    fields = [p.field for p in params for _ in range(p.size)]
    names = entry_names(params)
    lo, hi = ranges_for(fields, parse_ranges(_as_items({k: list(v) for k, v in (ranges or {}).items()}), params))
    inits = parse_inits(_as_items(init), params)
    theta0 = _start(params, base, inits, lo, hi, names, fields)
    npix = base.npix
    ids_all, target_rows, w_rows, context_rows = [], [], [], []
    pilot_fracs: list[np.ndarray | None] = []
    for v, (rv, tgt, view) in enumerate(zip(view_renderers, targets, views, strict=True)):
        where = f" of view {view_names[v]}" if len(views) > 1 else ""
        weights = _mask_of(view.mask, base.width, base.height, tgt)
        ids, mask_w, how, frac = _view_pixels(rv, params, tgt, weights, config, v,
                                              config.gain_context if fit_gain else 0, where)
        pilot_fracs.append(frac)
        if progress is not None:
            progress(f"fitting {ids.size} of {npix} pixels{where} ({how})")
        ids_all.append(ids + v * npix)
        context_rows.append(np.zeros(ids.size, bool) if frac is None else frac[ids] < config.roi_threshold)
        target_rows.append(tgt.pixels.reshape(-1, c)[ids])
        w_rows.append(np.repeat(np.sqrt(mask_w)[:, None], c, axis=1))
    ids = np.concatenate(ids_all)
    target = np.concatenate(target_rows).astype(np.float32)
    target_var = None if target_noise is None else \
        (target_noise[0] * np.maximum(target, 0.0) + target_noise[1]).astype(np.float32)
    data = PixelData(ids, target, np.concatenate(w_rows).astype(np.float32), target_var)
    renderer = base if len(views) == 1 and views[0].camera is None else base.with_cameras(cameras)
    offsets = np.cumsum([0] + [p.size for p in params])
    iors = {int(offsets[i]): p for i, p in enumerate(params) if p.field == "ior"}
    fd = {k: config.ior_step for k in iors}
    gain_views = len(views) if fit_gain else 0
    model = PixelModel(renderer, params, fd, c == 1, min(ids.size, config.max_pixels), gain_views=gain_views)
    coords = Coordinates(tuple(fields), lo, hi)
    gains_from_context = False
    if fit_gain:
        names, coords, theta0, gains_from_context = _with_gains(model, data, names, coords, theta0, view_names,
                                                                npix, config, np.concatenate(context_rows),
                                                                progress)
    one_material = len({p.index for p in params}) == 1  # the pilot's fractions are then each ior's own
    scan_positions = {k: _scan_rows(p, view_renderers, ids, npix, config, pilot_fracs if one_material else None)
                      for k, p in iors.items()}
    return Setup(renderer, params, names, coords, theta0, targets, view_names, view_renderers, data, model,
                 scan_positions, 3 * gain_views, gains_from_context)


def _with_gains(model: PixelModel, data: PixelData, names: list[str], coords: Coordinates, theta0: np.ndarray,
                view_names: list[str], npix: int, config: FitConfig, context: np.ndarray, progress
                ) -> tuple[list[str], Coordinates, np.ndarray, bool]:
    """The entry names, coordinates and start with each view's three gains appended, starting
    at their least-squares values, and whether those came from context rows alone
    (:func:`_initial_gains`)."""
    n = 3 * len(view_names)
    names = names + gain_names(view_names)
    coords = Coordinates(coords.fields + ("gain",) * n, np.concatenate([coords.lo, np.full(n, GAIN_RANGE[0])]),
                         np.concatenate([coords.hi, np.full(n, GAIN_RANGE[1])]))
    seeds = (seed_of(config.seed, Stream.GAIN_START, 0), seed_of(config.seed, Stream.GAIN_START, 1))
    gains, from_context = _initial_gains(model, data, np.concatenate([theta0, np.ones(n)]), len(view_names), npix,
                                         seeds, config.weight_spp, context)
    if progress is not None:
        how = "the pixels no fitted material reaches" if from_context else "the fitted pixels at the start"
        progress(f"initial gains (least squares on {how}): "
                 + "  ".join(f"{name} {g:.4f}" for name, g in zip(names[-n:], gains, strict=True)))
    return names, coords, np.concatenate([theta0, gains]), from_context


def _scan_rows(param: Param, view_renderers: list[Renderer], ids: np.ndarray, npix: int, config: FitConfig,
               known: list[np.ndarray | None] | None = None) -> np.ndarray:
    """The data rows of the pixels whose pilot paths reach ``param``'s material (an ior's scan
    positions), over every view; all rows when none do. ``known``: each view's pilot touch
    fraction of that material where it was rendered already."""
    rows = []
    for v, rv in enumerate(view_renderers):
        frac = known[v] if known is not None else None
        if frac is None:
            frac = rv.touch_fraction([param.index], config.pilot_spp, seed=seed_of(config.seed, Stream.PILOT, v))
        in_view = np.flatnonzero(ids // npix == v)
        rows.append(in_view[frac.reshape(-1)[ids[in_view] - v * npix] >= config.roi_threshold])
    found = np.concatenate(rows)
    return found if found.size else np.arange(ids.size)


def global_step(setup: Setup, config: FitConfig, progress) -> tuple[np.ndarray, dict, int]:
    """The start of the loop: each free ior in its basin (:mod:`glasspt.inverse.basin`)."""
    theta = setup.theta0.copy()
    if not config.global_step or not setup.scan_positions:
        return theta, {}, 0
    scan = Scan(setup.model, setup.data, setup.coords, setup.renderer.width, config, progress, setup.names,
                setup.renderer.npix)
    levels = {}
    # Gains set by the context pixels stay there: the scan's rows are the material's, where a
    # gain trades against Kt almost freely, and profiling both let a wrong ior fit as well as the
    # true one on the three-view photo bunny (docs/fit_results.md).
    held = ("ior", "gain") if setup.gains_from_context else ("ior",)
    for k, positions in setup.scan_positions.items():
        others = [i for i, f in enumerate(setup.coords.fields) if f not in held]
        theta, found = scan.find(theta, k, others, positions)
        levels[setup.names[k]] = [asdict(lv) for lv in found]
    return theta, levels, scan.paths


def weighted_loop(setup: Setup, theta: np.ndarray, config: FitConfig, progress, on_iteration
                  ) -> tuple[PixelData, LoopResult]:
    """Inverse-variance weights at ``theta`` (:mod:`glasspt.inverse.weighting`), then the loop;
    returns the weighted pixels and the loop's result."""
    data = setup.data
    if config.weighted:
        loop_spp = step_spp(setup.model, config, config.ramp)[0]
        data = data.with_weights(noise_weights(setup.model, data, theta, config.seed, config.weight_renders,
                                               config.weight_spp, loop_spp))
        if progress is not None:
            progress(f"weights: inverse variance from {config.weight_renders} renders of {config.weight_spp} spp")
    return data, run_loop(setup.model, data, setup.coords, theta, config, progress, on_iteration)


def _view_films(setup: Setup, value: np.ndarray, seed: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Each view's whole film at ``value`` (gain times render, FILM_SPP, the CHECK stream) and
    its residual image against the view's target (H, W, C)."""
    r = setup.renderer
    mats = set_vector(r.materials, setup.params, jnp.asarray(value, jnp.float32))
    gains = value[value.size - setup.gain_entries:].reshape(-1, 3) if setup.gain_entries else None
    films, residuals = [], []
    for v, (rv, tgt) in enumerate(zip(setup.view_renderers, setup.targets, strict=True)):
        film, _ = rv.render(FILM_SPP, seed=seed_of(seed, Stream.CHECK, v), materials=mats)
        if gains is not None:
            film = (film * gains[v]).astype(np.float32)
        fitted = np.asarray(luminance(jnp.asarray(film)))[..., None] if tgt.luminance_only else film
        films.append(film)
        residuals.append((fitted - tgt.pixels).astype(np.float32))
    return films, residuals


def summarise(setup: Setup, data: PixelData, start: np.ndarray, loop: LoopResult, scan: dict, scan_paths: int,
              config: FitConfig, t_start: float) -> FitResult:
    """Errors, the check render and the fitted film at the loop's estimate (``data``: the
    weighted pixels the loop ran on)."""
    model, r = setup.model, setup.renderer
    value = loop.value
    cov = loop.covariance
    stderr = np.sqrt(np.maximum(np.diag(cov), 0.0))
    is_kt = np.array([f == "Kt" for f in setup.coords.fields])
    sigma = np.where(is_kt, -np.log(np.maximum(value, 1e-30)), np.nan)
    sigma_se = np.where(is_kt, stderr / np.maximum(value, 1e-30), np.nan)
    check_seed = seed_of(config.seed, Stream.CHECK)
    check = render_all(model, data.ids, value, check_seed, loop.jacobian_spp)
    c = data.target.shape[-1]
    model_rows = np.asarray(luminance(jnp.asarray(check)))[..., None] if c == 1 else check
    check_loss = 0.5 * float(np.mean(((model_rows - data.target) * data.w) ** 2))
    films, residuals = _view_films(setup, value, config.seed)
    averaged = [it for it in loop.iterations if it.averaged]
    paths = (scan_paths + loop.paths + data.count * (config.weight_renders * config.weight_spp * config.weighted
                                                     + loop.jacobian_spp) + FILM_SPP * r.npix * len(films))
    if loop.late_steps >= config.average:
        stop = f"pooled estimate of {loop.late_steps} averaged steps after {len(loop.iterations)} steps"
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
        wall_s=time.perf_counter() - t_start, stop_reason=stop, pixels_fitted=data.count, fitted_images=films,
        residual_images=residuals, view_names=setup.view_names, gain_entries=setup.gain_entries,
        averaged_steps=loop.steps,
        extra={"stderr_iterates": np.sqrt(np.maximum(np.diag(loop.iterate_cov), 0.0) / max(loop.late_steps, 1)
                                          ).tolist(),
               "targets_mean": loop.targets_mean.tolist(), "spp": loop.spp, "jacobian_spp": loop.jacobian_spp,
               "pixels_per_step": loop.pixels})
