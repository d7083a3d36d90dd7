"""Is the low Kt of the scene1 fits a bias, or the polish's noise at seed 0? Polishes from the
true values, with several seeds, against a target rendered by the fit's own estimator.

    python experiments/fit_polish_bias.py [--polish-spp 8192] [--seeds 0 1 2]

The recovery study's target (experiments/fit_recovery.py, cached) has its fitted pixels
replaced by a 32 x 2048 = 65536-spp render of the fit's own estimator (no Russian roulette,
`Renderer.render_pixels_jax`) at the truth. Each fit then starts at the truth (ior and Kt given
with ``init``, so there is no scan) and runs no solve steps (``max_steps=0``): only the weights
and the polish. A fit whose fixed point is the truth ends within its render noise of it (the
spread of the polish's proposals over their seeds, ``stderr_polish_seeds``), and fits with
different seeds scatter around the truth by about their standard errors. Every fit of the
recovery study uses seed 0, so they share one realisation of the polish's noise. Prints one row
per seed and writes docs/img/fit_polish_bias.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import glasspt
from glasspt.integrator.render import Renderer
from glasspt.inverse import fitted_pixels
from glasspt.params import parse_params

from fit_recovery import make_target

ROOT = Path(__file__).resolve().parent.parent
TRUTH = np.array([1.25, 0.9, 0.1, 0.1])
SIZE = 128
MODEL_TARGET_RENDERS = 32  # renders of 2048 spp averaged into the fitted pixels of the target
MODEL_TARGET_SEED = 990_000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--polish-spp", type=int, default=8192)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = ap.parse_args()
    scene = glasspt.load_scene(ROOT / "scenes" / "scene1.toml")
    target = make_target(scene, "glass_red", SIZE, 1024, 65536).copy()
    depth = scene.settings.max_depth
    r = Renderer(scene, width=SIZE, height=SIZE, max_depth=depth, rr_depth=depth + 1)
    ids = fitted_pixels(r, parse_params(["glass_red.ior"], scene.materials))
    t0 = time.perf_counter()
    acc = np.zeros((ids.size, 3))
    for i in range(MODEL_TARGET_RENDERS):
        acc += np.asarray(r.render_pixels_jax(r.materials, jnp.asarray(ids, jnp.int32), 2048, MODEL_TARGET_SEED + i),
                          np.float64)
    flat = target.reshape(-1, 3)
    flat[ids] = (acc / MODEL_TARGET_RENDERS).astype(np.float32)
    print(f"target: {ids.size} pixels at {MODEL_TARGET_RENDERS * 2048} spp ({time.perf_counter() - t0:.0f} s)",
          flush=True)
    rows = []
    print("| seed | ior err | Kt[0] err | Kt[1] err | Kt[2] err | s.e. (ior, Kt) | wall |\n"
          "|---|---|---|---|---|---|---|")
    spp = args.polish_spp
    for seed in args.seeds:
        t1 = time.perf_counter()
        res = glasspt.fit(scene, flat.reshape(target.shape), ["glass_red.ior", "glass_red.Kt"],
                          init={"glass_red.ior": float(TRUTH[0]), "glass_red.Kt": TRUTH[1:].tolist()},
                          spp=32, polish_spp=spp, max_steps=0, seed=seed, width=SIZE, height=SIZE)
        err = res.value - TRUTH
        row = {"seed": seed, "polish_spp": spp, "value": res.value.tolist(), "error": err.tolist(),
               "stderr": res.stderr.tolist(),
               "stderr_polish_seeds": res.extra["stderr_polish_seeds"], "wall_s": time.perf_counter() - t1}
        rows.append(row)
        se = ", ".join(f"{x:.4f}" for x in row["stderr"])
        print(f"| {seed} | {err[0]:+.4f} | {err[1]:+.4f} | {err[2]:+.4f} | {err[3]:+.4f} | ({se}) | "
              f"{row['wall_s']:.0f} s |", flush=True)
    (ROOT / "docs" / "img").mkdir(parents=True, exist_ok=True)
    (ROOT / "docs" / "img" / "fit_polish_bias.json").write_text(json.dumps({"truth": TRUTH.tolist(), "rows": rows},
                                                                         indent=1))


if __name__ == "__main__":
    main()
