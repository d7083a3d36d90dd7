"""Where does a recovery target's loss put its minimum, and why? Three checks at the truth.

    python experiments/fit_target_check.py [--scene scene1] [--size 128] [--renders 4]
                                           [--roi-target-spp N] [--target-seed 424242]
                                           [--recipe-renders 24] [--json PATH]

For the cached target of experiments/fit_recovery.py (rendered there if missing; another
``--target-seed`` than the recovery study's 424242 gives an independent target, cached too), at
the scene's own values, on the fitted pixels, with the fit's inverse-variance weights and an
accurate Jacobian (8192 spp). Each check is a Gauss-Newton step: the move of the entries that
fitting one image to another would make.

1. **The fit's renders against the target's estimator**: ``--renders`` renders of 8192 spp by
   each (the fit's lane refill with albedo roulette and the lobe-choice table; the scene's own
   renderer), the step from the mean of one to the mean of the other, its standard error from
   the per-render steps. About 0 when the fit's model is the expectation of the target's
   estimator.
2. **The target against a fresh estimate of its expectation** (the mean of all 2 x
   ``--renders`` renders): where this target's own loss puts its minimum.
3. **The noise of step 2**, measured by the target's recipe: ``--recipe-renders`` more renders
   of the fitted pixels at ``ROI_SPP_PER_RENDER`` spp each, from other seeds, each one's step to
   the fresh mean. Their standard deviation s gives the target's own standard error (s over the
   square root of the target's number of such renders) and that of step 2, which also carries
   the fresh mean's noise: s sqrt(1 / n_target + ROI_SPP_PER_RENDER / (2 x renders x 8192)).
   Step 2 within about 2 of it: the target's minimum is off by the draws, not by a mismatch of
   the estimators.

Also the relative difference of each channel's sum (fit's renders, target's estimator) to the
target, as a coarser check.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from fit_recovery import MATERIALS, ROI_SPP_PER_RENDER, ROI_TARGET_SPP, make_target

import glasspt
from glasspt.integrator.render import Renderer, enable_compilation_cache
from glasspt.inverse.config import FitConfig
from glasspt.inverse.stages import prepare
from glasspt.inverse.views import View
from glasspt.inverse.weighting import noise_weights

ROOT = Path(__file__).resolve().parent.parent
SPP = 8192
RECIPE_SEED = 7_000_000  # the recipe's re-renders: seeds far from any target's


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=sorted(MATERIALS), default="scene1")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--target-spp", type=int, default=1024)
    ap.add_argument("--roi-target-spp", type=int, default=None, help="default: fit_recovery's for the scene")
    ap.add_argument("--renders", type=int, default=4)
    ap.add_argument("--recipe-renders", type=int, default=24)
    ap.add_argument("--target-seed", type=int, default=424242)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    if args.roi_target_spp is None:
        args.roi_target_spp = ROI_TARGET_SPP[args.scene]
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

    def estimator(pixel_ids, spp, seed):
        return np.asarray(plain.render_pixels_refill_jax(plain.materials, pixel_ids, spp, seed), np.float64)

    fits = np.array([model.image(theta, sel, ids, 1000 + s, SPP) for s in range(args.renders)], np.float64)
    ests = np.array([estimator(ids, SPP, 2000 + s) for s in range(args.renders)])
    data = st.data.with_weights(noise_weights(model, st.data, theta, 0, cfg.weight_renders, cfg.weight_spp))
    _, jac, cross, _ = model.residual_jacobian(theta, sel, ids, data.target, data.w, (900, 901, 902), 64, SPP)
    normal = jac.T @ jac
    for k in model.fd_steps:
        normal[k, k] = cross[k]
    proj = np.linalg.solve(normal, jac.T)

    def step(model_image, image):
        """The Gauss-Newton step that fits ``image`` from ``model_image`` (both (M, 3))."""
        return -proj @ ((model_image - image) * data.w).reshape(-1)

    tsum = st.data.target.sum(axis=0)
    sums = {name: (imgs.mean(axis=0).sum(axis=0) / tsum - 1).tolist()
            for name, imgs in (("fit's renders", fits), ("target's estimator", ests))}
    per = np.array([step(f, e) for f, e in zip(fits, ests, strict=True)])
    agree = per.mean(axis=0), per.std(axis=0, ddof=1) / np.sqrt(len(per))
    fresh = np.concatenate([fits, ests]).mean(axis=0)
    target_step = step(fresh, st.data.target)
    # A path's random numbers depend on its pixel and sample alone, so rendering only the fitted
    # pixels draws them as the recipe's renders of the whole ROI would.
    roi_n = max(1, args.roi_target_spp // ROI_SPP_PER_RENDER)
    recipe = np.array([step(fresh, estimator(ids, ROI_SPP_PER_RENDER, RECIPE_SEED + s))
                       for s in range(args.recipe_renders)])
    spread = recipe.std(axis=0, ddof=1)
    target_se = spread / np.sqrt(roi_n)
    step_se = spread * np.sqrt(1.0 / roi_n + ROI_SPP_PER_RENDER / (2 * args.renders * SPP))

    print(f"\n{args.scene}, target seed {args.target_seed}, {args.roi_target_spp} ROI spp; "
          f"Gauss-Newton steps (Jacobian {SPP} spp):")
    for name, rel in sums.items():
        print(f"  {name} vs target, relative per channel: " + ", ".join(f"{v:+.5f}" for v in rel))
    print("| entry | 1. fit's renders -> target's estimator | 2. fresh mean -> target | 3. the target's own s.e. | "
          "2 in units of its s.e. |")
    print("|---|---|---|---|---|")
    for i, n in enumerate(st.names):
        print(f"| {n} | {agree[0][i]:+.5f} +- {agree[1][i]:.5f} | {target_step[i]:+.5f} +- {step_se[i]:.5f} | "
              f"{target_se[i]:.5f} | {target_step[i] / step_se[i]:+.1f} |")
    if args.json:
        out = {"scene": args.scene, "target_seed": args.target_seed, "roi_target_spp": args.roi_target_spp,
               "renders": args.renders, "recipe_renders": args.recipe_renders, "names": st.names, "sums": sums,
               "estimators_step": agree[0].tolist(), "estimators_step_se": agree[1].tolist(),
               "target_step": target_step.tolist(), "target_step_se": step_se.tolist(), "target_se": target_se.tolist(),
               "recipe_spread": spread.tolist()}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
