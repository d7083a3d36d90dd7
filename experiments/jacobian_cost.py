"""What a forward-mode Jacobian of (ior, Kt) costs, in units of the render it differentiates.

    python experiments/jacobian_cost.py [--scene scene1] [--size 128] [--spp 512] [--rounds 3]

On the scene's fitted pixels, with the fit's integrator (glasspt.inverse.problem.PixelModel:
lane refill, albedo roulette, lobe choices from a frozen table), each jitted whole and timed in
alternation: the render; one tangent along Kt (its three channels at once: Kt is separable, as
the fit uses it); one along ior; both as two tangents in one pass (``jax.vmap`` over them); and
``jax.jacfwd`` of the four entries. A Kt-only tangent is cheap because JAX drops the tangents
that no Kt reaches (symbolic zeros): an explicit zero tangent for ior costs as much as ior's
own. Writes results/speed/jacobian_cost_SCENE.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import glasspt
from glasspt.integrator.render import Renderer, enable_compilation_cache
from glasspt.inverse.pixels import fitted_pixels
from glasspt.inverse.problem import PixelModel
from glasspt.params import parse_params, set_vector

ROOT = Path(__file__).resolve().parent.parent
MATERIAL = {"scene1": "glass_red", "scene2": "glass_pink"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=sorted(MATERIAL), default="scene1")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--spp", type=int, default=512)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    enable_compilation_cache()
    scene = glasspt.load_scene(ROOT / "scenes" / f"{args.scene}.toml")
    mat = MATERIAL[args.scene]
    r = Renderer(scene, width=args.size, height=args.size)
    kt_only = parse_params([f"{mat}.Kt"], scene.materials, flag="--fit")
    ids = jnp.asarray(fitted_pixels(r, kt_only, 0.5, 32, 0), jnp.int32)
    model = PixelModel(r, kt_only, {}, False, int(ids.shape[0]))
    params = parse_params([f"{mat}.ior", f"{mat}.Kt"], scene.materials, flag="--fit")
    k = params[0].index
    theta = jnp.asarray(np.r_[scene.materials.ior[k], scene.materials.Kt[k]], jnp.float32)
    kt = theta[1:]
    select = model.select_table(np.asarray(kt))

    def render(x, seed):
        return model.renderer.render_pixels_refill_jax(set_vector(r.materials, params, x), ids, args.spp, seed,
                                                       select, cfg=model.refill_cfg, lanes=model.lanes)

    def render_kt(x, seed):
        return model.renderer.render_pixels_refill_jax(set_vector(r.materials, kt_only, x), ids, args.spp, seed,
                                                       select, cfg=model.refill_cfg, lanes=model.lanes)

    e_ior, e_kt = jnp.asarray([1.0, 0, 0, 0]), jnp.asarray([0.0, 1, 1, 1])
    runs = {
        "render": jax.jit(lambda s: render(theta, s)),
        "tangent along Kt": jax.jit(lambda s: jax.jvp(lambda x: render_kt(x, s), (kt,), (jnp.ones(3),))[1]),
        "tangent along ior": jax.jit(lambda s: jax.jvp(lambda x: render(x, s), (theta,), (e_ior,))[1]),
        "two tangents (ior, Kt) in one pass": jax.jit(lambda s: jax.vmap(
            lambda t: jax.jvp(lambda x: render(x, s), (theta,), (t,))[1])(jnp.stack([e_ior, e_kt]))),
        "jacfwd of (ior, Kt)": jax.jit(lambda s: jax.jacfwd(lambda x: render(x, s))(theta)),
    }
    for fn in runs.values():
        jax.block_until_ready(fn(0))  # compile
    times: dict[str, list[float]] = {name: [] for name in runs}
    for rnd in range(args.rounds):
        for name, fn in runs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(1 + rnd))
            times[name].append(time.perf_counter() - t0)
    base = np.array(times["render"])
    print(f"{args.scene}: {int(ids.shape[0])} pixels x {args.spp} spp")
    print("| what | seconds (median) | over the render (median, min-max over rounds) |")
    print("|---|---|---|")
    ratios = {}
    for name in runs:
        q = np.array(times[name]) / base
        ratios[name] = q.tolist()
        print(f"| {name} | {np.median(times[name]):.2f} | {np.median(q):.2f} ({q.min():.2f}-{q.max():.2f}) |")
    dest = ROOT / "results" / "speed" / f"jacobian_cost_{args.scene}.json"
    dest.write_text(json.dumps({**vars(args), "pixels": int(ids.shape[0]), "seconds": times,
                                "over_render": ratios}, indent=1))


if __name__ == "__main__":
    main()
