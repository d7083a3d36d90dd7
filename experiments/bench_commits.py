"""Samples/s of the renderer at two or more commits, in alternating processes.

    python experiments/bench_commits.py REV [REV ...] [--scenes scene1,scene2] [--size 256]
                                        [--spp 16] [--rounds 3] [--renders 2]

Each revision is checked out into a temporary git worktree. Each round runs one fresh process
per revision in turn (REV1, REV2, ..., then the next round), which loads the scene from this
checkout's ``scenes/``, renders once to compile (the persistent compilation cache on) and then
``--renders`` times, and reports the best. Alternating the processes spreads the shared
machine's drift over all the revisions; compare them round by round.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = """
import sys, time
sys.path.insert(0, sys.argv[1])
import glasspt
from glasspt.integrator.render import Renderer, enable_compilation_cache
enable_compilation_cache()
scene, size, spp, renders = sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
r = Renderer(glasspt.load_scene(scene), width=size, height=size)
r.render(spp, seed=0)
best = float("inf")
for k in range(renders):
    t0 = time.perf_counter()
    r.render(spp, seed=1 + k)
    best = min(best, time.perf_counter() - t0)
print(size * size * spp / best)
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("revs", nargs="+")
    ap.add_argument("--scenes", default="scene1,scene2")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--renders", type=int, default=2)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        trees = {}
        for rev in args.revs:
            tree = Path(tmp) / rev.replace("/", "_")
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), rev], check=True,
                           capture_output=True)
            trees[rev] = tree
        try:
            for name in args.scenes.split(","):
                scene = str(ROOT / "scenes" / f"{name}.toml")
                rates = {rev: [] for rev in args.revs}
                for k in range(args.rounds):
                    for rev, tree in trees.items():
                        out = subprocess.run([sys.executable, "-c", CHILD, str(tree), scene, str(args.size),
                                              str(args.spp), str(args.renders)], check=True, capture_output=True,
                                             text=True)
                        rates[rev].append(float(out.stdout.split()[-1]))
                        print(f"{name} round {k + 1}: {rev} {rates[rev][-1]:,.0f} samples/s", flush=True)
                base = rates[args.revs[0]]
                for rev in args.revs:
                    ratios = " / ".join(f"{a / b:.2f}" for a, b in zip(rates[rev], base, strict=True))
                    print(f"| {name} | {rev} | {' / '.join(f'{x:,.0f}' for x in rates[rev])} | {ratios} |")
        finally:
            for tree in trees.values():
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)],
                               capture_output=True)


if __name__ == "__main__":
    main()
