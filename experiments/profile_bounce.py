"""Where a sample's time goes: each stage of a bounce timed on its own, on one batch of paths.

    PYTHONPATH=. python experiments/profile_bounce.py [--scene scenes/scene1.toml] [--lanes 32768]
                                                      [--repeats 7] [--json results/speed/profile_scene1.json]

A batch of ``--lanes`` paths (one per pixel of the scene's film, cycled) is traced to its second
vertex, so that the batch is what the lane loop sees after the camera rays: paths on the glass,
the walls and the lights, some already dead. Each stage is then jitted and vmapped over the
batch on its own inputs and timed (median of ``--repeats`` calls after a warm-up):

- ``intersect``: the closest hit of the path rays (spheres and quads in JAX, a mesh through its
  backend);
- ``bsdf sample``: the BSDF sample at those hits;
- ``light sample``: choosing a light and a direction toward it;
- ``shadow ray``: the closest hit along the light directions;
- ``bsdf eval``: f and pdf of the light directions (for NEE and its MIS weight);
- ``bounce``: the whole vertex (the stages above, Beer's law, emission and its MIS weight,
  roulette, the offset of the next origin and the path bookkeeping);
- ``bounce, no NEE``: the same with ``mis = "bsdf"`` (no light sample, shadow ray or eval);
- ``lane loop``: one batch of a lane-refill render (the renderer's batch and lane counts), per
  path vertex: its time over the number of vertices its paths have (counted by the fixed loop
  on the same paths), which adds the lanes left idle at the batch's tail and the refill itself
  to ``bounce``.

Last, the compiled lane loop's instruction counts with the tracer as it is and with its
structure signature and lobe weights replaced by constants (:func:`bookkeeping_in_compiled_pass`).

Stage times are per lane (ns). They overlap with what XLA fuses across stages in the whole
bounce, so they need not add up to it; ``bounce - sum of the stages`` is what the bounce costs
beyond them. Writes ``--json`` when given.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import glasspt  # noqa: E402
from glasspt import bsdf  # noqa: E402
from glasspt.integrator import path as tracer  # noqa: E402
from glasspt.integrator.camera import view_ray  # noqa: E402
from glasspt.integrator.intersect import closest_hit, reaches_first  # noqa: E402
from glasspt.integrator.render import Renderer, enable_compilation_cache  # noqa: E402
from glasspt.integrator.rng import path_key, uniforms  # noqa: E402
from glasspt.lights.table import light_table, sample_light, shadow_target  # noqa: E402


def timed(fn, args, repeats: int) -> float:
    """Median seconds of ``fn(*args)`` over ``repeats`` calls, after one untimed call."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "scene1.toml"))
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--lanes", type=int, default=1 << 15)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--json")
    args = ap.parse_args()
    enable_compilation_cache()
    scene = glasspt.load_scene(args.scene)
    r = Renderer(scene, width=args.size, height=args.size)
    cfg, mats, geo, mesh = r.cfg, r.materials, r.geometry, r.mesh_backend
    lights = light_table(mats, geo, r.light_spheres, cfg.light_select)
    n = args.lanes
    pixels = jnp.arange(n, dtype=jnp.int32) % r.npix
    keys = jax.vmap(path_key, in_axes=(None, 0, 0))(jnp.uint32(7), pixels, jnp.arange(n, dtype=jnp.int32) // r.npix)

    def start(key, pixel):
        o, d = view_ray(r.frame, pixel, uniforms(key, 0, 2), r.width, r.height)
        return tracer.start_state(o, d)

    def bounce_with(c):
        return jax.jit(jax.vmap(lambda k, s: tracer.bounce(mats, geo, lights, mesh, c, k, jnp.int32(1), s)))

    state0 = jax.jit(jax.vmap(start))(keys, pixels)
    first = jax.jit(jax.vmap(lambda k, s: tracer.bounce(mats, geo, lights, mesh, cfg, k, jnp.int32(0), s)))
    state = first(keys, state0)  # the batch at its second vertex
    hit = jax.jit(jax.vmap(lambda o, d: closest_hit(geo, mesh, o, d)))(state.o, state.d)
    u = jax.vmap(lambda k: uniforms(k, 16, 8))(keys)
    mat = jax.vmap(lambda m: tracer._material(mats, m, cfg))(hit.material)
    v = -state.d
    bcfg = cfg.bsdf
    ls = jax.jit(jax.vmap(lambda p, uu: sample_light(lights, mats, geo, p, uu[jnp.array([0, 1, 2, 7])])))(hit.p, u)
    o_shadow = jax.vmap(tracer.offset_origin)(hit.p, hit.ng, ls.direction)

    stages = {
        "intersect": (jax.jit(jax.vmap(lambda o, d: closest_hit(geo, mesh, o, d).t)), (state.o, state.d)),
        "bsdf sample": (jax.jit(jax.vmap(lambda vv, ng, ns, m, uu: bsdf.sample(vv, ng, ns, m, uu[3:6], bcfg).f)),
                        (v, hit.ng, hit.ns, mat, u)),
        "light sample": (jax.jit(jax.vmap(lambda p, uu: sample_light(lights, mats, geo, p,
                                                                     uu[jnp.array([0, 1, 2, 7])]).direction)),
                         (hit.p, u)),
        "shadow ray": (jax.jit(jax.vmap(lambda o, d, k, i: reaches_first(geo, mesh, o, d, k, i))),
                       (o_shadow, ls.direction) + jax.vmap(shadow_target)(ls)),
        "bsdf eval": (jax.jit(jax.vmap(lambda vv, wl, ng, ns, m: bsdf.eval_and_pdf(vv, wl, ng, ns, m, bcfg)[0])),
                      (v, ls.direction, hit.ng, hit.ns, mat)),
        "bounce": (bounce_with(cfg), (keys, state)),
        "bounce, no NEE": (bounce_with(cfg._replace(mis="bsdf")), (keys, state)),
    }
    per_lane = {}
    for name, (fn, fargs) in stages.items():
        per_lane[name] = 1e9 * timed(fn, fargs, args.repeats) / n
        print(f"{name}: {per_lane[name]:.0f} ns per lane", flush=True)

    # The lane loop per vertex: a refill render's time over its paths' vertex count.
    # The same paths as the refill render below: one batch of the renderer's (seed 7, samples
    # 0 .. spp - 1 of every pixel), as many paths per lane as a render has.
    spp = r.passes_per_batch(1 << 30)
    all_pixels = jnp.arange(spp * r.npix, dtype=jnp.int32)
    all_keys = jax.vmap(path_key, in_axes=(None, 0, 0))(jnp.uint32(7), all_pixels % r.npix, all_pixels // r.npix)
    starts = jax.jit(jax.vmap(start))(all_keys, all_pixels % r.npix)
    alive_counts = jax.jit(jax.vmap(lambda k, s: _vertices(mats, geo, lights, mesh, cfg, k, s)))(all_keys, starts)
    vertices = int(np.sum(np.asarray(alive_counts)))
    refill = r.pass_fn(spp, r.lanes)
    call = (r.frame, mats, geo, r.light_spheres, jnp.uint32(7), jnp.int32(0))
    t_refill = timed(refill, call, max(3, args.repeats // 2))
    per_lane["lane loop"] = 1e9 * t_refill / vertices
    print(f"lane loop: {per_lane['lane loop']:.0f} ns per vertex ({vertices / (spp * r.npix):.2f} vertices per path)",
          flush=True)

    stage_sum = sum(per_lane[k] for k in ("intersect", "bsdf sample", "light sample", "shadow ray", "bsdf eval"))
    out = {"scene": args.scene, "size": args.size, "lanes": n, "backend": r.backend_name,
           "device": jax.devices()[0].device_kind, "ns_per_lane": per_lane,
           "vertices_per_path": vertices / (spp * r.npix), "stage_sum_ns": stage_sum}
    print("| stage | ns per lane | share of a bounce |")
    print("|---|---|---|")
    for name, t in per_lane.items():
        print(f"| {name} | {t:.0f} | {t / per_lane['bounce']:.2f} |")
    print(f"| sum of the five stages | {stage_sum:.0f} | {stage_sum / per_lane['bounce']:.2f} |")
    out["bookkeeping_ops"] = bookkeeping_in_compiled_pass(scene)
    print("compiled lane loop's instructions (xor, multiply, add, select), as is:",
          out["bookkeeping_ops"]["as_is"], "without signature and lobe weights:",
          out["bookkeeping_ops"]["without_signature_and_lobe_weights"])
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1))


def bookkeeping_in_compiled_pass(scene) -> dict:
    """Instruction counts of the compiled lane-refill pass of ``scene`` (32x32, 4 spp) with the
    tracer as it is and with its structure signature and lobe weights replaced by constants
    (the bookkeeping a plain render does not read): equal counts mean XLA removed it."""
    import re

    import glasspt.integrator.refill as refill_module
    from glasspt.integrator import render as render_module

    def counts() -> dict:
        render_module._PASS_FUNCTIONS.clear()
        r = Renderer(scene, width=32, height=32)
        text = r.compiled_pass_text(4)
        return {op: len(re.findall(rf" {op}\(", text)) for op in ("xor", "multiply", "add", "select")}

    as_is = counts()
    original = refill_module.bounce

    def without_bookkeeping(*a, **k):
        st = original(*a, **k)
        return st._replace(signature=jnp.uint32(0), lobe_w=jnp.zeros((2, 3), jnp.float32))

    refill_module.bounce = without_bookkeeping
    try:
        stripped = counts()
    finally:
        refill_module.bounce = original
        render_module._PASS_FUNCTIONS.clear()
    return {"as_is": as_is, "without_signature_and_lobe_weights": stripped}


def _vertices(mats, geo, lights, mesh, cfg, key, s):
    """The number of vertices (bounces with the path alive on entry) of the path from state ``s``."""

    def body(i, carry):
        st, count = carry
        count = count + st.alive.astype(jnp.int32)
        return tracer.bounce(mats, geo, lights, mesh, cfg, key, i, st), count

    return jax.lax.fori_loop(0, cfg.max_depth + 1, body, (s, jnp.int32(0)))[1]


if __name__ == "__main__":
    main()
