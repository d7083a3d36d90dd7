"""Fixed-length loop against lane refill, same scenes, same process, same paths.

    python experiments/bench_loops.py [--size 256] [--spp 8] [--scenes room,scene1,bunny_room,scene2]

For each scene: samples/s after compilation of the fixed ``max_depth + 1`` loop (the
differentiable one) and of lane refill (what ``glasspt render`` uses), best of 2 renders each,
and their ratio. Writes results/bench_loops.json.
"""

from __future__ import annotations

import os

os.environ.setdefault("GLASSPT_JAX_CACHE", "off")  # report real compile times

import argparse
import json
from pathlib import Path

import glasspt
from glasspt.integrator.render import Renderer

ROOT = Path(__file__).resolve().parent.parent


def best_rate(r: Renderer, spp: int) -> tuple[float, float]:
    _, first = r.render(spp, 0)
    rates = [r.render(spp, k + 1)[1].samples_per_s for k in range(2)]
    return max(rates), first.compile_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--spp", type=int, default=8)
    ap.add_argument("--scenes", default="room,scene1,bunny_room,scene2")
    args = ap.parse_args()
    rows = []
    for name in args.scenes.split(","):
        scene = glasspt.load_scene(ROOT / "scenes" / f"{name}.toml")
        fixed = Renderer(scene, width=args.size, height=args.size, lanes=0)
        refill = Renderer(scene, width=args.size, height=args.size)
        f_rate, f_compile = best_rate(fixed, args.spp)
        r_rate, r_compile = best_rate(refill, args.spp)
        row = {"scene": name, "size": args.size, "spp": args.spp, "max_depth": fixed.cfg.max_depth,
               "backend": fixed.backend_name, "fixed_samples_per_s": round(f_rate),
               "fixed_compile_s": round(f_compile, 1), "refill_samples_per_s": round(r_rate),
               "refill_compile_s": round(r_compile, 1), "speedup": round(r_rate / f_rate, 2)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    out = ROOT / "results" / "bench_loops.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
