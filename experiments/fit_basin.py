"""The fit's loss along ior: the basins that make a scan necessary before the local solve.

    python experiments/fit_basin.py [--size 128] [--spp 64] [--target-spp 512] [--points 97]

For scene1's red sphere (ior 1.25) and scene2's bunny (ior 1.5), with Kt at its true value:
the loss 0.5 mean(r_A r_B) of two independent renders (the cross loss the fit scans, unbiased
for the noise-free loss) at ``--points`` ior values over (1, 3), on the pixels the fit would
use (``roi_threshold`` 0.5 of 32 pilot paths). Writes docs/img/fit_basin.json and .png.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import glasspt  # noqa: E402
from glasspt.integrator.render import Renderer  # noqa: E402
from glasspt.inverse import fitted_pixels  # noqa: E402
from glasspt.inverse.bounds import bounds_for  # noqa: E402
from glasspt.inverse.inputs import Target  # noqa: E402
from glasspt.inverse.problem import FitProblem  # noqa: E402
from glasspt.params import get_vector, parse_params, set_vector  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CASES = (("scene1", "glass_red"), ("scene2", "glass_pink"))


def loss_along_ior(scene_name: str, material: str, size: int, spp: int, target_spp: int,
                   values: np.ndarray) -> dict:
    scene = glasspt.load_scene(ROOT / "scenes" / f"{scene_name}.toml")
    r = Renderer(scene, width=size, height=size, rr_depth=scene.settings.max_depth + 1)
    params = parse_params([f"{material}.ior", f"{material}.Kt"], scene.materials)
    truth = np.asarray(get_vector(r.materials, params), np.float64)
    target, _ = r.render(target_spp, seed=424242)
    ids = fitted_pixels(r, params)
    bounds = bounds_for(["ior", "Kt", "Kt", "Kt"], {})
    sel = jax.lax.stop_gradient(set_vector(r.materials, params, jnp.asarray(truth, jnp.float32)))
    problem = FitProblem(r, params, bounds, Target("<render>", target), np.ones((size, size), np.float32),
                         spp, 0, sel, ids)
    losses = []
    for v in values:
        th = truth.copy()
        th[0] = v
        t = jnp.asarray(th, jnp.float32)
        losses.append(0.5 * float(jnp.sum(problem.residual(t) * problem.residual(t, seed=1_000_003)))
                      / problem.n_residuals)
        print(f"{scene_name} ior {v:.4f} loss {losses[-1]:.6g}", flush=True)
    return {"scene": scene_name, "material": material, "truth_ior": float(truth[0]), "pixels": int(ids.size),
            "ior": values.tolist(), "loss": losses}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--target-spp", type=int, default=512)
    ap.add_argument("--points", type=int, default=97)
    args = ap.parse_args()
    values = np.linspace(1.0, 3.0, args.points + 2)[1:-1]
    out = {"size": args.size, "spp": args.spp, "target_spp": args.target_spp,
           "cases": [loss_along_ior(s, m, args.size, args.spp, args.target_spp, values) for s, m in CASES]}
    img = ROOT / "docs" / "img"
    img.mkdir(parents=True, exist_ok=True)
    (img / "fit_basin.json").write_text(json.dumps(out, indent=1))
    fig, axes = plt.subplots(1, len(out["cases"]), figsize=(10, 3.6))
    for ax, c in zip(np.atleast_1d(axes), out["cases"]):
        loss = np.asarray(c["loss"])
        ax.semilogy(c["ior"], np.maximum(loss, 1e-7), "o-", ms=2.5, lw=1)
        ax.axvline(c["truth_ior"], color="k", ls="--", lw=0.8, label=f"true ior {c['truth_ior']:g}")
        ax.set_xlabel("ior")
        ax.set_ylabel("cross loss (log)")
        ax.set_title(f"{c['scene']}: {c['material']} ({c['pixels']} px)")
        ax.legend(fontsize=8)
    fig.suptitle(f"Loss along ior at the true Kt ({args.size}x{args.size}, {args.spp} spp, target {args.target_spp} spp)")
    fig.tight_layout()
    fig.savefig(img / "fit_basin.png", dpi=110)
    print(f"wrote {img / 'fit_basin.png'}")


if __name__ == "__main__":
    main()
