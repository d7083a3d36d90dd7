"""The shape of the loss along ior near its minimum, and what it does to a parabola's vertex.

    python experiments/fit_ior_loss_shape.py

Scene1 at 128x128 against the recovery study's target (experiments/fit_recovery.py, cached),
on the fit's 285 pixels, Kt held at the truth (0.9, 0.1, 0.1):

1. the cross loss 0.5 mean(r_A r_B) of two independent 2048-spp renders, plain (unweighted),
   at ior 1.21 to 1.29 in steps of 0.005, with Kt fixed and with Kt profiled (the residuals
   projected off Kt's Jacobian at the truth, as the fit's scans do);
2. for 4 independent seed pairs at 512 spp with the fit's inverse-variance weights, the loss
   at ior 1.235 to 1.275 in steps of 0.0025, and the vertex of the parabola that the fit's last
   scan would take (lowest five of points 0.0075 apart) against the least-squares parabola
   through the 9 points of [1.24, 1.26].

Writes docs/img/fit_ior_loss_shape.json and prints both tables.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import glasspt
from glasspt.inverse.problem import FitProblem
from glasspt.inverse.solver import parabola_minimum, parabola_minimum_stderr
from glasspt.inverse.weighting import noise_weights

from fit_recovery import make_target
from scene1_problem import TRUTH as SCENE1_TRUTH, scene1_problems

ROOT = Path(__file__).resolve().parent.parent
TRUTH = np.array(SCENE1_TRUTH)
SIZE = 128
SECOND_SEED = 1_000_003  # the second render of each cross loss, after the first's seed


def main() -> None:
    scene = glasspt.load_scene(ROOT / "scenes" / "scene1.toml")
    target = make_target(scene, "glass_red", SIZE, 1024, 65536)
    fd = {0: 0.01}
    make = scene1_problems(SIZE, fd, target)
    ids = make(32).pixel_ids

    def problem(spp: int, seed: int, weights=None) -> FitProblem:
        return make(spp, seed, weights)

    def residuals(p: FitProblem, ior: float) -> tuple[np.ndarray, np.ndarray]:
        th = TRUTH.copy()
        th[0] = ior
        t = jnp.asarray(th, jnp.float32)
        return (np.asarray(p.residual(t), np.float64),
                np.asarray(p.residual(t, seed=p.seed + SECOND_SEED), np.float64))

    t0 = time.perf_counter()
    p = problem(2048, 0)
    _, jac = p.residual_and_jacobian(jnp.asarray(TRUTH, jnp.float32), 3_000_017, (1, 2, 3))
    jac = np.asarray(jac, np.float64)[:, 1:]
    pinv = np.linalg.pinv(jac)
    curve = []
    print("| ior | loss, Kt fixed | loss, Kt profiled |\n|---|---|---|")
    for v in np.round(np.arange(1.21, 1.29001, 0.005), 4):
        ra, rb = residuals(p, float(v))
        pa, pb = ra - jac @ (pinv @ ra), rb - jac @ (pinv @ rb)
        row = {"ior": float(v), "fixed": 0.5 * float(np.mean(ra * rb)), "profiled": 0.5 * float(np.mean(pa * pb))}
        curve.append(row)
        print(f"| {v:.3f} | {row['fixed']:.2e} | {row['profiled']:.2e} |  ({time.perf_counter() - t0:.0f} s)",
              flush=True)

    weights = noise_weights(problem(64, 0), TRUTH, 16)
    grid = np.round(np.arange(1.235, 1.27501, 0.0025), 5)
    narrow = (grid >= 1.24 - 1e-9) & (grid <= 1.26 + 1e-9)
    pairs = []
    print("| seed pair | lowest 5 of spacing 0.0075 | its s.e. | 9 points over [1.24, 1.26] | its s.e. |\n"
          "|---|---|---|---|---|")
    for s in range(4):
        p = problem(512, 10 * s + 1, weights)
        per_pixel = np.zeros((grid.size, ids.size))
        for i, v in enumerate(grid):
            ra, rb = residuals(p, float(v))
            per_pixel[i] = 0.5 * (ra * rb).reshape(-1, 3).sum(axis=1) / ra.size
        loss = per_pixel.sum(axis=1)
        coarse = slice(0, None, 3)
        xs = grid[narrow]
        m = np.linalg.pinv(np.stack([xs**2, xs, np.ones_like(xs)], axis=1))
        c2, c1, _ = m @ loss[narrow]
        vertex = -c1 / (2 * c2)
        a = -(m[1] + 2 * vertex * m[0]) / (2 * c2)
        row = {"seed": 10 * s + 1, "loss": loss.tolist(),
               "lowest5": parabola_minimum(grid[coarse], loss[coarse]),
               "lowest5_stderr": parabola_minimum_stderr(grid[coarse], per_pixel[coarse]),
               "narrow9": float(vertex), "narrow9_stderr": float(np.sqrt(np.sum((a @ per_pixel[narrow])**2)))}
        pairs.append(row)
        print(f"| {row['seed']} | {row['lowest5']:.4f} | {row['lowest5_stderr']:.4f} | {row['narrow9']:.4f} | "
              f"{row['narrow9_stderr']:.4f} |  ({time.perf_counter() - t0:.0f} s)", flush=True)
    out = {"truth": TRUTH.tolist(), "size": SIZE, "pixels": int(ids.size), "curve_2048spp_plain": curve,
           "grid_512spp_weighted": grid.tolist(), "seed_pairs": pairs}
    (ROOT / "docs" / "img").mkdir(parents=True, exist_ok=True)
    (ROOT / "docs" / "img" / "fit_ior_loss_shape.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
