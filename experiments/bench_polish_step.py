"""Cost of one polish evaluation (residuals, Jacobian and gains) on scene1's fitted pixels, at
the previous default (2048-spp residuals and Jacobians) and the current one (8192-spp residuals,
1024-spp Jacobians), in one process after a warm-up of each.

    python experiments/bench_polish_step.py [--size 128] [--repeats 2]

Prints seconds per evaluation (best of ``--repeats``) and the ratio to the first configuration,
and writes docs/img/bench_polish_step.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from glasspt.inverse import IOR_FD_STEP

from scene1_problem import TRUTH, scene1_problems

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = [(2048, 2048), (8192, 1024)]  # (residual spp, Jacobian spp)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    problems = scene1_problems(args.size, {0: IOR_FD_STEP})
    theta = jnp.asarray(TRUTH, jnp.float32)
    rows = []
    for spp, jac_spp in CONFIGS:
        prob = problems(spp, jacobian_spp=jac_spp)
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
    out = {"size": args.size, "pixels": int(prob.pixel_ids.size), "repeats": args.repeats, "rows": rows}
    (ROOT / "docs" / "img" / "bench_polish_step.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
