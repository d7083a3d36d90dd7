"""The global step alone on the photo targets of experiments/fit_photos.py, with the gains or Kt
optionally set to the truth first: which basin each level picks, and how sure it is.

    python experiments/photo_scan_check.py [--scene scene2] [--size 128] [--target-spp 256]
                                           [--roi-target-spp 4096] [--start 0]
                                           [--true-gains] [--true-kt]

The photographs are those of ``fit_photos.py`` with the same settings (rendered and cached by
it, or here). The fit's inputs are prepared as ``glasspt.fit`` prepares them (three views,
``--fit-gain``, the camera's noise model), from the fixed start ``--start`` of
``fit_recovery.STARTS``. ``--true-gains`` sets the gains' start to the photographs' true gains
and ``--true-kt`` Kt's start to the truth, before the scan; the scan holds gains that started
from context pixels, and linearises Kt's profile at its start. Prints each level's progress
line and the point the scan hands to the loop.
"""

from __future__ import annotations

import argparse
import json
import time

import fit_photos as fp
import numpy as np

import glasspt
from glasspt.integrator.render import enable_compilation_cache
from glasspt.inverse import stages
from glasspt.inverse.config import FitConfig

PHOTONS, READ_NOISE = fp.PHOTONS, fp.READ_NOISE


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=sorted(fp.MATERIALS), default="scene2")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--target-spp", type=int, default=256)
    ap.add_argument("--roi-target-spp", type=int, default=4096)
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--true-gains", action="store_true")
    ap.add_argument("--true-kt", action="store_true")
    args = ap.parse_args()
    enable_compilation_cache()
    scene = glasspt.load_scene(fp.ROOT / "scenes" / f"{args.scene}.toml")
    material = fp.MATERIALS[args.scene]
    m = scene.materials
    truth_kt = list(m.Kt[m.index(material)])
    cams, photos = fp.photographs(scene, args.scene, args.size, 3, args.target_spp, args.roi_target_spp,
                                  PHOTONS, READ_NOISE)
    views = [glasspt.View(None, photos[0])] + [glasspt.View(c, p, name=f"view{k}")
                                               for k, (c, p) in enumerate(zip(cams, photos, strict=True)) if k > 0]
    fit = [f"{material}.ior", f"{material}.Kt"]
    ior0, kt0 = fp.STARTS[args.start]
    config = FitConfig()
    t0 = time.perf_counter()

    def progress(line: str) -> None:
        print(f"  [{time.perf_counter() - t0:7.1f} s] {line}", flush=True)

    setup = stages.prepare(scene, views, fit, {fit[0]: ior0, fit[1]: kt0}, None, config, args.size, args.size,
                           None, None, None, progress, fit_gain=True, target_noise=(1.0 / PHOTONS, READ_NOISE**2))
    if args.true_gains:
        setup.theta0[-setup.gain_entries:] = np.tile(fp.GAINS, len(views))
    if args.true_kt:
        setup.theta0[1:4] = truth_kt
    theta, _, paths = stages.global_step(setup, config, progress)
    print(json.dumps({"start": [ior0, kt0], "true_gains": args.true_gains, "true_kt": args.true_kt,
                      "theta": theta.tolist(), "paths": paths, "wall_s": time.perf_counter() - t0}))


if __name__ == "__main__":
    main()
