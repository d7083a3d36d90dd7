"""One fit of a recovery case, with the wall time on every progress line.

    python experiments/fit_timing.py [--scene scene1] [--start 0] [--set FIELD=VALUE ...]

Runs ``glasspt.fit`` on experiments/fit_recovery.py's target of ``--scene`` (128x128, cached)
from fixed start ``--start``, with ``FitConfig`` fields overridden by ``--set`` (for example
``--set jacobian_fraction=0.125``), and prints each progress line (scan levels, loop steps)
behind the seconds since the fit began, then one JSON line: errors, standard errors, z, the
stages' wall times and the paths traced. Run it alone: the figures are wall times.
"""

from __future__ import annotations

import argparse
import json
import time

from fit_recovery import recovery_case, start_init

import glasspt
from glasspt.integrator.render import enable_compilation_cache


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=("scene1", "scene2"), default="scene1")
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    args = ap.parse_args()
    enable_compilation_cache()
    settings = {k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)}
    roi = 65536 if args.scene == "scene1" else 8192
    scene, mats, truth, target, fit = recovery_case(args.scene, 128, 1024, roi)
    t0 = time.perf_counter()

    def progress(line: str) -> None:
        print(f"[{time.perf_counter() - t0:7.1f} s] {line}", flush=True)

    res = glasspt.fit(scene, target, fit, init=start_init(mats, args.start), width=128, height=128,
                      progress=progress, config=glasspt.FitConfig(**settings))
    err = res.value - truth
    print(json.dumps({"scene": args.scene, "start": args.start, "settings": settings, "error": err.tolist(),
                      "stderr": res.stderr.tolist(), "z": (err / res.stderr).tolist(), "wall_s": res.wall_s,
                      "stage_s": res.extra["stage_s"], "paths": res.paths}))


if __name__ == "__main__":
    main()
