"""Cost of one polish evaluation (residuals, Jacobian and gains) on scene1's fitted pixels, at
the previous default (2048-spp residuals and Jacobians) and the current one (8192-spp residuals,
1024-spp Jacobians), in one process after a warm-up of each.

    python experiments/bench_polish_step.py [--size 128] [--repeats 2]

Prints seconds per evaluation (best of ``--repeats``) and the ratio to the first configuration,
and writes docs/img/bench_polish_step.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import glasspt
from glasspt.integrator.render import Renderer
from glasspt.inverse import IOR_FD_STEP, fitted_pixels
from glasspt.inverse.bounds import bounds_for
from glasspt.inverse.inputs import Target
from glasspt.inverse.problem import FIT_CHUNK_PATHS, CompiledResiduals, FitProblem, chunk_for
from glasspt.params import parse_params, set_vector

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = [(2048, 2048), (8192, 1024)]  # (residual spp, Jacobian spp)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    scene = glasspt.load_scene(ROOT / "scenes" / "scene1.toml")
    depth = scene.settings.max_depth
    r = Renderer(scene, width=args.size, height=args.size, max_depth=depth, rr_depth=depth + 1)
    params = parse_params(["glass_red.ior", "glass_red.Kt"], scene.materials)
    ids = fitted_pixels(r, params)
    theta = jnp.asarray([1.25, 0.9, 0.1, 0.1], jnp.float32)
    sel = jax.lax.stop_gradient(set_vector(r.materials, params, theta))
    fd = {0: IOR_FD_STEP}
    compiled = CompiledResiduals(r, params, fd, False, chunk_for(32, ids.size, FIT_CHUNK_PATHS))
    base = FitProblem(r, params, bounds_for(["ior", "Kt", "Kt", "Kt"], {}),
                      Target("<zeros>", np.zeros((args.size, args.size, 3), np.float32)),
                      np.ones((args.size, args.size), np.float32), 32, 0, sel, ids, fd, None, compiled)
    rows = []
    for spp, jac_spp in CONFIGS:
        prob = dataclasses.replace(base, spp=spp, jacobian_spp=jac_spp)
        jax.block_until_ready(prob.residual_jacobian_gain(theta, 1, (1, 2, 3, 0)))
        best = float("inf")
        for i in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(prob.residual_jacobian_gain(theta, 10 + i, (1, 2, 3, 0), seed=20 + i))
            best = min(best, time.perf_counter() - t0)
        rows.append({"residual_spp": spp, "jacobian_spp": jac_spp, "seconds": best})
    for row in rows:
        row["ratio"] = row["seconds"] / rows[0]["seconds"]
        print(f"residuals {row['residual_spp']:5d} spp, Jacobian {row['jacobian_spp']:5d} spp: "
              f"{row['seconds']:.1f} s ({row['ratio']:.2f}x)")
    out = {"size": args.size, "pixels": int(ids.size), "repeats": args.repeats, "rows": rows}
    (ROOT / "docs" / "img" / "bench_polish_step.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
