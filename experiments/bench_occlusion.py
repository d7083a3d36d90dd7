"""The JAX BVH's occlusion query against its closest-hit test, on the same rays of the bunny.

    python experiments/bench_occlusion.py [--rays 131072] [--repeats 5]

``BVHBackend.occluded(o, d, tfar)`` skips boxes beyond ``tfar`` and stops at the first hit it
finds; the closest-hit test ``traverse(o, d)[0] < tfar`` it replaces does neither. Rays start
in a box three times the bunny's (of bunny_room) and aim at uniform points in its central half,
with ``tfar`` +inf, twice and half the distance to that point. Prints, per ``tfar``, the share
of rays whose answers agree (must be 1), the share occluded and each query's best time of
``--repeats`` (alternated), and their ratio.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import glasspt
from glasspt.integrator.render import Renderer

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rays", type=int, default=1 << 17)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    be = Renderer(glasspt.load_scene(ROOT / "scenes" / "bunny_room.toml"), width=8, height=8,
                  backend="bvh").mesh_backend
    v = np.asarray(be.arrays["v0"])
    centre, ext = (v.min(0) + v.max(0)) / 2, v.max(0) - v.min(0)
    rng = np.random.default_rng(0)
    o = (centre + rng.uniform(-1.5, 1.5, (args.rays, 3)) * ext).astype(np.float32)
    to = (centre + rng.uniform(-0.5, 0.5, (args.rays, 3)) * ext).astype(np.float32) - o
    dist = np.linalg.norm(to, axis=1)
    o, d = jnp.asarray(o), jnp.asarray(to / dist[:, None])
    closest = jax.jit(jax.vmap(lambda a, b, t: be.traverse(a, b)[0] < t))
    occluded = jax.jit(jax.vmap(be.occluded))
    print(f"{be.num_triangles} triangles, {args.rays} rays")
    for name, tfar in (("+inf", np.full(args.rays, np.inf)), ("2x", 2 * dist), ("0.5x", 0.5 * dist)):
        tfar = jnp.asarray(tfar, jnp.float32)
        a, b = np.asarray(closest(o, d, tfar)), np.asarray(occluded(o, d, tfar))
        best = {"closest": np.inf, "occluded": np.inf}
        for _ in range(args.repeats):
            for k, f in (("closest", closest), ("occluded", occluded)):
                t0 = time.perf_counter()
                jax.block_until_ready(f(o, d, tfar))
                best[k] = min(best[k], time.perf_counter() - t0)
        print(f"tfar {name} the distance: agree {np.mean(a == b):.6f}, occluded {a.mean():.3f}; closest-hit test "
              f"{best['closest'] * 1e3:.0f} ms, occlusion query {best['occluded'] * 1e3:.0f} ms "
              f"({best['closest'] / best['occluded']:.2f}x)")


if __name__ == "__main__":
    main()
