"""How often the global step lands in the true basin, against the samples it spends.

    python experiments/basin_probability.py [--scene scene1|scene2] [--size 128]
                                            [--budgets 64,128,256,512] [--starts 0,1,2,3,4]
                                            [--seeds 1] [--roi-target-spp N]

For each of the five fixed starts of experiments/fit_recovery.py (ior and Kt given with
``--init``), each fit seed (``--seeds`` of them per start: seed = 10 * start + i, so every run's
noise is its own) and each budget B of ``--budgets``, runs the fit's inputs and global step
only (``glasspt.inverse.stages``) with ``scan_max_spp = B`` (and ``scan_spp = min(32, B)``),
against the target of experiments/fit_recovery.py (cached); a render's spp is rounded up to the
fit's chunk (64 spp at scene1's 285 pixels), so smaller budgets are the same as 64. A run lands in the true basin when
the loop would start within its first capped step of the truth (|ior - truth| <= max_step x
0.05 = 0.05), a strict test: the loop's later steps reach further. Reports, per budget, how
many runs landed within 0.05 and within 0.1, the largest error, and the samples the global
step spent per fitted pixel (its paths, a Jacobian render counted as one, over the fitted
pixels: mean and range). Writes
results/basin_probability_SCENE.json after every run (atomically; runs already there for the
same scene, size and target are kept, so a rerun with other starts or budgets adds to them)
and prints the README table (``--starts ''`` prints it from the JSON alone).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np
from fit_recovery import recovery_case, start_init

from glasspt.integrator.render import enable_compilation_cache
from glasspt.inverse import stages
from glasspt.inverse.config import FitConfig
from glasspt.inverse.coords import STEP_SCALE
from glasspt.inverse.views import View

ROOT = Path(__file__).resolve().parent.parent


def write_atomic(dest: Path, data: dict) -> None:
    tmp = dest.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, dest)


def table(runs: list[dict]) -> list[str]:
    lines = ["| scan_max_spp | runs | within the loop's first step (0.05) | within 0.1 | largest error "
             "| spp spent per fitted pixel (mean, range) | wall (mean) |", "|---|---|---|---|---|---|---|"]
    for b in sorted({r["budget"] for r in runs}):
        sel = [r for r in runs if r["budget"] == b]
        spent = np.array([r["spp_spent"] for r in sel])
        hit = sum(r["landed"] for r in sel)
        near = sum(all(abs(e) <= 0.1 for e in r["error"]) for r in sel)
        worst = max((max(r["error"], key=abs) for r in sel), key=abs)
        lines.append(f"| {b} | {len(sel)} | {hit} of {len(sel)} | {near} of {len(sel)} | {worst:+.3f} | "
                     f"{spent.mean():.0f} ({spent.min():.0f} to {spent.max():.0f}) | "
                     f"{np.mean([r['wall_s'] for r in sel]):.0f} s |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=("scene1", "scene2"), default="scene1")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--budgets", default="64,128,256,512")
    ap.add_argument("--starts", default="0,1,2,3,4")
    ap.add_argument("--seeds", type=int, default=1, help="fit seeds per start")
    ap.add_argument("--target-spp", type=int, default=1024)
    ap.add_argument("--roi-target-spp", type=int, default=65536)
    args = ap.parse_args()
    enable_compilation_cache()

    scene, mats, truth, target, fit = recovery_case(args.scene, args.size, args.target_spp, args.roi_target_spp)
    reach = FitConfig().max_step * STEP_SCALE["ior"]
    dest = ROOT / "results" / f"basin_probability_{args.scene}.json"
    key = {"scene": args.scene, "size": args.size, "target_spp": args.target_spp,
           "roi_target_spp": args.roi_target_spp}
    old = json.loads(dest.read_text()) if dest.is_file() else {}
    runs = old.get("runs", []) if all(old.get(k) == v for k, v in key.items()) else []
    budgets = [int(b) for b in args.budgets.split(",")]
    for s in (int(x) for x in args.starts.split(",") if x):
        init = start_init(mats, s)
        for i in range(args.seeds):
            seed = 10 * s + i
            base = FitConfig(seed=seed)
            t0 = time.perf_counter()
            setup = stages.prepare(scene, [View(None, target, None)], fit, init, None, base, args.size, args.size,
                                   None, None, None, None)
            inputs_s = time.perf_counter() - t0
            for b in budgets:
                config = dataclasses.replace(base, scan_max_spp=b, scan_spp=min(base.scan_spp, b))
                t1 = time.perf_counter()
                theta, levels, paths = stages.global_step(setup, config, None)
                ior_found = [float(theta[k]) for k in setup.scan_positions]
                ior_truth = [float(truth[k]) for k in setup.scan_positions]
                run = {"start": s, "seed": seed, "budget": b, "ior": ior_found,
                       "error": [f - t for f, t in zip(ior_found, ior_truth, strict=True)],
                       "landed": bool(all(abs(f - t) <= reach for f, t in zip(ior_found, ior_truth, strict=True))),
                       "spp_spent": paths / setup.data.count, "levels": {n: [(lv["block"], lv["spp"], lv["best"],
                                                                               lv["margin_z"]) for lv in lvs]
                                                                        for n, lvs in levels.items()},
                       "inputs_s": inputs_s, "wall_s": time.perf_counter() - t1}
                runs = [r for r in runs if (r["start"], r["seed"], r["budget"]) != (s, seed, b)] + [run]
                print(json.dumps(run), flush=True)
                write_atomic(dest, {**key, "truth": truth.tolist(), "reach": reach, "runs": runs})
    print("\n".join(table(runs)))


if __name__ == "__main__":
    main()
