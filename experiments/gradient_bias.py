"""Bias and variance of glasspt's derivative of the expected image loss, against finite differences.

    python experiments/gradient_bias.py [--size 64] [--spp 16] [--seeds 48]

Scene1, the red sphere's ior and Kt, at a point off the scene's own values (ior 1.25 -> 1.30,
Kt (0.9, 0.1, 0.1) -> (0.8, 0.2, 0.15)), as a fit would meet it. The loss is
L = 0.5 * mean((img - target)^2) against a 1024 spp target rendered at the scene's values.

Per seed s (an independent render of ``spp`` samples per pixel):

- the autodiff derivative dL_s/dtheta (forward mode, the production estimator: lobe weights and
  light choices detached, Russian roulette on); its mean over seeds estimates what glasspt's
  gradient converges to;
- the central difference (L_s(theta + h) - L_s(theta - h)) / 2h with the same seed at both ends.
  Whatever the seed, its mean over seeds converges to the derivative of the expected loss
  E[L(theta + h)] - E[L(theta - h)] / 2h, jumps (edges seen through glass, TIR switches) included,
  up to the O(h^2) truncation of the step.

The difference of the two means is the bias of the autodiff estimator (the edge terms it leaves
out); its standard error comes from the per-seed differences (paired: the two share each seed).
The per-seed standard deviations are the two estimators' noise. Writes
results/gradient_bias.json and docs/img/gradient_bias.png.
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
from glasspt.integrator.render import Renderer
from glasspt.params import entry_names, get_vector, parse_params, set_vector

ROOT = Path(__file__).resolve().parent.parent
PARAMS = ["glass_red.ior", "glass_red.Kt"]
POINT = np.array([1.30, 0.8, 0.2, 0.15], np.float32)
STEPS = np.array([0.01, 0.01, 0.01, 0.01], np.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--seeds", type=int, default=48)
    ap.add_argument("--target-spp", type=int, default=1024)
    args = ap.parse_args()

    scene = glasspt.load_scene(ROOT / "scenes" / "scene1.toml")
    r = Renderer(scene, width=args.size, height=args.size)
    params = parse_params(PARAMS, scene.materials)
    names = entry_names(params)
    base = r.materials
    truth = np.asarray(get_vector(base, params))
    target, _ = r.render(args.target_spp, seed=10_000)
    target = jnp.asarray(target)

    def loss(theta, seed):
        img = r.render_jax(set_vector(base, params, theta), args.spp, seed)
        return 0.5 * jnp.mean((img - target) ** 2)

    theta0 = jnp.asarray(POINT)
    n = len(names)
    ad, fd = np.zeros((args.seeds, n)), np.zeros((args.seeds, n))
    t0 = time.perf_counter()
    for s in range(args.seeds):
        ad[s] = np.asarray(jax.jacfwd(loss)(theta0, s), np.float64)
        for k in range(n):
            e = jnp.zeros(n, jnp.float32).at[k].set(STEPS[k])
            fd[s, k] = (float(loss(theta0 + e, s)) - float(loss(theta0 - e, s))) / (2.0 * STEPS[k])
        print(f"seed {s + 1}/{args.seeds}  {time.perf_counter() - t0:.0f} s", flush=True)

    rows = []
    for k, name in enumerate(names):
        diff = ad[:, k] - fd[:, k]
        m = args.seeds
        rows.append({
            "param": name, "step": float(STEPS[k]),
            "autodiff_mean": float(ad[:, k].mean()), "autodiff_se": float(ad[:, k].std(ddof=1) / np.sqrt(m)),
            "fd_mean": float(fd[:, k].mean()), "fd_se": float(fd[:, k].std(ddof=1) / np.sqrt(m)),
            "bias": float(diff.mean()), "bias_se": float(diff.std(ddof=1) / np.sqrt(m)),
            "autodiff_std": float(ad[:, k].std(ddof=1)), "fd_std": float(fd[:, k].std(ddof=1)),
        })
    out = {"scene": "scene1", "size": args.size, "spp": args.spp, "seeds": args.seeds,
           "target_spp": args.target_spp, "point": POINT.tolist(), "truth": truth.tolist(),
           "wall_s": time.perf_counter() - t0, "rows": rows,
           "autodiff": ad.tolist(), "finite_diff": fd.tolist()}
    (ROOT / "results").mkdir(parents=True, exist_ok=True)
    (ROOT / "results" / "gradient_bias.json").write_text(json.dumps(out, indent=1))

    print(f"{'parameter':<18} {'autodiff':>22} {'finite diff':>22} {'bias':>22} {'std AD':>9} {'std FD':>9}")
    for row in rows:
        print(f"{row['param']:<18} {row['autodiff_mean']:>12.4g} ± {row['autodiff_se']:<8.2g}"
              f"{row['fd_mean']:>12.4g} ± {row['fd_se']:<8.2g}{row['bias']:>12.4g} ± {row['bias_se']:<8.2g}"
              f"{row['autodiff_std']:>9.2g} {row['fd_std']:>9.2g}")
    (ROOT / "docs" / "img").mkdir(parents=True, exist_ok=True)
    plot(out, ROOT / "docs" / "img" / "gradient_bias.png")


def plot(out: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = out["rows"]
    fig, axes = plt.subplots(1, len(rows), figsize=(3.2 * len(rows), 3.2))
    for ax, row, k in zip(axes, rows, range(len(rows)), strict=True):
        ad = np.asarray(out["autodiff"])[:, k]
        fd = np.asarray(out["finite_diff"])[:, k]
        ax.scatter(np.zeros_like(ad) - 0.15 + 0.05 * np.random.default_rng(k).standard_normal(len(ad)), ad,
                   s=6, alpha=0.35, color="tab:blue")
        ax.scatter(np.ones_like(fd) - 0.15 + 0.05 * np.random.default_rng(k + 9).standard_normal(len(fd)), fd,
                   s=6, alpha=0.35, color="tab:orange")
        ax.errorbar([0.15, 1.15], [row["autodiff_mean"], row["fd_mean"]],
                    yerr=[2 * row["autodiff_se"], 2 * row["fd_se"]], fmt="o", color="k", capsize=4)
        ax.set_xticks([0, 1], ["autodiff", "finite diff"])
        ax.set_title(f"dL/d {row['param']}\nbias {row['bias']:.3g} ± {row['bias_se']:.2g}", fontsize=9)
        ax.axhline(row["fd_mean"], color="tab:orange", lw=0.5)
        ax.tick_params(labelsize=7)
    fig.suptitle(f"scene1 {out['size']}x{out['size']}, {out['spp']} spp, {out['seeds']} seeds "
                 "(dots: seeds; bars: mean ± 2 s.e.)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
