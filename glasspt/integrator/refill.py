"""Lane-refill rendering: a fixed set of lanes, each taking the next camera path when its own ends.

The fixed-loop tracer (:func:`glasspt.integrator.path.trace`) runs every path for
``max_depth + 1`` bounces, finished or not, because a vmapped loop steps all lanes together.
Most paths end early (they escape, are absorbed, or lose at Russian roulette), so at depth 16
most of that work is wasted. Here ``lanes`` paths are in flight at once; after every bounce the
lanes whose path ended add its radiance to its pixel and start the next unstarted path of the
batch, until all ``paths`` are done. Each path's value is the same function of (seed, pixel,
sample) as in the fixed loop, so the two give the same image up to the order of float
additions.

The loop is a ``lax.while_loop`` (its trip count depends on the paths), which has no
reverse-mode derivative: differentiable renders use the fixed loop.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from ..core.arrays import DeviceGeometry, DeviceMaterials
from .camera import CameraFrame, view_ray
from .path import LightTable, PathState, TraceConfig, bounce, start_state
from .rng import path_key, uniforms


class _Lanes(NamedTuple):
    state: PathState  # batched over lanes
    key: Array  # (L,) uint32 key of each lane's path (rng.path_key)
    depth: Array  # (L,) int32 index of the next ray of each lane's path
    path: Array  # (L,) int32 path id within the batch, or -1 for an idle lane
    acc: Array  # (npix, 3) accumulated radiance
    next_path: Array  # () int32 first path id not yet started


def render_paths(
    frame: CameraFrame,
    mats: DeviceMaterials,
    geo: DeviceGeometry,
    lights: LightTable,
    backend,
    cfg: TraceConfig,
    seed: Array,
    first_sample: Array,
    width: int,
    height: int,
    paths: int | Array,
    lanes: int,
    pixel_ids: Array | None = None,
    sel_mats: DeviceMaterials | None = None,
) -> Array:
    """Sum of radiance per pixel, (width * height, 3), over ``paths`` camera paths.

    Path ``p`` is sample ``first_sample + p // npix`` of pixel ``p % npix``. With ``pixel_ids``
    (K,) (flat indices y * W + x) only those pixels are traced: path ``p`` is sample
    ``first_sample + p // K`` of pixel ``pixel_ids[p % K]``, and the result is (K, 3), in that
    order. ``paths`` may be a traced integer (one compile serves every count). ``sel_mats`` is
    the lobe-choice table (see :func:`glasspt.integrator.path.bounce`). Forward-mode
    derivatives (``jax.jvp``) pass through; reverse mode does not.
    """
    npix = width * height
    rows = npix if pixel_ids is None else int(pixel_ids.shape[0])
    lanes = min(lanes, paths) if isinstance(paths, int) else lanes

    def pixel_of(path_id):
        return path_id % rows if pixel_ids is None else pixel_ids[path_id % rows]

    def camera(path_id):
        pixel = pixel_of(path_id)
        key = path_key(seed, pixel, first_sample + path_id // rows)
        o, d = view_ray(frame, pixel, uniforms(key, 0, 2), width, height)
        return key, start_state(o, d)

    def camera_states(path_ids: Array, any_new: Array) -> tuple[Array, PathState]:
        # Inside a cond the keys and camera rays are computed once, into buffers: fused into
        # their consumers instead, XLA repeats the whole hash-to-ray chain for each state field.
        def new(ids):
            return jax.vmap(camera)(ids)

        def none(ids):
            return jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(new, ids))

        return jax.lax.cond(any_new, new, none, path_ids)

    def step(ln: _Lanes) -> _Lanes:
        active = ln.path >= 0
        pid = jnp.maximum(ln.path, 0)
        st = jax.vmap(lambda k, i, s: bounce(mats, geo, lights, backend, cfg, k, i, s, sel_mats))(
            ln.key, ln.depth, ln.state)
        with jax.named_scope("refill"):
            return refilled(ln, st, active, pid)

    def refilled(ln: _Lanes, st, active: Array, pid: Array) -> _Lanes:
        done = active & ~st.alive
        acc = ln.acc.at[pid % rows].add(jnp.where(done[:, None], st.radiance, 0.0))
        # Lanes whose path ended take the next unstarted paths, in lane order.
        new_id = ln.next_path + jnp.cumsum(done.astype(jnp.int32)) - 1
        refill = done & (new_id < paths)
        fresh_key, fresh = camera_states(jnp.where(refill, new_id, 0), jnp.any(refill))
        state = jax.tree_util.tree_map(
            lambda f, s: jnp.where(refill.reshape((-1,) + (1,) * (f.ndim - 1)), f, s), fresh, st
        )
        key = jnp.where(refill, fresh_key, ln.key)
        path = jnp.where(refill, new_id, jnp.where(done, -1, ln.path))
        depth = jnp.where(refill, 0, ln.depth + 1)
        next_path = ln.next_path + jnp.sum(done.astype(jnp.int32))
        return _Lanes(state, key, depth.astype(jnp.int32), path.astype(jnp.int32), acc, next_path)

    first = jnp.arange(lanes, dtype=jnp.int32)
    key0, state0 = jax.vmap(camera)(first)
    first = jnp.where(first < paths, first, -1)
    idle = first < 0  # lanes beyond a traced path count carry the inactive ray
    state0 = state0._replace(o=jnp.where(idle[:, None], 0.0, state0.o), d=jnp.where(idle[:, None], 0.0, state0.d),
                             alive=state0.alive & ~idle)
    ln0 = _Lanes(state0, key0, jnp.zeros(lanes, jnp.int32), first, jnp.zeros((rows, 3), jnp.float32),
                 jnp.minimum(jnp.int32(lanes), jnp.asarray(paths, jnp.int32)))
    out = jax.lax.while_loop(lambda ln: jnp.any(ln.path >= 0), step, ln0)
    return out.acc
