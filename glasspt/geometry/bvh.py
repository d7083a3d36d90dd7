"""Pure-JAX BVH mesh backend: binned-SAH build in numpy, stack traversal in ``lax.while_loop``.

Build (:func:`build_bvh`), host side, vectorised over all nodes of one tree level at a time:

- triangles are binned by their bounding-box centroid into ``n_bins`` bins along each axis of
  the node's centroid bounds; the split with the lowest SAH cost ``N_L A_L + N_R A_R`` over all
  axes and bin boundaries is taken;
- a node with ``<= max_leaf`` triangles becomes a leaf (traversal tests a whole leaf at once,
  so a leaf of ``max_leaf`` triangles costs the same as a smaller one);
- nodes whose centroids all coincide, and every node below depth ``sah_depth``, are split at
  the median along the widest centroid axis, which bounds the tree depth (and the traversal
  stack) by ``sah_depth + log2(T)``.

Flattened layout (``N`` nodes, breadth-first, root 0): ``bbox_min/bbox_max`` (N, 3) float32,
``left/right`` (N,) int32 child ids (internal nodes), ``prim_start/prim_count`` (N,) int32 (leaves:
``prim_count > 0``, a range into the reordered triangles), triangles reordered as
``v0, e1 = v1 - v0, e2 = v2 - v0`` (T, 3) and ``prim_ids`` (T,) int32, the original index.

Traversal (per ray): a fixed-size stack (``STACK_SIZE`` = 64 entries) of (node, entry t) in a
``lax.while_loop``; each step pops one node, skips it if its entry t is beyond the closest hit
so far, tests a leaf's triangles (Möller–Trumbore, the same code as the brute-force backend) or
the two children's boxes (slab test with a precomputed inverse direction in which zero
components are replaced by +-1e-20, so there is no ``0 * inf``), pushing the far child first so
the near child is visited first.

Batching: ``closest_prim`` is per ray, but it carries a ``jax.custom_batching.custom_vmap``
rule: under ``jax.vmap`` (nested vmaps are flattened into one batch) the batch runs on ``lanes``
traversal lanes that are refilled with the next ray as soon as theirs finishes. A plain vmapped
``while_loop`` runs every ray for as many steps as the slowest ray of the batch (~19 steps mean
vs ~170 max on the bunny), which made it ~7x slower on 200k rays.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.custom_batching import custom_vmap
from jaxtyping import Array, Bool, Float, Int

from ..mathutil import max3, min3
from .triangle import _triangle_t

__all__ = ["BVH", "BVHBackend", "STACK_SIZE", "build_bvh"]

STACK_SIZE = 64
_TINY_DIR = 1e-20
# Slab-test exit distances are scaled up by this (about 2 * pbrt's gamma(3) in float32) so that
# rounding never culls a box that the ray actually touches.
_SLAB_SLACK = 1.0 + 8.0 * float(np.finfo(np.float32).eps)


@dataclass
class BVH:
    """Flattened BVH (host numpy arrays); see the module docstring for the layout."""

    bbox_min: np.ndarray  # (N, 3) float32
    bbox_max: np.ndarray  # (N, 3) float32
    left: np.ndarray  # (N,) int32
    right: np.ndarray  # (N,) int32
    prim_start: np.ndarray  # (N,) int32
    prim_count: np.ndarray  # (N,) int32, > 0 for leaves
    prim_ids: np.ndarray  # (T,) int32, original triangle index of each reordered slot
    depth: int  # number of levels (root only = 1)
    max_leaf: int

    @property
    def num_nodes(self) -> int:
        return int(self.bbox_min.shape[0])


def _bin_index(vals: np.ndarray, lo: np.ndarray, ext: np.ndarray, n_bins: int) -> np.ndarray:
    """Bin of each centroid coordinate in [lo, lo + ext] (ext may be 0 -> bin 0)."""
    scale = np.where(ext > 0, n_bins / np.where(ext > 0, ext, 1.0), 0.0)
    b = ((vals - lo) * scale).astype(np.int64)
    return np.clip(b, 0, n_bins - 1)


def _half_area(mn: np.ndarray, mx: np.ndarray) -> np.ndarray:
    e = np.maximum(mx - mn, 0.0)
    return e[..., 0] * e[..., 1] + e[..., 1] * e[..., 2] + e[..., 2] * e[..., 0]


def _sah_costs(c: np.ndarray, si: np.ndarray, lo_p: np.ndarray, ext_p: np.ndarray, ext: np.ndarray,
               tmin_t: np.ndarray, tmax_t: np.ndarray, n_nodes: int, n_bins: int) -> np.ndarray:
    """(K, 3, B - 1) surface-area cost of each node's split after each bin on each axis (inf
    where one side would be empty or the axis has no extent). ``c`` (N, 3) are the centroids of
    the nodes' triangles, ``si`` (N,) their node, ``lo_p``/``ext_p`` (N, 3) their node's centroid
    bounds, ``ext`` (K, 3) per node, ``tmin_t``/``tmax_t`` (3, N) the triangles' bounds."""
    B = n_bins
    costs = np.full((n_nodes, 3, B - 1), np.inf)
    for ax in range(3):
        b = _bin_index(c[:, ax], lo_p[:, ax], ext_p[:, ax], B)
        key = si * B + b
        cnt = np.bincount(key, minlength=n_nodes * B).reshape(n_nodes, B)
        # Per-bin triangle bounds (1-D ufunc.at per coordinate is ~4x faster than 2-D).
        mn_c = np.full((3, n_nodes * B), np.inf, np.float32)
        mx_c = np.full((3, n_nodes * B), -np.inf, np.float32)
        for k in range(3):
            np.minimum.at(mn_c[k], key, tmin_t[k])
            np.maximum.at(mx_c[k], key, tmax_t[k])
        mn = mn_c.T.reshape(n_nodes, B, 3)
        mx = mx_c.T.reshape(n_nodes, B, 3)
        lcnt = np.cumsum(cnt, axis=1)[:, :-1]
        rcnt = np.cumsum(cnt[:, ::-1], axis=1)[:, ::-1][:, 1:]
        lmn = np.minimum.accumulate(mn, axis=1)[:, :-1]
        lmx = np.maximum.accumulate(mx, axis=1)[:, :-1]
        rmn = np.minimum.accumulate(mn[:, ::-1], axis=1)[:, ::-1][:, 1:]
        rmx = np.maximum.accumulate(mx[:, ::-1], axis=1)[:, ::-1][:, 1:]
        cost = lcnt * _half_area(lmn, lmx) + rcnt * _half_area(rmn, rmx)
        ok = (lcnt > 0) & (rcnt > 0) & (ext[:, ax : ax + 1] > 0)
        costs[:, ax] = np.where(ok, cost, np.inf)
    return costs


def _split(perm: np.ndarray, pos: np.ndarray, p: np.ndarray, cnt_i: np.ndarray, cen: np.ndarray,
           tri_min: np.ndarray, tri_max: np.ndarray, use_sah: bool, n_bins: int) -> np.ndarray:
    """Split the inner nodes of one level: reorder their triangles in ``perm`` (in place; ``p``
    are the triangles at slots ``pos``, node by node, ``cnt_i`` per node) so that each node's
    left child comes first, and return (K,) the left children's triangle counts. A node splits
    at its cheapest SAH bin (``use_sah``), else at the median centroid of its widest axis."""
    B = n_bins
    Ki = cnt_i.size
    offs_i = np.cumsum(cnt_i) - cnt_i
    si = np.repeat(np.arange(Ki), cnt_i)
    c = cen[p]
    cmin = np.minimum.reduceat(c, offs_i, axis=0)
    cmax = np.maximum.reduceat(c, offs_i, axis=0)
    ext = cmax - cmin
    lo_p = cmin[si]
    ext_p = ext[si]
    if use_sah:
        costs = _sah_costs(c, si, lo_p, ext_p, ext, np.ascontiguousarray(tri_min[p].T),
                           np.ascontiguousarray(tri_max[p].T), Ki, B)
    else:
        costs = np.full((Ki, 3, B - 1), np.inf)
    flat = costs.reshape(Ki, -1)
    best = np.argmin(flat, axis=1)
    sah_ok = np.isfinite(flat[np.arange(Ki), best])
    best_axis = np.where(sah_ok, best // (B - 1), np.argmax(ext, axis=1))
    best_split = best % (B - 1)

    # Secondary sort key inside each node: SAH nodes -> 0/1 side, median nodes -> centroid.
    ax_p = best_axis[si]
    rows = np.arange(p.size)
    c_ax = c[rows, ax_p]
    b_p = _bin_index(c_ax, lo_p[rows, ax_p], ext_p[rows, ax_p], B)
    right_p = b_p > best_split[si]
    sah_p = sah_ok[si]
    key2 = np.where(sah_p, right_p.astype(np.float64), c_ax)
    order = np.lexsort((key2, si))
    perm[pos] = p[order]
    n_right_sah = np.bincount(si, weights=right_p & sah_p, minlength=Ki).astype(np.int64)
    return np.where(sah_ok, cnt_i - n_right_sah, cnt_i // 2)


def build_bvh(
    vertices: Float[np.ndarray, "T 3 3"],
    max_leaf: int = 4,
    n_bins: int = 12,
    sah_depth: int = 32,
) -> BVH:
    """Binned-SAH BVH over a (T, 3, 3) triangle soup (numpy; ~0.5 s for 70k triangles), built
    a level at a time: every node of a level is bounded, and split unless it is a leaf.

    Args:
      vertices: (T, 3, 3) float triangle soup (T >= 0).
      max_leaf: largest leaf (1..16).
      n_bins: SAH bins per axis (>= 2).
      sah_depth: levels built with SAH; deeper nodes use median splits.
    """
    if not 1 <= max_leaf <= 16:
        raise ValueError(f"max_leaf must be in 1..16, got {max_leaf}")
    if n_bins < 2:
        raise ValueError(f"n_bins must be >= 2, got {n_bins}")
    v = np.asarray(vertices, dtype=np.float32)
    T = int(v.shape[0])
    tri_min = v.min(axis=1)
    tri_max = v.max(axis=1)
    cen = 0.5 * (tri_min.astype(np.float64) + tri_max.astype(np.float64))
    perm = np.arange(T, dtype=np.int64)

    cap = max(2 * T - 1, 1)
    bmin = np.full((cap, 3), np.inf, np.float32)
    bmax = np.full((cap, 3), -np.inf, np.float32)
    left = np.zeros(cap, np.int32)
    right = np.zeros(cap, np.int32)
    pstart = np.zeros(cap, np.int32)
    pcount = np.zeros(cap, np.int32)
    if T == 0:
        return BVH(bmin, bmax, left, right, pstart, pcount, np.zeros(0, np.int32), 1, max_leaf)

    # The nodes of the current level: their ids, and the slots of perm their triangles fill.
    a_id = np.zeros(1, np.int64)
    a_start = np.zeros(1, np.int64)
    a_count = np.full(1, T, np.int64)
    next_id = 1
    depth = 0
    while a_id.size:
        depth += 1
        offs = np.cumsum(a_count) - a_count
        seg = np.repeat(np.arange(a_id.size), a_count)
        pos = a_start[seg] + (np.arange(int(a_count.sum())) - offs[seg])
        p = perm[pos]
        bmin[a_id] = np.minimum.reduceat(tri_min[p], offs, axis=0)
        bmax[a_id] = np.maximum.reduceat(tri_max[p], offs, axis=0)

        leaf = a_count <= max_leaf
        pstart[a_id[leaf]] = a_start[leaf]
        pcount[a_id[leaf]] = a_count[leaf]
        inner = ~leaf
        if not inner.any():
            break

        m = inner[seg]
        cnt_i = a_count[inner]
        n_left = _split(perm, pos[m], p[m], cnt_i, cen, tri_min, tri_max, depth <= sah_depth, n_bins)
        ids_i = a_id[inner]
        start_i = a_start[inner]
        child = next_id + 2 * np.arange(ids_i.size)
        left[ids_i] = child
        right[ids_i] = child + 1
        next_id += 2 * ids_i.size
        a_id = np.stack([child, child + 1], axis=1).reshape(-1)
        a_start = np.stack([start_i, start_i + n_left], axis=1).reshape(-1)
        a_count = np.stack([n_left, cnt_i - n_left], axis=1).reshape(-1)

    n = next_id
    return BVH(
        bmin[:n].copy(), bmax[:n].copy(), left[:n].copy(), right[:n].copy(),
        pstart[:n].copy(), pcount[:n].copy(), perm.astype(np.int32), depth, max_leaf,
    )


def _slab(o: Array, inv_d: Array, mn: Array, mx: Array, t_max: Array) -> tuple[Array, Array]:
    """Ray-box test: (entry t clamped to >= 0, hit) for boxes mn/mx (..., 3)."""
    t0 = (mn - o) * inv_d
    t1 = (mx - o) * inv_d
    tn = max3(jnp.minimum(t0, t1))
    tf = min3(jnp.maximum(t0, t1)) * _SLAB_SLACK
    tn = jnp.maximum(tn, 0.0)
    return tn, (tn <= tf) & (tn <= t_max)


# ---- traversal -------------------------------------------------------------------------------
# Per-ray state: (sp, stack_n (S,), stack_t (S,), best_t, best_i, steps); best_i is a slot in
# the reordered triangle arrays (-1: none yet).


def _safe_inv(d: Array) -> Array:
    d_safe = jnp.where(jnp.abs(d) < _TINY_DIR, jnp.where(d < 0, -_TINY_DIR, _TINY_DIR), d)
    return 1.0 / d_safe


def _ray_init(A: dict[str, Array], o: Array, inv_d: Array, t_max: Array) -> tuple[Array, ...]:
    """Fresh per-ray state: the root is pushed if the ray meets its box before ``t_max``, the
    distance beyond which hits do not count."""
    t_root, hit_root = _slab(o, inv_d, A["bbox_min"][0], A["bbox_max"][0], t_max)
    stack_n = jnp.zeros(STACK_SIZE, jnp.int32)
    stack_t = jnp.full(STACK_SIZE, jnp.inf, jnp.float32).at[0].set(t_root)
    zero = jnp.asarray(0, jnp.int32)
    return hit_root.astype(jnp.int32), stack_n, stack_t, t_max, jnp.asarray(-1, jnp.int32), zero


def _ray_step(A: dict[str, Array], L: int, T: int, any_hit: bool, o: Array, d: Array, inv_d: Array, state):
    """Pop one node and process it. A no-op (apart from ``steps``) when the stack is empty. With
    ``any_hit`` the stack is emptied once a hit is found (an occlusion query)."""
    sp, stack_n, stack_t, best_t, best_i, steps = state
    nonempty = sp > 0
    sp = jnp.maximum(sp - 1, 0)
    node = stack_n[sp]
    live = nonempty & (stack_t[sp] <= best_t)
    count = A["prim_count"][node]
    is_leaf = count > 0
    # Leaf: test up to L triangles of the node's range (closest first-found wins ties).
    start = A["prim_start"][node]
    for k in range(L):
        idx = jnp.minimum(start + k, T - 1)
        tk = _triangle_t(o, d, A["v0"][idx], A["e1"][idx], A["e2"][idx])
        better = live & (k < count) & (tk < best_t)
        best_t = jnp.where(better, tk, best_t)
        best_i = jnp.where(better, idx, best_i)
    # Inner node: test both children, push the far one first (the near one is popped next).
    inner = live & ~is_leaf
    kl = A["left"][node]
    kr = A["right"][node]
    tl, hl = _slab(o, inv_d, A["bbox_min"][kl], A["bbox_max"][kl], best_t)
    tr, hr = _slab(o, inv_d, A["bbox_min"][kr], A["bbox_max"][kr], best_t)
    hl = hl & inner
    hr = hr & inner
    swap = tr < tl  # right child is nearer
    near_n, far_n = jnp.where(swap, kr, kl), jnp.where(swap, kl, kr)
    near_t, far_t = jnp.where(swap, tr, tl), jnp.where(swap, tl, tr)
    near_h, far_h = jnp.where(swap, hr, hl), jnp.where(swap, hl, hr)
    stack_n = stack_n.at[sp].set(far_n)
    stack_t = stack_t.at[sp].set(far_t)
    sp = sp + far_h.astype(jnp.int32)
    stack_n = stack_n.at[sp].set(near_n)
    stack_t = stack_t.at[sp].set(near_t)
    sp = sp + near_h.astype(jnp.int32)
    if any_hit:
        sp = jnp.where(best_i >= 0, 0, sp)
    return sp, stack_n, stack_t, best_t, best_i, steps + nonempty.astype(jnp.int32)


def _finish(A: dict[str, Array], best_t: Array, best_i: Array) -> tuple[Array, Array]:
    prim = jnp.where(best_i >= 0, A["prim_ids"][jnp.maximum(best_i, 0)], -1)
    return best_t, prim.astype(jnp.int32)


def _traverse_one(A: dict[str, Array], o: Array, d: Array, t_max: Array, L: int, T: int, any_hit: bool):
    """One ray: ``lax.while_loop`` until the stack is empty. -> (t, prim, steps)."""
    inv_d = _safe_inv(d)
    state = lax.while_loop(
        lambda s: s[0] > 0, lambda s: _ray_step(A, L, T, any_hit, o, d, inv_d, s), _ray_init(A, o, inv_d, t_max)
    )
    t, prim = _finish(A, state[3], state[4])
    return t, prim, state[5]


def _traverse_wavefront(A: dict[str, Array], O: Array, D: Array, TMAX: Array, L: int, T: int, lanes: int,
                        any_hit: bool):
    """A batch of rays O, D (N, 3), their hits counted before TMAX (N,), on ``W = min(N, lanes)``
    lanes that are refilled with the next unstarted ray as soon as their ray finishes, so the
    loop runs for about ``sum(steps) / W + max(steps)`` iterations instead of ``max(steps)``
    iterations over all N rays (plain ``vmap`` of a ``while_loop``). -> (t (N,), prim (N,),
    steps (N,))."""
    N = O.shape[0]
    W = max(1, min(N, lanes))
    if N == 0:
        return (jnp.zeros(0, jnp.float32), jnp.zeros(0, jnp.int32), jnp.zeros(0, jnp.int32))
    inv_all = _safe_inv(D)
    init = jax.vmap(lambda o, iv, tm: _ray_init(A, o, iv, tm))
    step = jax.vmap(lambda o, d, iv, s: _ray_step(A, L, T, any_hit, o, d, iv, s))
    ray0 = jnp.arange(W, dtype=jnp.int32)
    carry: dict[str, Any] = dict(  # the while_loop's state: arrays and the lanes' traversal tuples
        ray=ray0, state=init(O[:W], inv_all[:W], TMAX[:W]), next=jnp.asarray(W, jnp.int32),
        out_t=jnp.full(N, jnp.inf, jnp.float32), out_i=jnp.full(N, -1, jnp.int32),
        out_s=jnp.zeros(N, jnp.int32),
    )

    def cond(c):
        return jnp.any(c["ray"] >= 0)

    def body(c):
        ray = c["ray"]
        r = jnp.maximum(ray, 0)
        state = step(O[r], D[r], inv_all[r], c["state"])
        sp, stack_n, stack_t, best_t, best_i, steps = state
        done = (ray >= 0) & (sp == 0)
        # Write finished rays' results (out-of-range index N = dropped).
        dst = jnp.where(done, ray, N)
        out_t = c["out_t"].at[dst].set(best_t, mode="drop")
        out_i = c["out_i"].at[dst].set(best_i, mode="drop")
        out_s = c["out_s"].at[dst].set(steps, mode="drop")
        # Refill finished lanes with the next rays, in lane order.
        rank = jnp.cumsum(done.astype(jnp.int32)) - 1
        new_ray = c["next"] + rank
        assign = done & (new_ray < N)
        ray = jnp.where(done, jnp.where(assign, new_ray, -1), ray)
        nr = jnp.minimum(jnp.maximum(new_ray, 0), N - 1)
        f_sp, _, f_st, f_bt, f_bi, f_steps = init(O[nr], inv_all[nr], TMAX[nr])
        sp = jnp.where(assign, f_sp, sp)
        stack_n = stack_n.at[:, 0].set(jnp.where(assign, 0, stack_n[:, 0]))
        stack_t = stack_t.at[:, 0].set(jnp.where(assign, f_st[:, 0], stack_t[:, 0]))
        best_t = jnp.where(assign, f_bt, best_t)
        best_i = jnp.where(assign, f_bi, best_i)
        steps = jnp.where(assign, f_steps, steps)
        nxt = c["next"] + jnp.sum(done.astype(jnp.int32))
        return dict(
            ray=ray, state=(sp, stack_n, stack_t, best_t, best_i, steps), next=nxt,
            out_t=out_t, out_i=out_i, out_s=out_s,
        )

    c = lax.while_loop(cond, body, carry)
    t, prim = _finish(A, c["out_t"], c["out_i"])
    return t, prim, c["out_s"]


def _in_axes(in_batched) -> tuple:
    """``jax.vmap``'s in_axes for the arguments a custom_vmap rule was given batched flags of
    (the BVH's arrays, a pytree, first)."""
    a_b, *rest = in_batched
    return (jax.tree_util.tree_map(lambda b: 0 if b else None, a_b),) + tuple(0 if b else None for b in rest)


@functools.lru_cache(maxsize=64)
def _make_traverse(L: int, T: int, lanes: int, any_hit: bool):
    """Per-ray traversal whose vmap rule runs the lane-refilling wavefront on the whole batch
    (one pair of custom_vmap functions per setting, shared by every call)."""

    @custom_vmap
    def batched(A, O, D, TMAX):  # O, D: (N, 3), TMAX: (N,)
        return _traverse_wavefront(A, O, D, TMAX, L, T, lanes, any_hit)

    @batched.def_vmap
    def batched_rule(axis_size, in_batched, A, O, D, TMAX):
        a_b, o_b, d_b, t_b = in_batched
        if any(jax.tree_util.tree_leaves(a_b)):  # backends vmapped over: no shared tree
            return jax.vmap(batched, in_axes=_in_axes(in_batched))(A, O, D, TMAX), (True, True, True)
        O = O if o_b else jnp.broadcast_to(O, (axis_size,) + O.shape)
        D = D if d_b else jnp.broadcast_to(D, (axis_size,) + D.shape)
        TMAX = TMAX if t_b else jnp.broadcast_to(TMAX, (axis_size,) + TMAX.shape)
        M, N = O.shape[0], O.shape[1]
        t, prim, steps = batched(A, O.reshape(M * N, 3), D.reshape(M * N, 3), TMAX.reshape(M * N))
        return (t.reshape(M, N), prim.reshape(M, N), steps.reshape(M, N)), (True, True, True)

    @custom_vmap
    def one(A, o, d, t_max):  # o, d: (3,), t_max: ()
        return _traverse_one(A, o, d, t_max, L, T, any_hit)

    @one.def_vmap
    def one_rule(axis_size, in_batched, A, o, d, t_max):
        a_b, o_b, d_b, t_b = in_batched
        if any(jax.tree_util.tree_leaves(a_b)):
            return jax.vmap(one, in_axes=_in_axes(in_batched))(A, o, d, t_max), (True, True, True)
        o = o if o_b else jnp.broadcast_to(o, (axis_size,) + o.shape)
        d = d if d_b else jnp.broadcast_to(d, (axis_size,) + d.shape)
        t_max = t_max if t_b else jnp.broadcast_to(t_max, (axis_size,))
        return batched(A, o, d, t_max), (True, True, True)

    return one


@jax.tree_util.register_pytree_node_class
class BVHBackend:
    """:class:`~glasspt.geometry.backend.MeshBackend` traversing a BVH in pure JAX.

    ``closest_prim`` is written per ray; under ``jax.vmap`` a custom batching rule traces the
    whole batch on ``lanes`` lanes that are refilled as rays finish (see
    :func:`_traverse_wavefront`); ``lanes=0`` disables that and uses a plain vmapped
    ``while_loop`` (every ray then costs as much as the slowest one of the batch).
    """

    name = "bvh"

    def __init__(
        self, arrays: dict[str, Array], num_triangles: int, max_leaf: int, depth: int, lanes: int = 2048
    ):
        self.arrays = arrays
        self.num_triangles = int(num_triangles)
        self.max_leaf = int(max_leaf)
        self.depth = int(depth)
        self.lanes = int(lanes)

    @classmethod
    def from_vertices(
        cls,
        vertices: Float[np.ndarray, "T 3 3"],
        device: Any = None,
        max_leaf: int = 4,
        n_bins: int = 12,
        lanes: int | None = None,
    ) -> BVHBackend:
        """Build the BVH (numpy) from a (T, 3, 3) soup and put its arrays on ``device``.

        ``device`` is a ``jax.Device`` (None: the default device). ``lanes`` is the width of the
        batched traversal (None: 2048 on CPU, where ~1-4k is fastest, 32768 on accelerators).
        """
        if lanes is None:
            platform = device.platform if device is not None else jax.default_backend()
            lanes = 2048 if platform == "cpu" else 32768
        v = np.asarray(vertices, dtype=np.float32)
        bvh = build_bvh(v, max_leaf=max_leaf, n_bins=n_bins)
        if bvh.depth >= STACK_SIZE:
            raise ValueError(f"BVH depth {bvh.depth} exceeds the traversal stack ({STACK_SIZE})")
        vr = v[bvh.prim_ids] if v.shape[0] else np.zeros((1, 3, 3), np.float32)
        host = dict(
            bbox_min=bvh.bbox_min, bbox_max=bvh.bbox_max, left=bvh.left, right=bvh.right,
            prim_start=bvh.prim_start, prim_count=bvh.prim_count,
            prim_ids=bvh.prim_ids if v.shape[0] else np.full(1, -1, np.int32),
            v0=vr[:, 0], e1=vr[:, 1] - vr[:, 0], e2=vr[:, 2] - vr[:, 0],
        )
        arrays = {k: jax.device_put(np.ascontiguousarray(a), device) for k, a in host.items()}
        return cls(arrays, v.shape[0], bvh.max_leaf, bvh.depth, lanes)

    def tree_flatten(self):
        keys = tuple(sorted(self.arrays))
        aux = (keys, self.num_triangles, self.max_leaf, self.depth, self.lanes)
        return tuple(self.arrays[k] for k in keys), aux

    @classmethod
    def tree_unflatten(cls, aux, children):
        keys, nt, ml, dp, lanes = aux
        return cls(dict(zip(keys, children, strict=True)), nt, ml, dp, lanes)

    def traverse(
        self, o: Float[Array, " 3"], d: Float[Array, " 3"], t_max: Float[Array, ""] | float = float("inf"),
        any_hit: bool = False,
    ) -> tuple[Float[Array, ""], Int[Array, ""], Int[Array, ""]]:
        """``(t, index, steps)``: the closest hit before ``t_max`` (``t_max, -1`` when there is
        none) and the number of nodes popped for this ray (diagnostics); with ``any_hit``, the
        first hit found before ``t_max`` instead, and the traversal stops there. Per ray;
        vmappable, jittable."""
        o = lax.stop_gradient(jnp.asarray(o, jnp.float32))
        d = lax.stop_gradient(jnp.asarray(d, jnp.float32))
        t_max = lax.stop_gradient(jnp.asarray(t_max, jnp.float32))
        if self.num_triangles == 0:
            return t_max, jnp.asarray(-1, jnp.int32), jnp.asarray(0, jnp.int32)
        if self.lanes <= 0:
            return _traverse_one(self.arrays, o, d, t_max, self.max_leaf, self.num_triangles, any_hit)
        return _make_traverse(self.max_leaf, self.num_triangles, self.lanes, any_hit)(self.arrays, o, d, t_max)

    def closest_t(self, o: Float[Array, " 3"], d: Float[Array, " 3"]) -> tuple[Float[Array, ""], Int[Array, ""]]:
        """``(t, index)`` of the closest hit (``+inf, -1`` on a miss); per ray, vmappable."""
        t, prim, _ = self.traverse(o, d)
        return t, prim

    def closest_prim(self, o: Float[Array, " 3"], d: Float[Array, " 3"]) -> Int[Array, ""]:
        """Index of the closest triangle hit (``t > 0``) or -1; per ray, vmappable, jittable."""
        return self.traverse(o, d)[1]

    def occluded(self, o: Float[Array, " 3"], d: Float[Array, " 3"], tfar: Float[Array, ""]) -> Bool[Array, ""]:
        """Whether a triangle is hit at ``0 < t < tfar`` (False for ``tfar <= 0``); per ray,
        vmappable, jittable. Boxes beyond ``tfar`` are skipped, and the traversal stops at the
        first hit it finds."""
        return self.traverse(o, d, jnp.maximum(tfar, 0.0), any_hit=True)[1] >= 0
