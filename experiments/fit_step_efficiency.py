"""Statistical efficiency of one fit step under the fit's two path integrators, side by side.

    python experiments/fit_step_efficiency.py [--scene scene1] [--size 128] [--seeds 8]

A fit step renders residuals and their Jacobian (forward mode for Kt, two seeds' forward
differences for ior) and takes a Gauss-Newton step. At the scene's own values, with a target
from an independent high-spp render, the step's scatter over seeds is what each step adds to
the fit's error. Per integrator, the steps of ``--seeds`` seeds are taken in alternating order
(fixed, refill, fixed, refill, ...) after an untimed warm-up of each:

- ``fixed``: the fixed-length loop without Russian roulette (every path traced to max_depth);
- ``refill``: lane refill with the lobe-choice table's albedo roulette from vertex 3.

Printed per integrator: seconds per step (median and range), each entry's step standard
deviation, and the efficiency ratio refill / fixed = (var_fixed x t_fixed) / (var_refill x
t_refill) per entry (above 1: refill gives the same precision in less time). Writes
results/fit_step_efficiency_SCENE.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import glasspt  # noqa: E402
from glasspt.integrator.render import enable_compilation_cache  # noqa: E402
from glasspt.inverse.config import FitConfig  # noqa: E402
from glasspt.inverse.loop import step_spp  # noqa: E402
from glasspt.inverse.problem import PixelModel  # noqa: E402
from glasspt.inverse.stages import prepare  # noqa: E402
from glasspt.inverse.views import View  # noqa: E402

MATERIALS = {"scene1": ["glass_red"], "scene2": ["glass_pink"], "scene3": ["glass_pink", "glass_clear"]}


def gn_step(model: PixelModel, theta, ids, target, w, seeds, spp, jac_spp) -> tuple[np.ndarray, float]:
    t0 = time.perf_counter()
    r, jac, cross, _ = model.residual_jacobian(theta, model.select_table(theta), ids, target, w, seeds, spp, jac_spp)
    dt = time.perf_counter() - t0
    a = jac.T @ jac
    for k in model.fd_steps:
        a[k, k] = max(cross[k], 1e-30)
    return -np.linalg.solve(a, jac.T @ r), dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=sorted(MATERIALS), default="scene1")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--target-spp", type=int, default=2048)
    args = ap.parse_args()
    enable_compilation_cache()
    scene = glasspt.load_scene(ROOT / "scenes" / f"{args.scene}.toml")
    fit = [f"{m}.{f}" for m in MATERIALS[args.scene] for f in ("ior", "Kt")]
    config = FitConfig()
    blank = np.zeros((args.size, args.size, 3), np.float32)
    setup = prepare(scene, [View(None, blank)], fit, None, None, config, args.size, args.size, None, None, None,
                    print)
    base = setup.model
    ids = setup.data.ids[:base.pixels]
    theta = setup.theta0
    models = {name: PixelModel(base.renderer, base.params, base.fd_steps, False, base.pixels, refill=refill)
              for name, refill in (("fixed", False), ("refill", True))}
    target = models["refill"].image(theta, base.select_table(theta), ids, 999_999, args.target_spp)
    w = np.ones_like(target)
    spp, jac_spp = step_spp(base, config, config.ramp)
    print(f"{ids.size} pixels, {spp} spp residuals, {jac_spp} spp Jacobian")
    steps = {k: [] for k in models}
    times = {k: [] for k in models}
    for m in models.values():
        gn_step(m, theta, ids, target, w, (1, 2, 3), spp, jac_spp)  # compile
    for s in range(args.seeds):
        for name, m in models.items():
            d, dt = gn_step(m, theta, ids, target, w, (10 + 3 * s, 11 + 3 * s, 12 + 3 * s), spp, jac_spp)
            steps[name].append(d)
            times[name].append(dt)
            print(f"seed {s} {name}: {dt:.2f} s  step {np.array2string(d, precision=5)}", flush=True)
    out = {"scene": args.scene, "size": args.size, "pixels": int(ids.size), "spp": spp, "jac_spp": jac_spp,
           "names": setup.names, "variants": {}}
    for name in models:
        sd = np.std(np.array(steps[name]), axis=0, ddof=1)
        t = statistics.median(times[name])
        out["variants"][name] = {"s_median": t, "s_range": [min(times[name]), max(times[name])],
                                 "step_sd": sd.tolist()}
        print(f"{name}: {t:.2f} s per step ({min(times[name]):.2f}-{max(times[name]):.2f}), step sd "
              + "  ".join(f"{n} {v:.2e}" for n, v in zip(setup.names, sd, strict=True)))
    f, r = out["variants"]["fixed"], out["variants"]["refill"]
    ratio = (np.square(f["step_sd"]) * f["s_median"]) / (np.square(r["step_sd"]) * r["s_median"])
    out["efficiency_refill_over_fixed"] = ratio.tolist()
    print("efficiency refill / fixed: " + "  ".join(f"{n} {v:.2f}" for n, v in zip(setup.names, ratio, strict=True)))
    dest = ROOT / "results" / f"fit_step_efficiency_{args.scene}.json"
    dest.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
