"""The JAX BVH on a mesh of a million triangles agrees with Embree on random rays.

The mesh is the Stanford bunny with every triangle split into 4 at its edge midpoints, twice
(69,451 x 16 = 1,111,216 triangles). Split triangles are coplanar with their neighbours and share
edges, so many rays meet two triangles at the same t: a differing id with the same t (1e-5
relative) is a tie, not a disagreement. Embree's watertight test and the BVH's Möller–Trumbore
test may still decide a ray that grazes an edge differently (2 of 2,120 rays against brute
force on the plain bunny, see test_geometry.py); 0.1% of the rays are allowed that.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest

from glasspt.geometry import make_backend
from glasspt.geometry.backend import embree_available
from glasspt.geometry.bvh import STACK_SIZE
from glasspt.geometry.rays import rays_toward_box

BUNNY = Path(__file__).resolve().parent.parent / "scenes" / "stanford-bunny.obj"
N_RAYS = 20_000


def _plane_t(o: np.ndarray, d: np.ndarray, tris: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """float64 t at which ray k meets the plane of triangle ids[k] (inf for -1)."""
    out = np.full(len(ids), np.inf)
    hit = ids >= 0
    v = tris[ids[hit]].astype(np.float64)
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    out[hit] = np.einsum("ij,ij->i", v[:, 0] - o[hit], n) / np.einsum("ij,ij->i", d[hit], n)
    return out


@pytest.mark.slow
@pytest.mark.skipif(not embree_available(), reason="embreex not installed")
def test_bvh_matches_embree_on_a_million_triangles():
    import trimesh

    m = trimesh.load(BUNNY, force="mesh", process=False)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    for _ in range(2):
        v, f = trimesh.remesh.subdivide(v, f)
    tris = np.ascontiguousarray(v[f], dtype=np.float32)
    assert len(tris) >= 1_000_000
    o, d = rays_toward_box(tris, N_RAYS, seed=7)

    bvh = make_backend("bvh", tris)
    assert bvh.depth < STACK_SIZE
    emb = make_backend("embree", tris)
    ids_b = np.asarray(jax.jit(jax.vmap(bvh.closest_prim))(o, d))
    ids_e = np.asarray(emb.trace_host(o, d))
    assert 0.3 < np.mean(ids_e >= 0) < 0.9  # the rays test both hits and misses

    t_b = _plane_t(o, d, tris, ids_b)
    t_e = _plane_t(o, d, tris, ids_e)
    differ = ids_b != ids_e
    both = differ & np.isfinite(t_b) & np.isfinite(t_e)
    gap = np.abs(np.where(both, t_b, 0.0) - np.where(both, t_e, 0.0))
    tie = both & (gap <= 1e-5 * np.maximum(np.abs(np.where(both, t_e, 0.0)), 1e-6))
    unexplained = np.count_nonzero(differ & ~tie)
    assert unexplained <= N_RAYS // 1000, (unexplained, np.nonzero(differ & ~tie)[0][:10])
    same = ~differ & (ids_e >= 0)
    assert np.count_nonzero(same) > 0.25 * N_RAYS
