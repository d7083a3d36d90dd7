"""Fits of targets rendered by Mitsuba 3: glass spheres close to the camera, fitted in glasspt.

    python experiments/fit_mitsuba_targets.py [--size 128] [--spp 4096] [--starts 0,1,2,3,4]
                                              [--cases rough_red,rough_blue,smooth_red,smooth_blue]
                                              [--variant llvm_ad_rgb] [--seed S] [--json PATH]

Each case is the reference suite's room (:mod:`glasspt.reference.suite`: GGX and exact Fresnel,
the models both renderers have) with one glass sphere of radius 0.3 filling about half of the
close-up camera's frame (about 6000 fitted pixels at 128x128, so every loop step draws 512 of
them): rough GGX glass of width 0.1 (``rough_*``) or Mitsuba's smooth ``dielectric`` against
glasspt's smooth limit (``smooth_*``), red (ior 1.5, Kt (0.9, 0.1, 0.1)) or blue (ior 1.25, Kt
(0.5, 0.5, 0.9)). The target is one ``--spp`` Mitsuba render, through
:func:`glasspt.reference.mitsuba_render.render_mitsuba` (the suite's translator; cached under
experiments/.cache). Each is fitted from the recovery study's starts, each given with
``--init`` for ior and Kt, with fit seed ``--seed``. Writes ``--json`` (default
results/fit_mitsuba_targets.json) and prints the README table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from fit_recovery import STARTS

import glasspt
from glasspt.integrator.render import enable_compilation_cache
from glasspt.reference.mitsuba_render import render_mitsuba
from glasspt.reference.suite import CLOSE_UP, ReferenceCase, phong_exponent

ROOT = Path(__file__).resolve().parent.parent
COLOURS = {"red": (1.5, [0.9, 0.1, 0.1]), "blue": (1.25, [0.5, 0.5, 0.9])}
ROUGH_WIDTH = 0.1  # GGX width a of the rough cases


def case_of(name: str) -> tuple[ReferenceCase, bool]:
    """The reference case of ``name`` (``rough_red`` ...) and whether Mitsuba
    renders its glass as the smooth ``dielectric``."""
    kind, colour = name.split("_")
    ior, kt = COLOURS[colour]
    alpha = phong_exponent(ROUGH_WIDTH) if kind == "rough" else 1e8
    glass = {"Kd": 0.0, "Ks": 1.0, "alpha": alpha, "ior": ior, "Kt": kt}
    sphere = {"name": "glass sphere", "type": "sphere", "center": [0.0, 0.65, -0.3], "radius": 0.3,
              "material": "glass"}
    case = ReferenceCase(name, f"{kind} {colour} glass sphere", materials={"glass": glass}, shapes=[sphere],
                         camera=CLOSE_UP, smooth_dielectric=kind == "smooth")
    return case, kind == "smooth"


def target_of(name: str, size: int, spp: int, variant: str) -> np.ndarray:
    cache = ROOT / "experiments" / ".cache" / f"mitsuba_{name}_{size}_{spp}.npy"
    if cache.is_file():
        return np.load(cache)
    case, smooth = case_of(name)
    t0 = time.perf_counter()
    out = render_mitsuba(case.scene(), spp, 1, variant=variant, width=size, height=size, smooth_dielectric=smooth,
                         first_seed=7)
    print(f"{name}: Mitsuba {variant} target, {spp} spp at {size}x{size}, {time.perf_counter() - t0:.0f} s", flush=True)
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.save(cache, out.images[0])
    return out.images[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--spp", type=int, default=4096)
    ap.add_argument("--starts", default="0,1,2,3,4")
    ap.add_argument("--cases", default="rough_red,rough_blue,smooth_red,smooth_blue")
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=ROOT / "results" / "fit_mitsuba_targets.json")
    args = ap.parse_args()
    enable_compilation_cache()
    rows = []
    for name in args.cases.split(","):
        case, _ = case_of(name)
        scene = case.scene()
        target = target_of(name, args.size, args.spp, args.variant)
        ior, kt = COLOURS[name.split("_")[1]]
        truth = np.array([ior, *kt])
        for s in (int(x) for x in args.starts.split(",")):
            ior0, kt0 = STARTS[s]
            t0 = time.perf_counter()
            res = glasspt.fit(scene, target, ["glass.ior", "glass.Kt"], init={"glass.ior": ior0, "glass.Kt": kt0},
                              seed=args.seed, width=args.size, height=args.size,
                              progress=lambda line: print("  " + line, flush=True))
            row = {"case": name, "start": [ior0, kt0], "value": res.value.tolist(), "stderr": res.stderr.tolist(),
                   "error": (res.value - truth).tolist(), "z": ((res.value - truth) / res.stderr).tolist(),
                   "pixels": res.pixels_fitted, "steps": len(res.iterations), "stage_s": res.extra["stage_s"],
                   "wall_s": time.perf_counter() - t0}
            rows.append(row)
            print(json.dumps(row), flush=True)
            if res.averaged_steps:  # the renders the estimate and its errors come from, for later study
                dest = ROOT / "experiments" / ".cache" / f"fit_mitsuba_{name}_start{s}_seed{args.seed}_steps.npz"
                np.savez_compressed(dest, **res.averaged_steps)
    args.json.write_text(json.dumps({**{k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
                                     "rows": rows}, indent=1))
    print("| case | start (ior, Kt) | ior err | max Kt err | max abs z | wall |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        e = np.array(r["error"])
        print(f"| {r['case']} | ({r['start'][0]}, {r['start'][1]}) | {e[0]:+.4f} | {np.max(np.abs(e[1:])):.4f} | "
              f"{np.max(np.abs(r['z'])):.1f} | {r['wall_s']:.0f} s |")


if __name__ == "__main__":
    main()
