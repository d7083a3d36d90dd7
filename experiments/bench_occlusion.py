"""The JAX BVH's occlusion query against its closest-hit test, on the same rays at the bunny.

    python experiments/bench_occlusion.py [--rays 131072] [--repeats 5]

``BVHBackend.occluded(o, d, tfar)`` skips boxes beyond ``tfar`` and stops at the first hit it
finds; the closest-hit test ``closest_t(o, d)[0] < tfar`` it replaces does neither. The rays
are those of experiments/bench_mesh_backends.py (``rays_toward_box``), with ``tfar`` +inf, 1.5x
and 0.5x each ray's closest hit (+inf on a miss). Prints, per ``tfar``, the share of rays whose
answers agree (must be 1), the share occluded, each query's best time of ``--repeats``
(alternated) and their ratio.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from bench_mesh_backends import load_bunny

from glasspt.geometry import make_backend
from glasspt.geometry.rays import rays_toward_box


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rays", type=int, default=1 << 17)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    tris = load_bunny()
    be = make_backend("bvh", tris)
    o, d = (jnp.asarray(x) for x in rays_toward_box(tris, args.rays, seed=0))
    t_hit = np.asarray(jax.jit(jax.vmap(be.closest_t))(o, d)[0])
    closest = jax.jit(jax.vmap(lambda a, b, t: be.closest_t(a, b)[0] < t))
    occluded = jax.jit(jax.vmap(be.occluded))
    print(f"{be.num_triangles} triangles, {args.rays} rays, {np.mean(np.isfinite(t_hit)):.3f} hit")
    for name, tfar in (("+inf", np.full(args.rays, np.inf)), ("1.5x the hit", 1.5 * t_hit),
                       ("0.5x the hit", 0.5 * t_hit)):
        tfar = jnp.asarray(tfar, jnp.float32)
        a, b = np.asarray(closest(o, d, tfar)), np.asarray(occluded(o, d, tfar))
        best = {"closest": np.inf, "occluded": np.inf}
        for _ in range(args.repeats):
            for k, f in (("closest", closest), ("occluded", occluded)):
                t0 = time.perf_counter()
                jax.block_until_ready(f(o, d, tfar))
                best[k] = min(best[k], time.perf_counter() - t0)
        print(f"tfar {name}: agree {np.mean(a == b):.6f}, occluded {a.mean():.3f}; closest-hit test "
              f"{best['closest'] * 1e3:.0f} ms, occlusion query {best['occluded'] * 1e3:.0f} ms "
              f"({best['closest'] / best['occluded']:.2f}x)")


if __name__ == "__main__":
    main()
