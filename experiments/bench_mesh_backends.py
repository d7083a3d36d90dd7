"""Rays/s of the mesh backends (brute, embree, bvh) on the Stanford bunny under jit + vmap.

Usage: .venv/bin/python experiments/bench_mesh_backends.py [--rays 200000] [--brute-rays 2000]
       [--backends embree,bvh,bvh-plain,brute]

``bvh-plain`` is the BVH traversed by a plain vmapped while_loop (``lanes=0``), for comparison.

Rays start on a sphere of 1.5x the bunny's bounding radius and aim at uniform points in its
bounding box (about 60% hit). Compile time (lower + compile) is reported separately from the
run time, which is the best of ``--repeats`` runs (results are block_until_ready'd). Brute force
is O(T) per ray, and bvh-plain pays the slowest ray's cost for every ray, so both are timed on
fewer rays.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import numpy as np
import trimesh

from glasspt.geometry import make_backend
from glasspt.geometry.rays import rays_toward_box

ROOT = Path(__file__).resolve().parents[1]
BUNNY = ROOT / "scenes" / "stanford-bunny.obj"


def load_bunny() -> np.ndarray:
    m = trimesh.load(BUNNY, force="mesh", process=False)
    return np.ascontiguousarray(np.asarray(m.vertices)[np.asarray(m.faces)], dtype=np.float32)


def bench(name: str, tris: np.ndarray, o: np.ndarray, d: np.ndarray, repeats: int) -> None:
    t0 = time.perf_counter()
    if name == "bvh-plain":  # BVH with a plain vmapped while_loop (no lane refilling)
        from glasspt.geometry.bvh import BVHBackend

        backend = BVHBackend.from_vertices(tris, lanes=0)
    else:
        backend = make_backend(name, tris)
    t_build = time.perf_counter() - t0
    f = jax.jit(jax.vmap(backend.closest_prim))
    oj, dj = jax.device_put(o), jax.device_put(d)
    t0 = time.perf_counter()
    compiled = f.lower(oj, dj).compile()
    t_compile = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        ids = compiled(oj, dj).block_until_ready()
        best = min(best, time.perf_counter() - t0)
    n = o.shape[0]
    hit = float(np.mean(np.asarray(ids) >= 0))
    print(
        f"{name:7s} rays={n:7d} build={t_build:6.3f}s compile={t_compile:6.3f}s "
        f"run={best:7.4f}s  {n / best / 1e6:8.3f} Mrays/s  hit={hit:.3f}",
        flush=True,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rays", type=int, default=200_000)
    ap.add_argument("--brute-rays", type=int, default=2_000)
    ap.add_argument("--plain-rays", type=int, default=20_000, help="rays for bvh-plain")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--backends", default="embree,bvh,bvh-plain,brute")
    args = ap.parse_args()
    tris = load_bunny()
    print(f"bunny: {tris.shape[0]} triangles; jax {jax.__version__} on {jax.default_backend()}")
    o, d = rays_toward_box(tris, args.rays)
    for name in args.backends.split(","):
        n = {"brute": args.brute_rays, "bvh-plain": args.plain_rays}.get(name, args.rays)
        bench(name, tris, o[:n], d[:n], args.repeats)


if __name__ == "__main__":
    main()
