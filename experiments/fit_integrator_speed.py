"""The fit's pixel integrator against the forward one, samples/s on the same pixels.

    python experiments/fit_integrator_speed.py [--scenes scene1,scene2] [--size 128] [--spp 512]
                                               [--rounds 5]

On each scene's fitted pixels (where at least half of 32 pilot paths reach the glass, as
glasspt fit chooses them) and at the scene's max_depth, alternating in one process: the forward
integrator (lane refill, the scene's Russian roulette: eta-aware from its rr_depth) and the
fit's (lane refill, albedo roulette from vertex 5, lobe choices from a frozen table:
glasspt.inverse.problem.PixelModel), both with the fit's lane count (4096 on CPU), each a
plain render; and the fit's forward-mode render (the Kt tangents of a loop step). Reports the
median samples/s of each over the rounds and the ratios to the forward one, each with its min
and max over the rounds, and writes results/fit_integrator_speed.json. (What a forward-mode
Jacobian of ior and Kt costs is experiments/jacobian_cost.py.)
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


def measure(name: str, args: argparse.Namespace) -> dict:
    """One scene's rates (see the module docstring)."""
    scene = glasspt.load_scene(ROOT / "scenes" / f"{name}.toml")
    r = Renderer(scene, width=args.size, height=args.size)
    params = parse_params([f"{MATERIAL[name]}.Kt"], scene.materials, flag="--fit")
    ids = jnp.asarray(fitted_pixels(r, params, 0.5, 32, 0), jnp.int32)
    model = PixelModel(r, params, {}, False, int(ids.shape[0]))
    theta = jnp.asarray(np.asarray(scene.materials.Kt[params[0].index], np.float32))
    select = model.select_table(np.asarray(theta))
    paths = int(ids.shape[0]) * args.spp

    def forward(seed):
        return r.render_pixels_refill_jax(r.materials, ids, args.spp, seed, lanes=model.lanes)

    def fit(seed):
        return model.renderer.render_pixels_refill_jax(r.materials, ids, args.spp, seed, select,
                                                       cfg=model.refill_cfg, lanes=model.lanes)

    def tangent(seed):
        f = lambda x: model.renderer.render_pixels_refill_jax(  # noqa: E731
            set_vector(r.materials, params, x), ids, args.spp, seed, select, cfg=model.refill_cfg,
            lanes=model.lanes)
        return jax.jvp(f, (theta,), (jnp.ones_like(theta),))[1]

    runs = {"forward": forward, "fit": fit, "fit forward mode": tangent}
    for fn in runs.values():
        jax.block_until_ready(fn(0))  # compile
    rates: dict[str, list[float]] = {k: [] for k in runs}
    for k in range(args.rounds):
        for label, fn in runs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(1 + k))
            rates[label].append(paths / (time.perf_counter() - t0))
    ratio = np.array(rates["fit"]) / np.array(rates["forward"])
    tan = np.array(rates["fit forward mode"]) / np.array(rates["forward"])
    result = {"pixels": int(ids.shape[0]), "spp": args.spp, "max_depth": r.cfg.max_depth,
              "forward_rr_depth": r.cfg.rr_depth, "samples_per_s": rates,
              "fit_over_forward": ratio.tolist(), "fit_tangent_over_forward": tan.tolist()}
    print(f"{name}: {int(ids.shape[0])} pixels x {args.spp} spp, depth {r.cfg.max_depth}: forward "
          f"{np.median(rates['forward']):,.0f}/s, fit {np.median(rates['fit']):,.0f}/s (ratio "
          f"{np.median(ratio):.2f}, {ratio.min():.2f}-{ratio.max():.2f}), fit forward mode "
          f"{np.median(rates['fit forward mode']):,.0f}/s (ratio {np.median(tan):.2f}, "
          f"{tan.min():.2f}-{tan.max():.2f})", flush=True)
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="scene1,scene2")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--spp", type=int, default=512)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    enable_compilation_cache()
    out = {name: measure(name, args) for name in args.scenes.split(",")}
    dest = ROOT / "results" / "fit_integrator_speed.json"
    dest.write_text(json.dumps({**vars(args), "results": out}, indent=1))


if __name__ == "__main__":
    main()
