"""``glasspt bench``: samples/s after compilation, compile time and peak memory, per mesh backend.

Each backend runs in a fresh child process (so its compile time is not helped by a warm jit
cache in the same process, and its peak resident memory is its own). The persistent compilation
cache is turned off in the children, so compile times are real.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import sys

from .errors import UsageError


def _worker(scene_path: str, opts: dict, backend: str, queue) -> None:
    import os

    os.environ["GLASSPT_JAX_CACHE"] = "off"  # real compile times: no persistent cache
    try:
        from .api import load_scene
        from .integrator.render import Renderer

        scene = load_scene(scene_path)
        r = Renderer(scene, width=opts["width"], height=opts["height"], max_depth=opts["max_depth"],
                     backend=backend)
        spp = opts["spp"] or max(1, min(scene.settings.spp, (1 << 18) // r.npix))
        img, first = r.render(spp, 0)
        # the first fastest of the timed renders (--repeats is at least 1)
        best = max((r.render(spp, rep + 1)[1] for rep in range(opts["repeats"])), key=lambda st: st.samples_per_s)
        peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        queue.put({
            "backend": r.backend_name, "width": r.width, "height": r.height, "spp": spp,
            "max_depth": r.cfg.max_depth, "compile_s": first.compile_s,
            "samples_per_s": best.samples_per_s, "peak_rss_mib": peak_mib,
            "triangles": int(len(scene.triangles.material)),
        })
    except Exception as e:  # reported to the parent as one line
        queue.put({"backend": backend, "error": f"{type(e).__name__}: {e}"})


def bench_backends(scene_path: str, backends: list[str], width=None, height=None, spp=None,
                   max_depth=None, repeats: int = 3) -> list[dict]:
    """Run the benchmark for each backend in a child process; returns one dict per backend."""
    ctx = mp.get_context("spawn")
    opts = {"width": width, "height": height, "spp": spp, "max_depth": max_depth, "repeats": repeats}
    results = []
    for b in backends:
        q = ctx.Queue()
        p = ctx.Process(target=_worker, args=(scene_path, opts, b, q))
        p.start()
        res = q.get()
        p.join()
        results.append(res)
    return results


def run_against(args: argparse.Namespace) -> None:
    """``glasspt bench --against mitsuba``: see :mod:`glasspt.reference.against`."""
    import json

    from .api import load_scene
    from .reference.against import bench_against_mitsuba, check_mitsuba

    check_mitsuba(args.variant)  # before the scene's compile: a missing Mitsuba is reported at once
    scene = load_scene(args.scene)
    rep = bench_against_mitsuba(scene, width=args.width, height=args.height, spp=args.spp,
                                max_depth=args.max_depth, rounds=args.rounds, variant=args.variant,
                                backend=args.backend, progress=lambda m: print(m, file=sys.stderr, flush=True))
    print(rep.table())
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rep.as_dict(), f, indent=1)


def run_bench(args: argparse.Namespace) -> None:
    from .api import load_scene
    from .geometry.backend import embree_available

    if getattr(args, "against", None):
        run_against(args)
        return
    scene = load_scene(args.scene)  # validates before any child starts
    has_mesh = len(scene.triangles.material) > 0
    if args.backends == "all":
        backends = ["brute", "bvh"] + (["embree"] if embree_available() else []) if has_mesh else ["auto"]
    else:
        backends = [b.strip() for b in args.backends.split(",") if b.strip()]
        bad = [b for b in backends if b not in ("auto", "brute", "embree", "bvh")]
        if bad:
            raise UsageError(f"--backends: unknown backend {bad[0]!r} (expected auto, brute, embree, bvh)")
    if has_mesh and "brute" in backends and len(scene.triangles.material) > 4096:
        print(f"note: skipping brute force on {len(scene.triangles.material)} triangles", file=sys.stderr)
        backends = [b for b in backends if b != "brute"]
    rows = bench_backends(args.scene, backends, args.width, args.height, args.spp, args.max_depth,
                          args.repeats)
    print(f"{'backend':<8} {'size':>9} {'spp':>5} {'depth':>5} {'compile s':>9} {'samples/s':>12} {'peak MiB':>9}")
    base = None
    for row in rows:
        if "error" in row:
            print(f"{row['backend']:<8} failed: {row['error']}")
            continue
        base = base or row["samples_per_s"]
        print(f"{row['backend']:<8} {row['width']:>4}x{row['height']:<4} {row['spp']:>5} {row['max_depth']:>5} "
              f"{row['compile_s']:>9.1f} {row['samples_per_s']:>12,.0f} {row['peak_rss_mib']:>9.0f}"
              f"   ({row['samples_per_s'] / base:.2f}x the first)")
