"""Peak memory and time of reverse-mode derivatives of a render, against the forward render.

    python experiments/reverse_memory.py [--scene scene1] [--size 128] [--spp 64]

Each mode runs in a fresh process: its peak resident memory (ru_maxrss) is its own. Reverse mode
is ``Renderer.image_vjp``: batches of at most 131,072 paths, each with checkpointed bounces, so
its memory does not grow with spp. Writes results/reverse_memory.json.
"""

from __future__ import annotations

import os

os.environ.setdefault("GLASSPT_JAX_CACHE", "off")

import argparse
import json
import multiprocessing as mp
import resource
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _run(mode: str, scene_name: str, size: int, spp: int, q) -> None:
    import jax
    import jax.numpy as jnp

    import glasspt
    from glasspt.integrator.render import Renderer

    scene = glasspt.load_scene(ROOT / "scenes" / f"{scene_name}.toml")
    r = Renderer(scene, width=size, height=size)
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0 = time.perf_counter()
    if mode == "forward":
        img = jax.block_until_ready(r.render_jax(r.materials, spp, 0))
    else:
        img = r.render_jax(r.materials, spp, 0)
        g = r.image_vjp(r.materials, img / img.size, spp, 0)  # gradient of 0.5 mean(img^2)
        jax.block_until_ready(g)
    nonfinite = 0 if mode == "forward" else sum(int(jnp.sum(~jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(g))
    q.put({"nonfinite_gradient_entries": nonfinite, "mode": mode, "scene": scene_name, "size": size, "spp": spp,
           "seconds_incl_compile": round(time.perf_counter() - t0, 1),
           "rss_before_mib": round(base_rss),
           "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="scene1")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--spp", type=int, default=64)
    args = ap.parse_args()
    ctx = mp.get_context("spawn")
    rows = []
    for mode in ("forward", "reverse"):
        q = ctx.Queue()
        p = ctx.Process(target=_run, args=(mode, args.scene, args.size, args.spp, q))
        p.start()
        rows.append(q.get())
        p.join()
        print(json.dumps(rows[-1]), flush=True)
    out = ROOT / "results" / "reverse_memory.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
