"""How well can scene1's red-sphere Kt be known at all? Fisher information of the fitted pixels.

    python experiments/fit_information.py [--size 128] [--spp 32] [--seeds 24]

At the true values (ior 1.25, Kt (0.9, 0.1, 0.1)), on the pixels the fit uses (>= 0.5 of 32
pilot paths reach the red glass, and for comparison >= 0.1): ``--seeds`` independent renders of
``--spp`` give each pixel's mean, its per-sample variance, and (forward mode, mean over seeds)
its derivative in each Kt channel. With N spp in the fit's renders and M in the target, the
smallest standard error any unbiased fit of one channel (the others known) can reach is
1 / sqrt(sum_k J_k^2 / (var_k (1/N + 1/M))), reached by inverse-variance weighting; plain
least squares gives sqrt(sum_k J_k^2 var_k (1/N + 1/M)) / sum_k J_k^2. Writes
results/fit_information.json and prints the README table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import glasspt
from glasspt.integrator.render import Renderer
from glasspt.params import get_vector, parse_params, set_vector

ROOT = Path(__file__).resolve().parent.parent
BUDGETS = ((32, 1024), (256, 1024), (256, 4096), (1024, 4096), (4096, 4096), (16384, 16384))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--spp", type=int, default=32)
    ap.add_argument("--seeds", type=int, default=24)
    args = ap.parse_args()
    scene = glasspt.load_scene(ROOT / "scenes" / "scene1.toml")
    r = Renderer(scene, width=args.size, height=args.size, rr_depth=scene.settings.max_depth + 1)
    params = parse_params(["glass_red.ior", "glass_red.Kt"], scene.materials)
    frac = r.touch_fraction([params[0].index], 32, seed=7919).reshape(-1)
    ids = np.flatnonzero(frac >= 0.1)
    theta = jnp.asarray(get_vector(r.materials, params), jnp.float32)
    sel = jax.lax.stop_gradient(set_vector(r.materials, params, theta))
    jids = jnp.asarray(ids, jnp.int32)

    def render(th, seed):
        return r.render_pixels_jax(set_vector(r.materials, params, th), jids, args.spp, seed, select=sel)

    imgs, jacs = [], []
    for s in range(args.seeds):
        img, cols = jax.vmap(lambda t, s=s: jax.jvp(lambda th: render(th, 1000 + s), (theta,), (t,)),
                             out_axes=(None, 0))(jnp.eye(4, dtype=jnp.float32)[1:])
        imgs.append(np.asarray(img))
        jacs.append(np.asarray(cols))
        print(f"seed {s + 1}/{args.seeds}", flush=True)
    imgs, jacs = np.stack(imgs), np.stack(jacs)  # (S, K, 3), (S, 3 channels of Kt, K, 3)
    var1 = imgs.var(0, ddof=1) * args.spp  # per-sample variance, (K, 3)
    jac = jacs.mean(0)  # (3, K, 3)
    rows = []
    for threshold in (0.5, 0.1):
        m = frac[ids] >= threshold
        for n, mm in BUDGETS:
            v = var1[m] * (1.0 / n + 1.0 / mm)
            row = {"threshold": threshold, "pixels": int(m.sum()), "fit_spp": n, "target_spp": mm}
            for c in range(3):
                j = jac[c][m]
                row[f"gls_Kt{c}"] = float(1.0 / np.sqrt(np.sum(j**2 / np.maximum(v, 1e-20))))
                row[f"ols_Kt{c}"] = float(np.sqrt(np.sum(j**2 * v)) / np.sum(j**2))
            rows.append(row)
    out = {**vars(args), "rows": rows}
    (ROOT / "results").mkdir(parents=True, exist_ok=True)
    (ROOT / "results" / "fit_information.json").write_text(json.dumps(out, indent=1))
    print("| pixels | fit spp | target spp | least s.e. Kt[0] (weighted / plain) | Kt[1] | Kt[2] |")
    print("|---|---|---|---|---|---|")
    for w in rows:
        print(f"| {w['pixels']} (>= {w['threshold']:g}) | {w['fit_spp']} | {w['target_spp']} | "
              f"{w['gls_Kt0']:.4f} / {w['ols_Kt0']:.4f} | {w['gls_Kt1']:.4f} / {w['ols_Kt1']:.4f} | "
              f"{w['gls_Kt2']:.4f} / {w['ols_Kt2']:.4f} |")


if __name__ == "__main__":
    main()
