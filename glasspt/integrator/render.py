"""Whole-image rendering: batches of samples accumulated into a linear RGB image.

One flat ``vmap`` over (pixel, sample) pairs traces a batch of whole passes (every pixel once per
pass); batches are accumulated on the host side of a Python loop, so memory does not grow with
spp. A :class:`Renderer` holds the jit-compiled pass function for one scene and one static
configuration, so repeated renders (other seeds, other materials, gradients) reuse it.
"""

from __future__ import annotations

import copy
import hashlib
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..core.arrays import DeviceGeometry, DeviceMaterials
from ..geometry.backend import make_backend
from ..scene.types import Camera, Scene
from .accumulator import Accumulator, to_fixed
from .caches import LRUCache, by_identity
from .camera import CameraFrame, camera_frame, view_ray
from .device_scene import device_geometry, device_materials
from .devices import DevicePlan, DeviceSpec, select_devices
from .outputs import RADIANCE, SIGNATURE, TOUCH, WEIGHTS, PassOutput
from .path import TraceConfig, light_table, trace
from .refill import render_paths
from .rng import path_key, uniforms

DEFAULT_BATCH_PATHS = 1 << 17  # paths per jit call of the fixed loop
DEFAULT_REFILL_BATCH_PATHS = 1 << 19  # paths per call with lane refill (a long batch hides the tail)
DEFAULT_LANES = 1 << 15


def enable_compilation_cache(path: str | None = None) -> None:
    """Turn on JAX's persistent compilation cache (default ``~/.cache/glasspt/jax``).

    ``GLASSPT_JAX_CACHE`` names another folder; ``GLASSPT_JAX_CACHE=off`` leaves it off (the
    benchmark does that so that compile times are real).
    """
    path = path or os.environ.get("GLASSPT_JAX_CACHE", os.path.expanduser("~/.cache/glasspt/jax"))
    if path == "off":
        return
    try:
        os.makedirs(path, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    except (OSError, AttributeError):  # a read-only home or an old jax: run without the cache
        pass


@dataclass
class RenderStats:
    """What a render cost: wall times in seconds and throughput in samples (camera paths) / s."""

    spp: int
    paths: int
    compile_s: float
    render_s: float
    batches: int

    @property
    def samples_per_s(self) -> float:
        return self.paths / self.render_s if self.render_s > 0 else float("nan")


@dataclass
class ProgressiveResult:
    """What :meth:`Renderer.render_progressive` returns: the (H, W, 3) float32 mean of the
    samples done, the accumulator (summed over processes: a checkpoint), this process's stats,
    and why it stopped early (None: every sample was rendered)."""

    image: np.ndarray
    accumulator: Accumulator
    stats: RenderStats
    stopped: str | None


# Bounded caches (see :mod:`.caches`), keyed by identity with a reference to the object. The
# sizes: a renderer uses a few pass functions per (spp batch, output, pixel subset), a fit about
# ten, so 32 keep several scenes' worth; each entry keeps its mesh backend (its arrays) alive.
PASS_FUNCTION_CACHE_SIZE = 32  # pass functions (jit wrappers) by static settings and backend
COMPILED_CACHE_SIZE = 32  # executables by (pass function, device, argument shapes)
MESH_ON_DEVICE_CACHE_SIZE = 8  # (backend, device) -> the backend's arrays on that device
VJP_CACHE_SIZE = 16  # reverse-mode functions by pass function
_PASS_FUNCTIONS: LRUCache[PassFunction] = LRUCache(PASS_FUNCTION_CACHE_SIZE)
_MESH_ON_DEVICE: LRUCache[list] = LRUCache(MESH_ON_DEVICE_CACHE_SIZE)
_COMPILED: LRUCache[Callable] = LRUCache(COMPILED_CACHE_SIZE)  # compile time is measured, not hidden


def _pass_function(cfg: TraceConfig, width: int, height: int, passes: int, backend, lanes: int = 0,
                   output: PassOutput = RADIANCE, roi: int = 0) -> PassFunction:
    """fn(frame, mats, geo, light_spheres, seed, first_sample[, sel, frozen_w, pixel_ids, touch_mask])
    -> per pixel sums.

    ``output`` (fixed loop only; see :mod:`.outputs`) is what is returned: :data:`RADIANCE` the
    (H*W, 3) sum of the ``passes`` samples of each pixel, :data:`SIGNATURE` the (H*W,) uint32
    structure fingerprints (see :meth:`Renderer.signatures`), :data:`WEIGHTS` the
    (passes * H*W, max_depth + 1, 2, 3) lobe probabilities of every path's vertices, which
    ``frozen_w`` (same shape) takes back to replay the paths with those weights, and
    :data:`TOUCH` the (H*W,) int32 number of the pixel's samples whose path hit a material that
    ``touch_mask`` ((M,) bool, one entry per material) marks.

    ``roi > 0`` traces only the ``roi`` pixels ``pixel_ids`` (flat indices y * W + x) instead of
    the whole film; per-pixel results then have ``roi`` rows, in that order.

    ``lanes = 0`` traces every path in one vmap with the fixed-length loop (differentiable);
    ``lanes > 0`` uses :func:`glasspt.integrator.refill.render_paths` with that many lanes
    (faster, forward only). Jitted functions are shared by every :class:`Renderer` with the
    same static settings (and the same mesh backend object), so scenes that differ only in
    their arrays (other materials, positions, camera) reuse one compilation; the
    ``PASS_FUNCTION_CACHE_SIZE`` most recently used are kept.
    """
    key = (cfg, width, height, passes, by_identity(backend), lanes, output, roi)
    if key in _PASS_FUNCTIONS:
        return _PASS_FUNCTIONS[key]
    npix = roi if roi > 0 else width * height
    mesh_tree = jax.tree_util.tree_structure(backend)

    if lanes > 0:
        if output != RADIANCE:
            raise ValueError(f"lane refill renders radiance only (got output {output.name!r})")

        def fn_refill(mesh_leaves, frame, mats, geo, light_spheres, seed, first_sample):
            mesh = jax.tree_util.tree_unflatten(mesh_tree, mesh_leaves)
            lights = light_table(mats, geo, light_spheres, cfg.light_select)
            return render_paths(frame, mats, geo, lights, mesh, cfg, seed, first_sample,
                                width, height, passes * npix, lanes)

        _PASS_FUNCTIONS[key] = PassFunction(jax.jit(fn_refill), backend)
        return _PASS_FUNCTIONS[key]

    def one(mesh, frame, mats, geo, lights, seed, first_sample, flat, sel, frozen_w, pixel_ids, touch_mask):
        pixel = flat % npix if pixel_ids is None else pixel_ids[flat % npix]
        sample = first_sample + flat // npix
        key = path_key(seed, pixel, sample)
        jitter = uniforms(key, 0, 2)
        o, d = view_ray(frame, pixel, jitter, width, height)
        end, w = trace(mats, geo, lights, mesh, cfg, key, o, d, sel, frozen_w, output.record_weights,
                       touch_mask if output.uses_touch_mask else None)
        return output.of_path(end, w, key)

    def fn(mesh_leaves, frame: CameraFrame, mats: DeviceMaterials, geo: DeviceGeometry, light_spheres: Array,
           seed, first_sample, sel: DeviceMaterials | None = None, frozen_w: Array | None = None,
           pixel_ids: Array | None = None, touch_mask: Array | None = None):
        mesh = jax.tree_util.tree_unflatten(mesh_tree, mesh_leaves)
        lights = light_table(mats if sel is None else sel, geo, light_spheres, cfg.light_select)
        flat = jnp.arange(passes * npix, dtype=jnp.int32)
        w_axis = None if frozen_w is None else 0
        out = jax.vmap(one, in_axes=(None, None, None, None, None, None, None, 0, None, w_axis, None, None))(
            mesh, frame, mats, geo, lights, seed, first_sample, flat, sel, frozen_w, pixel_ids, touch_mask
        )
        return output.reduce(out, passes, npix)

    _PASS_FUNCTIONS[key] = PassFunction(jax.jit(fn), backend)
    return _PASS_FUNCTIONS[key]


class PassFunction:
    """A jitted pass function whose first argument is the mesh backend's arrays.

    Called as ``f(frame, mats, geo, light_spheres, seed, first_sample, ...)``; the backend's
    arrays are passed in, not closed over, because XLA embeds closed-over arrays in the
    executable as constants: on a 1.1M-triangle BVH (68 MiB of arrays) compiling one closed-over
    query added 310 MiB of resident memory, against 80 MiB with the arrays as an argument.
    """

    def __init__(self, jitted: jax.stages.Wrapped, backend):
        self.jitted = jitted
        self.backend = backend
        self.mesh_leaves = jax.tree_util.tree_leaves(backend)

    def leaves_on(self, device) -> list:
        """The backend's arrays on ``device``: one copy per backend and device, shared by every
        pass function of that backend (an array already there is not copied)."""
        key = (by_identity(self.backend), device.id)
        if key not in _MESH_ON_DEVICE:
            _MESH_ON_DEVICE[key] = jax.device_put(self.mesh_leaves, device)
        return _MESH_ON_DEVICE[key]

    def __call__(self, *args):
        return self.jitted(self.mesh_leaves, *args)


_REFILL_PIXEL_FUNCTIONS: LRUCache[PassFunction] = LRUCache(PASS_FUNCTION_CACHE_SIZE)


def _refill_pixels_function(cfg: TraceConfig, width: int, height: int, backend, lanes: int, rows: int
                            ) -> PassFunction:
    """fn(frame, mats, geo, light_spheres, seed, sel, pixel_ids, paths) -> (rows, 3) per-pixel
    sums of ``paths`` (traced) lane-refill paths over the pixels ``pixel_ids`` (rows,): path p
    is sample p // rows of pixel ``pixel_ids[p % rows]``. Shared like :func:`_pass_function`."""
    key = (cfg, width, height, by_identity(backend), lanes, rows)
    if key not in _REFILL_PIXEL_FUNCTIONS:
        mesh_tree = jax.tree_util.tree_structure(backend)

        def fn(mesh_leaves, frame, mats, geo, light_spheres, seed, sel, pixel_ids, paths):
            mesh = jax.tree_util.tree_unflatten(mesh_tree, mesh_leaves)
            lights = light_table(mats if sel is None else sel, geo, light_spheres, cfg.light_select)
            return render_paths(frame, mats, geo, lights, mesh, cfg, seed, jnp.int32(0), width, height, paths,
                                lanes, pixel_ids, sel)

        _REFILL_PIXEL_FUNCTIONS[key] = PassFunction(jax.jit(fn), backend)
    return _REFILL_PIXEL_FUNCTIONS[key]


_VJP_FUNCTIONS: LRUCache[Callable] = LRUCache(VJP_CACHE_SIZE)


def _vjp_function(pass_fn: PassFunction) -> Callable:
    """jit(materials, cotangent -> cotangent of the materials) for one pass function."""
    key = by_identity(pass_fn)
    if key not in _VJP_FUNCTIONS:

        def vjp(mesh_leaves, frame, mats, geo, light_spheres, seed, first, sel, cot):
            _, pull = jax.vjp(lambda m: pass_fn.jitted(mesh_leaves, frame, m, geo, light_spheres, seed, first, sel),
                              mats)
            return pull(cot)[0]

        jitted = jax.jit(vjp)
        _VJP_FUNCTIONS[key] = lambda *args: jitted(pass_fn.mesh_leaves, *args)
    return _VJP_FUNCTIONS[key]


def _digest(tree) -> str:
    """sha256 of a pytree of arrays: shapes, dtypes and bytes."""
    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(tree):
        a = np.asarray(leaf)
        h.update(repr((a.shape, a.dtype.str)).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


@dataclass(init=False)
class Renderer:
    """A scene prepared for rendering: device arrays, mesh backend and compiled pass functions.

    ``width``/``height`` override the scene's film. ``backend`` overrides the scene's
    ``render.mesh_backend``. ``batch_paths`` bounds the number of paths traced per jit call.
    ``lanes`` is the number of paths in flight in :meth:`render` (lane refill, see
    :mod:`glasspt.integrator.refill`); 0 uses the fixed-length loop there too.
    :meth:`render_jax` always uses the fixed-length loop, which has reverse-mode derivatives.
    ``devices`` (``None``: the default device, ``"all"``, a count, or a list of ``jax.Device``)
    are the local devices :meth:`render` deals batches to (see :mod:`.devices`); the other
    methods run on the default device.

    The fields hold the resolved values (``width``, ``height`` and ``batch_paths`` are never
    None after construction); the constructor takes None for "the scene's or the default".
    """

    scene: Scene
    width: int
    height: int
    max_depth: int | None
    mis: str | None
    backend: str | None
    rr_depth: int | None
    batch_paths: int
    lanes: int
    devices: DeviceSpec

    def __init__(self, scene: Scene, width: int | None = None, height: int | None = None,
                 max_depth: int | None = None, mis: str | None = None, backend: str | None = None,
                 rr_depth: int | None = None, batch_paths: int | None = None, lanes: int = DEFAULT_LANES,
                 devices: DeviceSpec = None) -> None:
        self.scene = scene
        self.max_depth = max_depth
        self.mis = mis
        self.backend = backend
        self.rr_depth = rr_depth
        self.lanes = lanes
        self.devices = devices
        st = self.scene.settings
        self.width = int(width or self.scene.film.width)
        self.height = int(height or self.scene.film.height)
        self.cfg = TraceConfig(
            max_depth=int(self.max_depth if self.max_depth is not None else st.max_depth),
            rr_depth=int(self.rr_depth if self.rr_depth is not None else st.rr_depth),
            mis=self.mis or st.mis,
            ndf=self.scene.materials.models("ndf", st.ndf),
            fresnel=self.scene.materials.models("fresnel", st.fresnel),
            light_select=st.light_select,
            side_normal=st.side_normal,
        )
        self.frame = camera_frame(self.scene.camera, self.width, self.height)
        self.geometry = device_geometry(self.scene)
        self.materials = device_materials(self.scene.materials)
        mats = self.scene.materials
        emissive = np.max(mats.emission, axis=1) > 0 if len(mats.names) else np.zeros(0, bool)
        sph_mat = self.scene.spheres.material
        self.light_spheres = jnp.asarray(np.nonzero(emissive[sph_mat])[0] if len(sph_mat) else [], jnp.int32)
        tris = self.scene.triangles.vertices
        kind = self.backend or st.mesh_backend
        self.mesh_backend = make_backend(kind, np.asarray(tris, np.float32)) if len(tris) else None
        self.backend_name = self.mesh_backend.name if self.mesh_backend is not None else "none"
        if batch_paths is None:
            batch_paths = DEFAULT_REFILL_BATCH_PATHS if self.lanes > 0 else DEFAULT_BATCH_PATHS
        self.batch_paths = batch_paths
        devs = self.devices if isinstance(self.devices, (list, tuple)) else select_devices(self.devices)
        self.device_plan = DevicePlan.for_devices(devs)
        self._replicas: dict = {}

    def with_devices(self, devices: DeviceSpec) -> Renderer:
        """This renderer (same mesh backend, same compiled functions) dealing its batches to
        other local ``devices`` (as the ``devices`` field)."""
        other = copy.copy(self)
        other.devices = devices
        devs = devices if isinstance(devices, (list, tuple)) else select_devices(devices)
        other.device_plan = DevicePlan.for_devices(devs)
        return other

    def with_cameras(self, cameras: Sequence[Camera]) -> Renderer:
        """This renderer (same film size, mesh backend and compiled functions) seeing through
        ``cameras``: one camera replaces the scene's; several are views, their frames stacked,
        and pixel renders (:meth:`render_pixels_refill_jax`, :meth:`render_pixels_chunks_jax`)
        take ids ``v * npix + y * W + x`` for pixel (x, y) of view v. Whole-film renders of
        such a renderer see view 0: render each view through its own ``with_cameras([c])``."""
        if not cameras:
            raise ValueError("with_cameras needs at least one camera")
        other = copy.copy(self)
        frames = [camera_frame(c, self.width, self.height) for c in cameras]
        other.frame = frames[0] if len(frames) == 1 else jax.tree_util.tree_map(lambda *a: jnp.stack(a), *frames)
        other._replicas = {}
        other.__dict__.pop("_scene_digest", None)  # the frame is part of it
        return other

    @property
    def npix(self) -> int:
        return self.width * self.height

    def passes_per_batch(self, spp: int, batch_paths: int | None = None) -> int:
        return int(max(1, min(spp, (batch_paths or self.batch_paths) // self.npix)))

    def pass_fn(self, passes: int, lanes: int = 0, output: PassOutput = RADIANCE, roi: int = 0) -> PassFunction:
        """The jitted function tracing ``passes`` samples per pixel (shared, see _pass_function)."""
        return _pass_function(self.cfg, self.width, self.height, passes, self.mesh_backend, lanes,
                              output, roi)

    def batches(self, spp: int, batch_paths: int | None = None, npix: int | None = None) -> list[tuple[int, int]]:
        """(first_sample, passes) of each batch of passes over ``npix`` pixels (default the film);
        every batch but the last is full."""
        bp = batch_paths or self.batch_paths
        k = self.passes_per_batch(spp, bp) if npix is None else int(max(1, min(spp, bp // npix)))
        out, s = [], 0
        while s < spp:
            n = min(k, spp - s)
            out.append((s, n))
            s += n
        return out

    def render(
        self,
        spp: int,
        seed: int = 0,
        materials: DeviceMaterials | None = None,
        progress: Callable[[int, int], None] | None = None,
    ) -> tuple[np.ndarray, RenderStats]:
        """Render ``spp`` samples per pixel; returns the (H, W, 3) float32 mean and the stats.

        ``progress(done_spp, spp)`` is called after each round of batches. The compile time of
        the first batch (and of a shorter last batch) is reported separately from the render
        time. Ctrl-C raises ``KeyboardInterrupt`` here; :meth:`render_progressive` keeps the
        finished batches instead.
        """
        res = self.render_progressive(spp, seed, materials=materials, progress=progress)
        if res.stopped == "interrupted":
            raise KeyboardInterrupt
        return res.image, res.stats

    def config_fingerprint(self, materials: DeviceMaterials | None = None) -> str:
        """sha256 of everything besides seed and spp that decides a render's bits: camera,
        materials, geometry, tracer settings, film, lanes and batch size, mesh backend."""
        mats = self.materials if materials is None else materials
        if getattr(self, "_scene_digest", None) is None:  # the geometry is fixed: hash it once
            self._scene_digest = _digest((self.frame, self.geometry, self.light_spheres))
        h = hashlib.sha256()
        h.update(repr((self.cfg, self.width, self.height, self.lanes, self.batch_paths,
                       self.backend_name, self._scene_digest, _digest(mats))).encode())
        return h.hexdigest()

    def compiled_pass_text(self, spp: int, device=None) -> str:
        """The compiled text (XLA's HLO after optimisation) of the lane-refill pass that renders
        ``spp`` samples per pixel of the film on ``device`` (default the first device): what
        profiles read to name the ops that ran."""
        dev = device or jax.devices()[0]
        fn = self.pass_fn(self.passes_per_batch(spp), self.lanes)
        args = self._device_inputs(dev, self.materials) + (np.uint32(0), np.int32(0))
        return str(self._compiled(fn, args, dev)[0].as_text())

    def _device_inputs(self, device, mats: DeviceMaterials) -> tuple:
        """(frame, mats, geometry, light_spheres) on ``device``; all but mats are kept."""
        key = device.id
        if key not in self._replicas:
            self._replicas[key] = jax.device_put((self.frame, self.geometry, self.light_spheres), device)
        frame, geo, ls = self._replicas[key]
        return frame, jax.device_put(mats, device), geo, ls

    def _compiled(self, fn: PassFunction, args: tuple, device) -> tuple[Any, float]:
        """XLA's compiled ``fn`` for these argument shapes on ``device`` (compiled once per
        process), and its compile time (0 when it was compiled before)."""
        leaves, tree = jax.tree_util.tree_flatten(args)
        sig = (by_identity(fn), device.id, tree, tuple((jnp.shape(x), jnp.result_type(x)) for x in leaves))
        compile_s = 0.0
        if sig not in _COMPILED:
            t0 = time.perf_counter()
            _COMPILED[sig] = fn.jitted.lower(fn.leaves_on(device), *args).compile()
            compile_s = time.perf_counter() - t0
        return _COMPILED[sig], compile_s

    def _executable(self, fn: PassFunction, args: tuple, device) -> tuple[Callable, float]:
        """The compiled ``fn`` as a function of ``args`` alone (its mesh leaves bound), and its
        compile time (0 when it was compiled before)."""
        exe, compile_s = self._compiled(fn, args, device)
        mesh = fn.leaves_on(device)
        return (lambda *a: exe(mesh, *a)), compile_s

    def _round(self, round_batches: list[tuple[int, int]], mats: DeviceMaterials, seed: int, like: np.ndarray
               ) -> tuple[np.ndarray, float, float, int]:
        """One round of :meth:`render_progressive` on this process's device slots: the sum of
        its batches' fixed-point totals (shaped as ``like``), compile and render seconds, and the
        paths traced."""
        calls = []
        compile_s = 0.0
        for slot, dev in self.device_plan.my_slots(len(round_batches)):
            first, n = round_batches[slot]
            args = self._device_inputs(dev, mats) + tuple(jax.device_put((np.uint32(seed), np.int32(first)), dev))
            exe, c = self._executable(self.pass_fn(n, self.lanes), args, dev)
            compile_s += c
            calls.append((exe, args, n))
        t0 = time.perf_counter()
        outs = [exe(*args) for exe, args, _ in calls]  # dispatched to all devices at once
        fixed = sum((to_fixed(np.asarray(o)) for o in outs), np.zeros_like(like))
        return fixed, compile_s, time.perf_counter() - t0, sum(n for _, _, n in calls) * self.npix

    def render_progressive(
        self,
        spp: int,
        seed: int = 0,
        *,
        materials: DeviceMaterials | None = None,
        resume: Accumulator | None = None,
        progress: Callable[[int, int], None] | None = None,
        should_stop: Callable[[], bool] | None = None,
        want_snapshot: Callable[[], bool] | None = None,
        on_snapshot: Callable[[Accumulator], None] | None = None,
    ) -> ProgressiveResult:
        """Render batches in rounds over :attr:`devices` (and every process), keeping each
        finished round.

        Round r gives batch ``r * G + k`` of :meth:`batches` to global device slot k (see
        :mod:`glasspt.integrator.devices`). After each round every process agrees whether all
        finished it (a round cut by Ctrl-C is dropped everywhere), whether to stop
        (``should_stop()`` true anywhere: a deadline), and whether to take a snapshot
        (``want_snapshot()``: then ``on_snapshot`` gets the accumulator summed over processes, on
        every process; not on the round that stops, whose result is returned). ``resume``
        continues a checkpoint (it must match, see :meth:`Accumulator.check_matches`); the
        result then has the same bits as an uninterrupted render. ``stopped`` is None,
        ``"time limit"`` or ``"interrupted"``.
        """
        mats = self.materials if materials is None else materials
        passes = self.passes_per_batch(spp)
        plan = self.device_plan
        if resume is None:
            local = Accumulator.empty(self.npix, passes, seed, self.config_fingerprint(mats))
        else:
            local = Accumulator(resume.total if plan.process_index == 0 else np.zeros_like(resume.total),
                                resume.samples_done, resume.passes, resume.seed, resume.config)
        todo = [b for b in self.batches(spp) if b[0] >= local.samples_done]
        compile_s = render_s = 0.0
        timed_paths = rounds = 0
        stopped = None

        def snapshot() -> Accumulator:
            return Accumulator(plan.sum_over_processes(local.total), local.samples_done, local.passes,
                               local.seed, local.config)

        for r0 in range(0, len(todo), plan.global_slots):
            round_batches = todo[r0:r0 + plan.global_slots]
            ok, fixed = True, None
            try:
                fixed, c_s, r_s, paths = self._round(round_batches, mats, seed, local.total)
                compile_s, render_s, timed_paths = compile_s + c_s, render_s + r_s, timed_paths + paths
            except KeyboardInterrupt:
                ok = False
            stop = (not ok) or (should_stop is not None and should_stop())
            snap = want_snapshot is not None and want_snapshot()
            ok, stop, snap = plan.agree(ok, stop, snap)
            if ok:
                assert fixed is not None  # all processes finished the round, this one included
                local.add(fixed, sum(n for _, n in round_batches))
                rounds += 1
                if progress is not None:
                    progress(local.samples_done, spp)
            else:
                stopped = "interrupted"
            if stopped is None and stop and local.samples_done < spp:
                stopped = "time limit"
            if stop:
                break
            if snap and on_snapshot is not None:
                on_snapshot(snapshot())
        total = snapshot()
        stats = RenderStats(total.samples_done, timed_paths, compile_s, render_s, rounds)
        return ProgressiveResult(total.image(self.height, self.width), total, stats, stopped)

    def image_vjp(self, materials: DeviceMaterials, cotangent: Array, spp: int, seed: int = 0,
                  select: DeviceMaterials | None = None) -> DeviceMaterials:
        """Reverse mode, one batch at a time: the cotangent (H, W, 3) of the image pulled back to
        the material table (same structure as ``materials``).

        Each batch's backward pass is run and freed before the next, so peak memory is that of
        one batch (at most 131,072 paths, each storing one path state per bounce), whatever
        the spp. ``select`` defaults to the stop-gradient materials (the lobe choices' table).
        """
        sel = jax.lax.stop_gradient(materials) if select is None else select
        cot = jnp.reshape(jnp.asarray(cotangent, jnp.float32), (self.npix, 3)) / spp
        total = jax.tree_util.tree_map(jnp.zeros_like, materials)
        for first, n in self._fixed_loop_batches(spp):
            vjp_fn = _vjp_function(self.pass_fn(n))
            g = vjp_fn(self.frame, materials, self.geometry, self.light_spheres, jnp.uint32(seed),
                       jnp.int32(first), sel, cot)
            total = jax.tree_util.tree_map(jnp.add, total, g)
        return total

    def _fixed_loop_batches(self, spp: int):
        return self.batches(spp, min(self.batch_paths, DEFAULT_BATCH_PATHS))

    def _fixed_loop(self, output: PassOutput, materials: DeviceMaterials, spp: int, seed: int | Array,
                    select: DeviceMaterials | None = None, frozen_w: Array | None = None,
                    touch_mask: Array | None = None) -> list[Array]:
        """Each fixed-loop batch's ``output`` over the film, for ``spp`` samples from sample 0:
        the one batch loop of the whole-film fixed-loop renders. ``frozen_w`` (spp * H * W, ...)
        is sliced to each batch's paths."""
        outs = []
        for first, n in self._fixed_loop_batches(spp):
            frozen = None if frozen_w is None else frozen_w[first * self.npix:(first + n) * self.npix]
            outs.append(self.pass_fn(n, output=output)(self.frame, materials, self.geometry, self.light_spheres,
                                                       jnp.uint32(seed), jnp.int32(first), select, frozen,
                                                       None, touch_mask))
        return outs

    def render_jax(self, materials: DeviceMaterials, spp: int, seed: int | Array = 0,
                   select: DeviceMaterials | None = None, frozen_w: Array | None = None) -> Array:
        """Differentiable render: (H, W, 3) mean of ``spp`` samples as a JAX array.

        ``select`` fixes the material table that makes the discrete sampling choices (lobe and
        light selection). ``frozen_w`` (spp * H * W, max_depth + 1, 2, 3), from
        :meth:`lobe_weights`, replays every path with the lobe weights of another render: the
        weights the derivative holds fixed. Finite differences pass both, so that at fixed
        random numbers the estimator is the function whose derivative autodiff computes.
        """
        total = jnp.zeros((self.npix, 3), jnp.float32)
        for part in self._fixed_loop(RADIANCE, materials, spp, seed, select, frozen_w):
            total = total + part
        return (total / spp).reshape(self.height, self.width, 3)

    def lobe_weights(self, materials: DeviceMaterials, spp: int, seed: int = 0,
                     select: DeviceMaterials | None = None) -> Array:
        """(spp * H * W, max_depth + 1, 2, 3) lobe probabilities at every vertex of every sample path
        (the BSDF sample's, the light sample's MIS pdf's; see :func:`glasspt.integrator.path.bounce`).

        Path ``sample * H * W + pixel``; the order :meth:`render_jax` takes them back in.
        """
        return jnp.concatenate(self._fixed_loop(WEIGHTS, materials, spp, seed, select), axis=0)

    def signatures(self, materials: DeviceMaterials, spp: int, seed: int = 0,
                   select: DeviceMaterials | None = None, frozen_w: Array | None = None) -> np.ndarray:
        """(H, W) uint32 fingerprint of the discrete structure of each pixel's sample paths.

        Each path hashes, vertex by vertex, which primitive it hit, whether its light sample
        counted, and its BSDF sample's lobe, TIR and validity outcome; a pixel sums its paths'
        hashes. Two renders with the same seed, ``select`` and ``frozen_w`` have the same
        fingerprint at a pixel exactly when (up to a 2^-32 collision) no path of that pixel
        changed its discrete structure: there the estimator is a smooth function of the
        materials, and elsewhere a finite difference sees a jump that no derivative has.
        """
        total = np.zeros(self.npix, np.uint32)
        for part in self._fixed_loop(SIGNATURE, materials, spp, seed, select, frozen_w):
            total = total + np.asarray(part, np.uint32)
        return total.reshape(self.height, self.width)

    def touch_fraction(self, material_ids: Iterable[int], spp: int, seed: int = 0) -> np.ndarray:
        """(H, W) fraction of each pixel's ``spp`` sample paths that hit, at any vertex, one of the
        materials ``material_ids`` (rows of the material table, any number of them; empty: 0).

        The indices become an (M,) bool mask, one entry per material, so one compiled function
        serves every choice of materials. A single int is refused (a TypeError): it was a
        bitmask of the materials before, and would silently mean one material now."""
        if isinstance(material_ids, (int, np.integer)):
            raise TypeError("touch_fraction takes a collection of material indices, not an int (bitmask)")
        n_mats = int(self.materials.ior.shape[0])
        ids = np.asarray(list(material_ids), np.int64).reshape(-1)
        if ids.size and (ids.min() < 0 or ids.max() >= n_mats):
            raise ValueError(f"material indices must be in [0, {n_mats}) (got {ids.tolist()})")
        mask = np.zeros(n_mats, bool)
        mask[ids] = True
        total = np.zeros(self.npix, np.int64)
        for part in self._fixed_loop(TOUCH, self.materials, spp, seed, touch_mask=jnp.asarray(mask)):
            total += np.asarray(part, np.int64)
        return (total / spp).reshape(self.height, self.width)

    def render_pixels_jax(self, materials: DeviceMaterials, pixel_ids: Array, spp: int, seed: int | Array = 0,
                          select: DeviceMaterials | None = None) -> Array:
        """Differentiable render of the pixels ``pixel_ids`` (K,) only (flat indices y * W + x):
        (K, 3), each pixel the same mean of ``spp`` samples that :meth:`render_jax` gives it.

        With several local :attr:`devices` (one process), each batch's passes are split evenly
        over them with ``shard_map`` (device d traces passes ``first + d * m ...``; the
        ``n mod D`` left over run on the default device) and summed with ``psum``: the same
        paths, so the same estimator, up to the order of float additions. This is what the fit
        (renders and forward-mode Jacobians) runs on, and it composes with ``jit``, ``jvp`` and
        ``vmap``.
        """
        ids = jnp.asarray(pixel_ids, jnp.int32)
        k = int(ids.shape[0])
        total = jnp.zeros((k, 3), jnp.float32)
        for first, n in self.batches(spp, min(self.batch_paths, DEFAULT_BATCH_PATHS), npix=k):
            total = total + self._pixel_passes_sum(materials, ids, seed, first, n, select)
        return total / spp

    def render_pixels_chunks_jax(self, materials: DeviceMaterials, pixel_ids: Array, chunk: int,
                                 n_chunks: int | Array, seed: int | Array = 0,
                                 select: DeviceMaterials | None = None) -> Array:
        """(K, 3) mean of ``n_chunks * chunk`` samples of the pixels ``pixel_ids``: the same
        paths, so the same estimator, as :meth:`render_pixels_jax` at that spp (up to the order of
        float additions), traced ``chunk`` samples per pixel at a time in a loop.

        ``n_chunks`` may be a traced integer: one compiled function (and one forward-mode
        Jacobian of it) then serves every spp that is a multiple of ``chunk``, where
        :meth:`render_pixels_jax` compiles the path tracer again for each spp. This is what the
        fit runs on (its scans, solves, weights and errors render at several spp).
        """
        ids = jnp.asarray(pixel_ids, jnp.int32)
        k = int(ids.shape[0])
        count = jnp.asarray(n_chunks, jnp.int32)

        def body(c, total):
            return total + self._pixel_passes_sum(materials, ids, seed, c * chunk, chunk, select)

        total = jax.lax.fori_loop(0, count, body, jnp.zeros((k, 3), jnp.float32))
        return total / (count * chunk).astype(jnp.float32)

    def render_pixels_refill_jax(self, materials: DeviceMaterials, pixel_ids: Array, spp: int | Array,
                                 seed: int | Array = 0, select: DeviceMaterials | None = None,
                                 cfg: TraceConfig | None = None, lanes: int | None = None) -> Array:
        """(K, 3) mean of ``spp`` samples (may be traced) of the pixels ``pixel_ids`` (K,), by
        lane refill (:mod:`.refill`) under ``cfg`` (default this renderer's): with the same
        ``cfg``, the same paths and so the same estimator as :meth:`render_pixels_jax`. Paths
        that end early (escape, absorption, roulette) free their lane for the next, so a
        config with Russian roulette costs what its paths' lengths cost. Forward-mode
        derivatives only; on the default device."""
        ids = jnp.asarray(pixel_ids, jnp.int32)
        k = int(ids.shape[0])
        fn = _refill_pixels_function(cfg or self.cfg, self.width, self.height, self.mesh_backend,
                                     int(lanes or self.lanes), k)
        n = jnp.asarray(spp, jnp.int32)
        total = fn(self.frame, materials, self.geometry, self.light_spheres, jnp.uint32(seed), select, ids, n * k)
        return total / n.astype(jnp.float32)

    def _pixel_passes_sum(self, materials: DeviceMaterials, ids: Array, seed, first: int | Array, n: int,
                          select: DeviceMaterials | None) -> Array:
        """(K, 3) sum of the ``n`` passes from sample index ``first`` (may be traced) over the pixels
        ``ids``, split over the local devices when there are several."""
        k = int(ids.shape[0])
        devs = self.device_plan.devices
        first = jnp.asarray(first, jnp.int32)
        total = jnp.zeros((k, 3), jnp.float32)
        per_device = n // len(devs) if self.device_plan.process_count == 1 else 0
        if len(devs) > 1 and per_device > 0:
            total = total + self._sharded_pixels(materials, ids, seed, first, per_device, select)
            first, n = first + per_device * len(devs), n - per_device * len(devs)
        if n > 0:
            fn = self.pass_fn(n, roi=k)
            total = total + fn(self.frame, materials, self.geometry, self.light_spheres, jnp.uint32(seed),
                               first, select, None, ids)
        return total

    def _sharded_pixels(self, materials: DeviceMaterials, ids: Array, seed, first: int | Array, per_device: int,
                        select: DeviceMaterials | None) -> Array:
        """(K, 3) sum of passes ``first .. first + D * per_device`` of the pixels ``ids``, device d
        of the D local devices tracing ``per_device`` of them."""
        from jax.sharding import Mesh, PartitionSpec

        devs = self.device_plan.devices
        fn = self.pass_fn(per_device, roi=int(ids.shape[0]))
        mesh = Mesh(np.array(devs), ("batch",))

        def body(firsts, mesh_leaves, frame, mats, geo, light_spheres, seed_, sel, pixel_ids):
            out = fn.jitted(mesh_leaves, frame, mats, geo, light_spheres, seed_, firsts[0], sel, None, pixel_ids)
            return jax.lax.psum(out, "batch")

        rep = PartitionSpec()
        sharded = jax.shard_map(body, mesh=mesh, in_specs=(PartitionSpec("batch"),) + (rep,) * 8, out_specs=rep,
                                check_vma=False)
        firsts = jnp.asarray(first, jnp.int32) + jnp.int32(per_device) * jnp.arange(len(devs), dtype=jnp.int32)
        return sharded(firsts, fn.mesh_leaves, self.frame, materials, self.geometry, self.light_spheres,
                       jnp.uint32(seed), select, ids)
