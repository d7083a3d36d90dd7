"""Where does a target's loss put its minimum? A check of one recovery target at the truth.

    python experiments/fit_target_check.py [--scene scene1] [--size 128] [--renders 12]
                                           [--target-seed 424242]

For the cached target of experiments/fit_recovery.py (rendered there if missing; another
``--target-seed`` than the recovery study's 424242 gives an independent target, cached too), at
the scene's own values:

1. the fit's renders (lane refill, albedo roulette) and a fresh render by the target's own
   estimator (the scene's renderer), each 2 x 8192 spp on the fitted pixels, against the
   target: the relative difference of each channel's sum, with a standard error from the two
   halves;
2. the Gauss-Newton step from the truth (inverse-variance weights as the fit makes them) with
   an accurate Jacobian (8192 spp) and ``--renders`` independent residual renders at the loop's
   spp: the mean step and its standard error. Where the target is a draw of the renderer's
   expectation and the model is that expectation, the mean step is the target's noise projected
   on the entries (s.e. from its spp), and a larger step says the loss's minimum is elsewhere.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from fit_recovery import MATERIALS, make_target

import glasspt
from glasspt.integrator.render import Renderer, enable_compilation_cache
from glasspt.inverse.config import FitConfig
from glasspt.inverse.loop import step_spp
from glasspt.inverse.stages import prepare
from glasspt.inverse.views import View
from glasspt.inverse.weighting import noise_weights

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=sorted(MATERIALS), default="scene1")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--target-spp", type=int, default=1024)
    ap.add_argument("--roi-target-spp", type=int, default=65536)
    ap.add_argument("--renders", type=int, default=12)
    ap.add_argument("--target-seed", type=int, default=424242)
    args = ap.parse_args()
    enable_compilation_cache()
    scene = glasspt.load_scene(ROOT / "scenes" / f"{args.scene}.toml")
    mats = MATERIALS[args.scene]
    target = make_target(scene, mats, args.size, args.target_spp, args.roi_target_spp, seed=args.target_seed)
    cfg = FitConfig()
    fit = [f"{m}.{f}" for m in mats for f in ("ior", "Kt")]
    st = prepare(scene, [View(None, target)], fit, None, None, cfg, args.size, args.size, None, None, None, print)
    model, theta, ids = st.model, st.theta0, st.data.ids
    sel = model.select_table(theta)
    plain = Renderer(scene, width=args.size, height=args.size)
    renders = {
        "fit's renders": lambda s: model.image(theta, sel, ids, s, 8192),
        "target's estimator": lambda s: np.asarray(plain.render_pixels_refill_jax(plain.materials, ids, 8192, s)),
    }
    tsum = st.data.target.sum(axis=0)
    for name, render in renders.items():
        a, b = render(11), render(12)
        rel = (a + b).sum(axis=0) / (2 * tsum) - 1
        se = np.abs(a.sum(axis=0) - b.sum(axis=0)) / (2 * tsum)  # half the halves' difference, per channel
        print(f"{name} vs target, relative per channel: "
              + ", ".join(f"{v:+.5f} (+- {e:.5f})" for v, e in zip(rel, se, strict=True)))
    data = st.data.with_weights(noise_weights(model, st.data, theta, 0, cfg.weight_renders, cfg.weight_spp))
    spp, _ = step_spp(model, cfg, cfg.ramp)
    _, jac, cross, _ = model.residual_jacobian(theta, sel, ids, data.target, data.w, (900, 901, 902), 64, 8192)
    a = jac.T @ jac
    for k in model.fd_steps:
        a[k, k] = cross[k]
    proj = np.linalg.solve(a, jac.T)
    steps = np.array([-proj @ ((model.image(theta, sel, ids, 300 + s, spp) - data.target) * data.w).reshape(-1)
                      for s in range(args.renders)])
    mean, se = steps.mean(axis=0), steps.std(axis=0, ddof=1) / np.sqrt(len(steps))
    print(f"Gauss-Newton step from the truth ({args.renders} renders of {spp} spp, Jacobian 8192 spp):")
    for n, m, e in zip(st.names, mean, se, strict=True):
        print(f"  {n}: {m:+.5f} +- {e:.5f}")


if __name__ == "__main__":
    main()
