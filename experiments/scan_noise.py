"""Is the global step's margin noise right? Its estimate against the margins' scatter over seeds.

    python experiments/scan_noise.py [--scene scene2] [--candidates 1.156,1.30,1.45,1.50]
                                     [--reference 1.50] [--blocks 8,1] [--spp 64] [--seeds 16]

A scan level (glasspt.inverse.basin) decides when every other basin's candidate lies more than
``scan_z`` times its margin's noise above the best; that noise is estimated from the level's
own two renders (``pair_noise``). This script runs one round of one level, at the recovery
target of experiments/fit_recovery.py with Kt at its true value and the others profiled as in
the fit, for ``--seeds`` fit seeds on the same pixels (the scan's draw of seed 0), and for each
candidate compares:

- the margin over ``--reference`` (its loss minus the reference's), mean and standard deviation
  over the seeds (the true noise of one round's margin);
- the estimated noise of that margin, root mean square over the seeds, and its spread;
- the margin in units of its own estimated noise (the z the level would judge by): mean, least
  and largest.

Calibrated noise gives sd / rms(estimate) near 1. Writes results/scan_noise_SCENE.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from pathlib import Path

import numpy as np
from fit_recovery import recovery_case

from glasspt.integrator.render import enable_compilation_cache
from glasspt.inverse import basin, stages
from glasspt.inverse.config import FitConfig
from glasspt.inverse.pixels import draw
from glasspt.inverse.seeds import Stream, rng_of
from glasspt.inverse.views import View
from glasspt.inverse.weighting import noise_weights

ROOT = Path(__file__).resolve().parent.parent


def one_round(setup, config: FitConfig, k: int, others: list[int], grid: np.ndarray, block: int,
              pos: np.ndarray, valid: np.ndarray, reference: int) -> tuple[np.ndarray, np.ndarray]:
    """(margins, estimated noise) (N,) of one round of a scan level over ``grid``, relative to
    candidate ``reference``."""
    seen = {}

    def record(loss, d_a, d_b, best):
        seen["loss"] = np.asarray(loss)
        seen["noise"] = basin.pair_noise(d_a, d_b, reference)
        return real_margin(loss, d_a, d_b, best)

    real_margin = basin.margin
    basin.margin = record
    try:
        scan = basin.Scan(setup.model, setup.data, setup.coords, setup.renderer.width, config, None, setup.names,
                          setup.renderer.npix)
        scan._level(setup.theta0.copy(), k, others, grid, block, pos, valid, 0)
    finally:
        basin.margin = real_margin
    return seen["loss"] - seen["loss"][reference], seen["noise"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=("scene1", "scene2"), default="scene2")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--candidates", default="1.156,1.30,1.45,1.50")
    ap.add_argument("--reference", type=float, default=1.50)
    ap.add_argument("--blocks", default="8,1")
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--target-spp", type=int, default=1024)
    ap.add_argument("--roi-target-spp", type=int, default=8192)
    ap.add_argument("--weights", default="", help="RENDERS,SPP: weight the residuals by inverse-variance weights "
                    "from that many renders at the truth, as the loop does")
    ap.add_argument("--weights-ior", type=float, default=None, help="the ior the weights are rendered at "
                    "(default: the truth)")
    args = ap.parse_args()
    enable_compilation_cache()
    scene, mats, truth, target, fit = recovery_case(args.scene, args.size, args.target_spp, args.roi_target_spp)
    init = {f"{m}.Kt": [float(v) for v in scene.materials.Kt[scene.materials.index(m)]] for m in mats}
    base = FitConfig(scan_spp=args.spp, scan_max_spp=args.spp)
    setup = stages.prepare(scene, [View(None, target, None)], fit, init, None, base, args.size, args.size,
                           None, None, None, None)
    if args.weights:
        renders, spp = (int(v) for v in args.weights.split(","))
        at = setup.theta0.copy()
        if args.weights_ior is not None:
            at[next(iter(setup.scan_positions))] = args.weights_ior
        setup = dataclasses.replace(setup, data=setup.data.with_weights(
            noise_weights(setup.model, setup.data, at, 0, renders, spp, args.spp)))
    k = next(iter(setup.scan_positions))
    others = [i for i, f in enumerate(setup.coords.fields) if f != "ior"]
    positions = setup.scan_positions[k]
    m = setup.model.pixels
    pos, valid = draw(positions, m, rng_of(0, Stream.SCAN_PIXELS, k) if positions.size > m else None)
    grid = np.array(sorted(float(v) for v in args.candidates.split(",")))
    ref = int(np.argmin(np.abs(grid - args.reference)))
    out = {"scene": args.scene, "size": args.size, "spp": args.spp, "seeds": args.seeds, "pixels": int(valid.sum()),
           "candidates": grid.tolist(), "weights": args.weights, "weights_ior": args.weights_ior,
           "reference": float(grid[ref]), "blocks": {}}
    for block in (int(b) for b in args.blocks.split(",")):
        margins, noises = [], []
        for seed in range(args.seeds):
            mg, nz = one_round(setup, dataclasses.replace(base, seed=1000 + seed), k, others, grid, block, pos,
                               valid, ref)
            margins.append(mg)
            noises.append(nz)
        margins, noises = np.array(margins), np.array(noises)
        sd = margins.std(axis=0, ddof=1)
        rms = np.sqrt((noises**2).mean(axis=0))
        with np.errstate(divide="ignore", invalid="ignore"):
            z = margins / noises
        rows = []
        print(f"blocks of {block} px, {args.spp} spp, {args.seeds} seeds, margins over ior {grid[ref]:.4f}:")
        print("| candidate | margin mean | margin sd | estimated noise (rms) | estimate range | sd / estimate "
              "| z mean (min..max) |")
        print("|---|---|---|---|---|---|---|")
        for j, v in enumerate(grid):
            if j == ref:
                continue
            row = {"candidate": float(v), "margin_mean": float(margins[:, j].mean()), "margin_sd": float(sd[j]),
                   "noise_rms": float(rms[j]), "noise_min": float(noises[:, j].min()),
                   "noise_max": float(noises[:, j].max()), "ratio": float(sd[j] / rms[j]),
                   "z_mean": float(z[:, j].mean()), "z_min": float(z[:, j].min()), "z_max": float(z[:, j].max())}
            rows.append(row)
            print(f"| {v:.4f} | {row['margin_mean']:.4g} | {row['margin_sd']:.4g} | {row['noise_rms']:.4g} | "
                  f"{row['noise_min']:.3g}..{row['noise_max']:.3g} | {row['ratio']:.2f} | "
                  f"{row['z_mean']:.2f} ({row['z_min']:.2f}..{row['z_max']:.2f}) |")
        out["blocks"][str(block)] = {"rows": rows, "margins": margins.tolist(), "noise": noises.tolist()}
        dest = ROOT / "results" / f"scan_noise_{args.scene}{'_weighted' if args.weights else ''}.json"
        tmp = dest.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(out, indent=1))
        os.replace(tmp, dest)


if __name__ == "__main__":
    main()
