"""Where a render's time goes, from XLA's own profiler: each compiled op's time, by stage.

    PYTHONPATH=. python experiments/profile_render.py [--scene scenes/scene1.toml] [--size 128]
                                                      [--spp 16] [--top N]
                                                      [--json results/speed/xla_profile_scene1.json]

Renders the scene by lane refill (the renderer's default), once to compile and once under
``jax.profiler``, and reads the trace: the time of every op (XLA's fusions and the rest) that
ran. The compiled module's ops carry the name stack of the JAX code they came from, and
:func:`glasspt.integrator.path.bounce` and :func:`glasspt.integrator.refill.render_paths` name
their stages with ``jax.named_scope``: ``intersect`` (the path ray's closest hit), ``emission``
(emission found by that ray, its MIS weight), ``light_sample``, ``shadow_ray``, ``bsdf_eval``
(f and pdf of the light direction), ``bsdf_sample`` and ``refill`` (ending paths, starting new
ones: their keys and camera rays, the pixel sums). Everything else in the loop (material
lookup, lobe weights, Beer's law, roulette, the path's bookkeeping) is ``other``. A fusion that
holds ops of several stages is split among them by their op counts, so shares are approximate
where XLA fused stages together (it does, across a bounce).

The persistent compilation cache is left off: an executable compiled before the stages were
named would carry no names.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

os.environ["GLASSPT_JAX_CACHE"] = "off"
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

import glasspt  # noqa: E402
from glasspt.integrator.render import Renderer  # noqa: E402

STAGES = ("intersect", "emission", "light_sample", "shadow_ray", "bsdf_eval", "bsdf_sample", "refill")


def stage_of(op_name: str) -> str:
    """The named stage an op belongs to (``other`` for none)."""
    for s in STAGES:
        if f"/{s}/" in op_name or f"({s})" in op_name or op_name.endswith("/" + s):
            return s
    return "other"


def op_stages(hlo_text: str) -> tuple[dict[str, collections.Counter], dict[str, str]]:
    """From a compiled module's text: for each computation, its ops counted by stage, and for
    each op that calls a computation (a fusion, a cond), that computation's name."""
    stages: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    calls: dict[str, str] = {}
    current = None
    for line in hlo_text.splitlines():
        if line and not line.startswith(" ") and line.rstrip().endswith("{"):
            words = line.split()
            current = (words[1] if words[0] == "ENTRY" else words[0]).lstrip("%")
            continue
        name = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = ", line)
        op = re.search(r'op_name="([^"]+)"', line)
        if op and current:
            stages[current][stage_of(op.group(1))] += 1
            if name:
                stages["op:" + name.group(1)][stage_of(op.group(1))] += 1
        called = re.search(r"calls=%?([\w.\-]+)", line)
        if name and called:
            calls[name.group(1)] = called.group(1)
    return stages, calls


def op_times(trace_dir: str) -> collections.Counter:
    """Total microseconds per op name over the trace's op events."""
    path = glob.glob(os.path.join(trace_dir, "plugins", "profile", "*", "*.trace.json.gz"))[0]
    events = json.load(gzip.open(path))["traceEvents"]
    times: collections.Counter = collections.Counter()
    for e in events:
        if e.get("ph") == "X" and not e["name"].startswith("$") and "Thunk" not in e["name"]:
            times[e["name"]] += e["dur"]
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "scene1.toml"))
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--json")
    ap.add_argument("--top", type=int, default=0, help="also list the N ops that took longest")
    args = ap.parse_args()
    scene = glasspt.load_scene(args.scene)
    r = Renderer(scene, width=args.size, height=args.size)
    r.render(args.spp, seed=0)
    t0 = time.perf_counter()
    r.render(args.spp, seed=1)
    wall = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as trace_dir:
        jax.profiler.start_trace(trace_dir)
        r.render(args.spp, seed=2)
        jax.profiler.stop_trace()
        times = op_times(trace_dir)

    dev = jax.devices()[0]
    stages, calls = op_stages(r.compiled_pass_text(args.spp, dev))

    by_stage: collections.Counter = collections.Counter()
    by_op: collections.Counter = collections.Counter()
    op_counts: dict[str, collections.Counter] = {}
    for op, us in times.items():
        if op not in calls and "op:" + op not in stages or op.startswith(("while", "cond", "conditional")):
            continue  # the runtime's and Python's own events, and control flow (its ops have theirs)
        counts = stages.get(calls.get(op, ""), None) or stages.get("op:" + op, None)
        if not counts:
            by_stage["outside the loop"] += us
            continue
        by_op[op] += us
        op_counts[op] = counts
        n = sum(counts.values())
        for s, c in counts.items():
            by_stage[s] += us * c / n
    total = sum(by_stage.values())
    samples = args.size * args.size * args.spp
    print(f"{Path(args.scene).name}, {args.size}x{args.size}, {args.spp} spp: {wall:.2f} s "
          f"({samples / wall:,.0f} samples/s); op time in the trace {total / 1e3:.0f} ms")
    print("| stage | share of op time |")
    print("|---|---|")
    for s, us in by_stage.most_common():
        print(f"| {s} | {us / total:.3f} |")
    if args.top:
        print("| op | share of op time | its stages (op counts) |")
        print("|---|---|---|")
        for op, us in by_op.most_common(args.top):
            print(f"| {op} | {us / total:.3f} | {dict(op_counts[op].most_common(3))} |")
    if args.json:
        out = {"scene": args.scene, "size": args.size, "spp": args.spp, "wall_s": wall, "samples_per_s": samples / wall,
               "device": dev.device_kind, "share": {s: us / total for s, us in by_stage.items()}}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
