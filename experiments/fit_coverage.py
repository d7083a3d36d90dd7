"""Coverage of the fit's standard errors: do they cover the truth at their nominal rate?

    python experiments/fit_coverage.py [--size 128] [--spp 32] [--polish-spp 8192]
                                       [--target-spp 64] [--roi-target-spp 16384] [--targets 10]

Scene1's red sphere (ior 1.25, Kt (0.9, 0.1, 0.1)). ``--targets`` targets are rendered with
independent seeds at ``--target-spp``, their pixels that see the sphere at ``--roi-target-spp``
(as in experiments/fit_recovery.py, cached; 0: none); each is fitted (ior scanned, Kt from 0.5) with the
solve's seed changed too, so target noise and fit noise are both fresh. For each entry: the
fraction of fits whose error is within 1 and 2 reported standard errors (nominal 68.3% and
95.4%), and the mean of z^2 = (error / s.e.)^2 (1 for calibrated errors; with n fits its
standard deviation is about sqrt(2 / n)). The same for the errors from one Jacobian's J^T J
instead of the cross products of the polish steps' independent Jacobians (the reported ones,
see glasspt/inverse/solver.py), and for the spread of the polish's proposals over their seeds,
which holds render noise only. Writes docs/img/fit_coverage.json and prints the README table,
and the mean error with its standard error.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import glasspt
from glasspt.integrator.render import Renderer

from fit_recovery import make_target

ROOT = Path(__file__).resolve().parent.parent
TRUTH = np.array([1.25, 0.9, 0.1, 0.1])
NAMES = ["ior", "Kt[0]", "Kt[1]", "Kt[2]"]
KEYS = {"stderr": "reported", "stderr_one_jacobian": "one Jacobian",
        "stderr_polish_seeds": "polish seeds (render noise only)"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--spp", type=int, default=32)
    ap.add_argument("--polish-spp", type=int, default=8192)
    ap.add_argument("--target-spp", type=int, default=64)
    ap.add_argument("--roi-target-spp", type=int, default=16384,
                    help="spp of the target's pixels that see the sphere (0: --target-spp everywhere)")
    ap.add_argument("--targets", type=int, default=10)
    args = ap.parse_args()

    scene = glasspt.load_scene(ROOT / "scenes" / "scene1.toml")
    renderer = Renderer(scene, width=args.size, height=args.size)
    rows = []
    for i in range(args.targets):
        t0 = time.perf_counter()
        if args.roi_target_spp:
            target = make_target(scene, "glass_red", args.size, args.target_spp, args.roi_target_spp, seed=50_000 + i)
        else:
            target, _ = renderer.render(args.target_spp, seed=50_000 + i)
        res = glasspt.fit(scene, target, ["glass_red.ior", "glass_red.Kt"], init={"glass_red.Kt": 0.5},
                          spp=args.spp, polish_spp=args.polish_spp, seed=100 * i,
                          width=args.size, height=args.size)
        row = {"target_seed": 50_000 + i, "value": res.value.tolist(), "stderr": res.stderr.tolist(),
               "stderr_one_jacobian": res.extra["stderr_one_jacobian"],
               "stderr_polish_seeds": res.extra["stderr_polish_seeds"],
               "error": (res.value - TRUTH).tolist(), "pixels": res.pixels_fitted,
               "wall_s": time.perf_counter() - t0}
        rows.append(row)
        print(json.dumps(row), flush=True)
    err = np.array([r["error"] for r in rows])
    summary = {}
    for key in KEYS:
        z = err / np.array([r[key] for r in rows])
        summary[key] = {"within_1": np.mean(np.abs(z) <= 1, axis=0).tolist(),
                        "within_2": np.mean(np.abs(z) <= 2, axis=0).tolist(),
                        "mean_z2": np.mean(z**2, axis=0).tolist()}
    out = {**vars(args), "truth": TRUTH.tolist(), "rows": rows, "summary": summary,
           "rms_error": np.sqrt(np.mean(err**2, axis=0)).tolist(),
           "mean_error": err.mean(axis=0).tolist(),
           "mean_error_stderr": (err.std(axis=0, ddof=1) / np.sqrt(len(rows))).tolist(),
           "mean_stderr": np.mean([r["stderr"] for r in rows], axis=0).tolist()}
    (ROOT / "docs" / "img").mkdir(parents=True, exist_ok=True)
    (ROOT / "docs" / "img" / "fit_coverage.json").write_text(json.dumps(out, indent=1))
    print("| errors from | entry | rms error | mean s.e. | within 1 s.e. (68%) | within 2 s.e. (95%) | mean z^2 (1) |")
    print("|---|---|---|---|---|---|---|")
    for key, label in KEYS.items():
        s = summary[key]
        mean_se = np.mean([r[key] for r in rows], axis=0)
        for k, name in enumerate(NAMES):
            print(f"| {label} | {name} | {out['rms_error'][k]:.4f} | {mean_se[k]:.4f} | "
                  f"{s['within_1'][k]:.0%} | {s['within_2'][k]:.0%} | {s['mean_z2'][k]:.2f} |")
    print("mean error (± its standard error over the fits): " + ", ".join(
        f"{name} {m:+.4f} ± {e:.4f}" for name, m, e in
        zip(NAMES, err.mean(axis=0), err.std(axis=0, ddof=1) / np.sqrt(len(rows)))))


if __name__ == "__main__":
    main()
