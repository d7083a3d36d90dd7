"""Coverage of the fit's standard errors: do they cover the truth at their nominal rate?

    python experiments/fit_coverage.py [--scene scene1|scene2] [--size 128] [--targets 10]
                                       [--target-spp 64] [--roi-target-spp 16384]

``--targets`` targets are rendered with independent seeds at ``--target-spp``, their pixels that
see the material at ``--roi-target-spp`` (as in experiments/fit_recovery.py, cached); each is
fitted from the start (ior 1.55, Kt 0.57) with the fit's seed changed too, so target noise and
fit noise are both fresh. For each entry: the mean of z^2 = (error / s.e.)^2 (1 for calibrated
errors; with n fits its standard deviation is about sqrt(2 / n)), the fractions within 1 and 2
s.e. (nominal 68.3% and 95.4%), the mean error with its standard error, and the same z^2 for
the spread of the averaged iterates (render noise only; the target's is common to them).
Writes results/fit_coverage_SCENE.json and prints the README table; each fit's averaged renders
(what its errors are computed from) go to experiments/.cache/fit_coverage_SCENE_steps.npz.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from fit_recovery import MATERIALS, make_target, truth_of

import glasspt
from glasspt.integrator.render import enable_compilation_cache

ROOT = Path(__file__).resolve().parent.parent
STEPS_CACHE = ROOT / "experiments" / ".cache"  # each fit's averaged renders, to study error models without refitting


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=("scene1", "scene2"), default="scene1")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--target-spp", type=int, default=64)
    ap.add_argument("--roi-target-spp", type=int, default=16384)
    ap.add_argument("--targets", type=int, default=10)
    args = ap.parse_args()
    enable_compilation_cache()

    scene = glasspt.load_scene(ROOT / "scenes" / f"{args.scene}.toml")
    mats = MATERIALS[args.scene]
    truth = truth_of(scene, mats)
    fit = [f"{m}.{f}" for m in mats for f in ("ior", "Kt")]
    rows, steps = [], {}
    STEPS_CACHE.mkdir(parents=True, exist_ok=True)
    for i in range(args.targets):
        t0 = time.perf_counter()
        target = make_target(scene, mats, args.size, args.target_spp, args.roi_target_spp, seed=50_000 + i)
        res = glasspt.fit(scene, target, fit, init={f"{m}.ior": 1.55 for m in mats} | {f"{m}.Kt": 0.57 for m in mats},
                          seed=100 + i, width=args.size, height=args.size)
        rows.append({"value": res.value.tolist(), "stderr": res.stderr.tolist(),
                     "stderr_iterates": res.extra["stderr_iterates"], "error": (res.value - truth).tolist(),
                     "error_targets_mean": (np.asarray(res.extra["targets_mean"]) - truth).tolist(),
                     "wall_s": time.perf_counter() - t0})
        print(json.dumps(rows[-1]), flush=True)
        steps[f"target{i}"] = res.averaged_steps
    np.savez_compressed(STEPS_CACHE / f"fit_coverage_{args.scene}_steps.npz",
                        **{f"{t}_{k}": v for t, d in steps.items() for k, v in d.items()})
    err = np.array([r["error"] for r in rows])
    se = np.array([r["stderr"] for r in rows])
    se_it = np.array([r["stderr_iterates"] for r in rows])
    z = err / se
    summary = {"names": res.names, "mean_z2": np.mean(z**2, axis=0).tolist(),
               "within_1": np.mean(np.abs(z) <= 1, axis=0).tolist(),
               "within_2": np.mean(np.abs(z) <= 2, axis=0).tolist(),
               "mean_error": err.mean(axis=0).tolist(),
               "mean_error_se": (err.std(axis=0, ddof=1) / np.sqrt(len(rows))).tolist(),
               "mean_z2_iterates": np.mean((err / se_it) ** 2, axis=0).tolist(),
               "mean_z2_targets_mean": np.mean((np.array([r["error_targets_mean"] for r in rows]) / se) ** 2,
                                               axis=0).tolist()}
    out = {**vars(args), "truth": truth.tolist(), "rows": rows, "summary": summary}
    dest = ROOT / "results" / f"fit_coverage_{args.scene}.json"
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(out, indent=1))
    print("| entry | mean z^2 | within 1 s.e. | within 2 s.e. | mean error | mean z^2 (iterates' spread) "
          "| mean z^2 (mean of targets) |")
    print("|---|---|---|---|---|---|---|")
    for k, n in enumerate(res.names):
        print(f"| {n} | {summary['mean_z2'][k]:.2f} | {summary['within_1'][k]:.0%} | {summary['within_2'][k]:.0%} | "
              f"{summary['mean_error'][k]:+.4f} ± {summary['mean_error_se'][k]:.4f} | "
              f"{summary['mean_z2_iterates'][k]:.2f} | {summary['mean_z2_targets_mean'][k]:.2f} |")


if __name__ == "__main__":
    main()
