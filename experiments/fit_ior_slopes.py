"""How the fitted pixels change with ior near scene1's true 1.25: the squared slope of the
residuals over consecutive ior intervals, from two independent seeds.

    python experiments/fit_ior_slopes.py [--spp 4096] [--step 0.005]

Renders scene1's fitted pixels (128x128, the fit's estimator: no roulette, frozen lobe choices,
Kt at the truth) at ior 1.235 to 1.265 in ``--step`` steps, with two seeds. For each interval
[a, b], d_s = (f_s(b) - f_s(a)) / (b - a) at seed s; the cross product d_1 . d_2 is an
unbiased estimate of the noise-free |df/dior|^2 over that interval (the same-seed |d_s|^2 adds
the difference's noise, shown too). Also the one-sided differences over 0.01 and 0.015 at the
truth, forward (what the fit's ior column uses) and backward, and their cross products. Writes
docs/img/fit_ior_slopes.json and prints the table for the README.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from scene1_problem import TRUTH, scene1_problems

ROOT = Path(__file__).resolve().parent.parent
SIZE = 128
SEEDS = (1000, 2000)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spp", type=int, default=4096)
    ap.add_argument("--step", type=float, default=0.005)
    args = ap.parse_args()
    prob = scene1_problems(SIZE, {})(args.spp)
    ids = prob.pixel_ids
    iors = np.round(TRUTH[0] + args.step * np.arange(-3, 4), 6)

    def render(ior: float, seed: int) -> np.ndarray:
        theta = jnp.asarray([ior, *TRUTH[1:]], jnp.float32)
        return np.asarray(prob.residual(theta, seed=seed), np.float64)

    f = {(s, float(v)): render(float(v), s) for s in SEEDS for v in iors}
    intervals = []
    for a, b in zip(iors[:-1].tolist(), iors[1:].tolist()):
        d = [(f[s, b] - f[s, a]) / (b - a) for s in SEEDS]
        intervals.append({"interval": [a, b], "cross": float(d[0] @ d[1]),
                          "same_seed": [float(d[0] @ d[0]), float(d[1] @ d[1])]})
    one_sided = []
    t = TRUTH[0]
    for k in (2, 3):
        h = k * args.step
        up, down = round(t + h, 6), round(t - h, 6)
        fwd = [(f[s, up] - f[s, t]) / h for s in SEEDS]
        bwd = [(f[s, t] - f[s, down]) / h for s in SEEDS]
        one_sided.append({"h": h, "forward_cross": float(fwd[0] @ fwd[1]), "backward_cross": float(bwd[0] @ bwd[1]),
                          "forward_backward": float(fwd[0] @ bwd[1])})
    out = {"spp": args.spp, "pixels": int(ids.size), "seeds": list(SEEDS), "intervals": intervals,
           "one_sided": one_sided}
    (ROOT / "docs" / "img" / "fit_ior_slopes.json").write_text(json.dumps(out, indent=1))
    print("| ior interval | slope^2 (cross of 2 seeds) | same seed |")
    print("|---|---|---|")
    for row in intervals:
        a, b = row["interval"]
        print(f"| [{a:.3f}, {b:.3f}] | {row['cross']:.0f} | {row['same_seed'][0]:.0f}, {row['same_seed'][1]:.0f} |")
    for row in one_sided:
        print(f"h {row['h']:.3f} at the truth: forward {row['forward_cross']:.0f}, "
              f"backward {row['backward_cross']:.0f}, forward . backward {row['forward_backward']:.0f}")


if __name__ == "__main__":
    main()
