"""Seconds of a fit's renders at several lane counts (paths in flight), alternating in one process.

    python experiments/fit_lanes.py [--scene scene2] [--lanes 4096,16384,32768] [--rounds 2]

On the scene's fitted pixels at 128x128 (its first ``max_pixels``, as a fit draws them), at the
scene's own values, after an untimed warm-up of each lane count: a global-step render (residuals
and the Kt tangents at 64 spp, ``PixelModel.residual_jacobian`` for the Kt entries) and a full
loop step (residuals at the loop's spp, Kt tangents and ior's differences at its Jacobian spp).
Prints each lane count's times per round.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from fit_recovery import MATERIALS

import glasspt
from glasspt.integrator.render import enable_compilation_cache
from glasspt.inverse.config import FitConfig
from glasspt.inverse.loop import step_spp
from glasspt.inverse.problem import PixelModel
from glasspt.inverse.stages import prepare
from glasspt.inverse.views import View

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=sorted(MATERIALS), default="scene2")
    ap.add_argument("--lanes", default="4096,16384,32768")
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    enable_compilation_cache()
    scene = glasspt.load_scene(ROOT / "scenes" / f"{args.scene}.toml")
    config = FitConfig()
    blank = np.zeros((128, 128, 3), np.float32)
    names = [f"{m}.{k}" for m in MATERIALS[args.scene] for k in ("ior", "Kt")]
    setup = prepare(scene, [View(None, blank)], names, None, None, config, 128, 128, None, None, None, print)
    base, theta = setup.model, setup.theta0
    ids = setup.data.ids[:base.pixels]
    spp, jac_spp = step_spp(base, config, config.ramp)
    print(f"{ids.size} pixels; loop step: {spp} spp residuals, {jac_spp} spp Jacobian")
    lanes = [int(x) for x in args.lanes.split(",")]
    models = {n: PixelModel(base.renderer, base.params, base.fd_steps, False, base.pixels, lanes=n) for n in lanes}
    target = np.zeros((ids.size, 3), np.float32)
    w = np.ones_like(target)
    select = base.select_table(theta)
    kt = tuple(k for k in range(theta.size) if k not in base.fd_steps)
    for m in models.values():
        m.residual_jacobian(theta, select, ids, target, w, (1, 2, 3), 64, 64, kt)
        m.residual_jacobian(theta, select, ids, target, w, (1, 2, 3), 64, 64)
    times: dict[int, dict[str, list[float]]] = {n: {"scan render": [], "loop step": []} for n in lanes}
    for rnd in range(args.rounds):
        for n, m in models.items():
            t0 = time.perf_counter()
            m.residual_jacobian(theta, select, ids, target, w, (10 + rnd, 20 + rnd, 20 + rnd), 64, 64, kt)
            times[n]["scan render"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            m.residual_jacobian(theta, select, ids, target, w, (30 + rnd, 40 + rnd, 50 + rnd), spp, jac_spp)
            times[n]["loop step"].append(time.perf_counter() - t0)
    for n, t in times.items():
        print(f"{n} lanes: " + "; ".join(f"{k} {', '.join(f'{v:.2f}' for v in vs)} s" for k, vs in t.items()))


if __name__ == "__main__":
    main()
