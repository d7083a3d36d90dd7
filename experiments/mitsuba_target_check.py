"""Do glasspt and Mitsuba 3 render the same image of a close-up glass sphere? A Gauss-Newton check.

    python experiments/mitsuba_target_check.py [--case smooth_blue] [--size 128] [--renders 4]
                                               [--mitsuba-spp 1024] [--glasspt-spp 4096]
                                               [--jac-spp 2048] [--variant llvm_ad_rgb] [--json PATH]

For one case of experiments/fit_mitsuba_targets.py, at the truth, on the pixels the fit would
fit (chosen from a first Mitsuba render as the fit chooses them from its target), with the
fit's inverse-variance weights and a Jacobian of ``--jac-spp`` (the fit's own columns: Kt by
forward mode, ior by forward differences of 0.01): ``--renders`` independent Mitsuba renders
(seeds 100, 101, ...) and as many glasspt renders of those pixels (the scene's own renderer,
seeds 2000, ...). Each pair gives the Gauss-Newton step that fitting the Mitsuba image from
glasspt's would make; their mean is the move of the entries that a fit of a noise-free Mitsuba
target would show, and its standard error comes from the pairs' spread. Zero within that
error: the two renderers agree at the precision the fit can see. Also each channel's relative
difference of the sums over the pixels, and the same split into the sphere's inner disc and its
outer ring (where the refracted image bends most with ior).

With ``--target-spp N`` the check also takes fit_mitsuba_targets.py's own target of the case (one
Mitsuba render of N spp, seed 7, cached under experiments/.cache) and gives the step from the
mean of glasspt's renders to it: where that target's loss puts its minimum. Its standard error
is the per-pair steps' spread scaled to N spp (Mitsuba's noise is most of a pair's).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from fit_mitsuba_targets import COLOURS, case_of, target_of

from glasspt.integrator.render import Renderer, enable_compilation_cache
from glasspt.inverse.config import FitConfig
from glasspt.inverse.stages import prepare
from glasspt.inverse.views import View
from glasspt.inverse.weighting import noise_weights
from glasspt.reference.mitsuba_render import render_mitsuba

ROOT = Path(__file__).resolve().parent.parent


def jacobian(model, theta, ids, target, w, jac_spp: int) -> tuple[np.ndarray, np.ndarray]:
    """(K * C, P) the fit's Jacobian of the weighted residuals at ``theta``, ``model.pixels`` rows
    at a time, with each difference column's noise-free squared norm as its normal entry."""
    m, sel = model.pixels, model.select_table(theta)
    cols, normal_fd = [], np.zeros(theta.size)
    for a in range(0, ids.size, m):
        n = min(m, ids.size - a)
        def pad(x, a=a, n=n):
            return np.concatenate([x[a:a + n], np.repeat(x[a:a + 1], m - n, axis=0)])

        wb = pad(w)
        wb[n:] = 0.0
        _, jac, cross, _ = model.residual_jacobian(theta, sel, pad(ids), pad(target), wb, (900 + a, 901 + a, 902 + a),
                                                   64, jac_spp)
        cols.append(jac.reshape(m, -1, theta.size)[:n].reshape(-1, theta.size))
        normal_fd += cross
    jac = np.concatenate(cols)
    return jac, normal_fd


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="smooth_blue")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--renders", type=int, default=4)
    ap.add_argument("--mitsuba-spp", type=int, default=1024)
    ap.add_argument("--glasspt-spp", type=int, default=4096)
    ap.add_argument("--jac-spp", type=int, default=2048)
    ap.add_argument("--target-spp", type=int, default=None)
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    enable_compilation_cache()
    case, smooth = case_of(args.case)
    scene = case.scene()
    ior, kt = COLOURS[args.case.split("_")[1]]
    theta = np.array([ior, *kt])
    t0 = time.perf_counter()
    mit = render_mitsuba(scene, args.mitsuba_spp, args.renders, variant=args.variant, width=args.size,
                         height=args.size, smooth_dielectric=smooth, first_seed=100).images.astype(np.float64)
    print(f"{args.renders} Mitsuba renders of {args.mitsuba_spp} spp: {time.perf_counter() - t0:.0f} s", flush=True)
    cfg = FitConfig()
    st = prepare(scene, [View(None, mit[0].astype(np.float32))], ["glass.ior", "glass.Kt"], None, None, cfg,
                 args.size, args.size, None, None, None, print)
    model, ids = st.model, st.data.ids
    mit_rows = mit.reshape(args.renders, -1, 3)[:, ids]
    plain = Renderer(scene, width=args.size, height=args.size)
    t0 = time.perf_counter()
    ours = np.array([np.asarray(plain.render_pixels_refill_jax(plain.materials, ids, args.glasspt_spp, 2000 + s),
                                np.float64) for s in range(args.renders)])
    print(f"{args.renders} glasspt renders of {ids.size} pixels x {args.glasspt_spp} spp: "
          f"{time.perf_counter() - t0:.0f} s", flush=True)
    data = st.data.with_weights(noise_weights(model, st.data, theta, 0, cfg.weight_renders, cfg.weight_spp))
    jac, cross = jacobian(model, theta, ids, data.target, data.w, args.jac_spp)
    normal = jac.T @ jac
    for k in model.fd_steps:
        normal[k, k] = cross[k]
    proj = np.linalg.solve(normal, jac.T)
    per = np.array([-proj @ ((g - m) * data.w).reshape(-1) for g, m in zip(ours, mit_rows, strict=True)])
    step, se = per.mean(axis=0), per.std(axis=0, ddof=1) / np.sqrt(len(per))
    fit_target = None
    if args.target_spp:
        tgt = target_of(args.case, args.size, args.target_spp, args.variant).reshape(-1, 3)[ids].astype(np.float64)
        t_step = -proj @ ((ours.mean(axis=0) - tgt) * data.w).reshape(-1)
        t_se = per.std(axis=0, ddof=1) * np.sqrt(args.mitsuba_spp / args.target_spp + 1.0 / len(per))
        fit_target = (t_step, t_se)

    # Inner disc and outer ring of the sphere as seen: split the fitted pixels at the median
    # distance from their centroid.
    xy = np.stack([ids % args.size, ids // args.size], axis=1).astype(float)
    rad = np.linalg.norm(xy - xy.mean(axis=0), axis=1)
    parts = {"all": np.ones(ids.size, bool), "inner": rad <= np.median(rad), "outer": rad > np.median(rad)}
    rel = {}
    for name, sel in parts.items():
        diffs = ours[:, sel].sum(axis=1) / mit_rows[:, sel].sum(axis=1) - 1.0  # (renders, 3)
        rel[name] = (diffs.mean(axis=0).tolist(), (diffs.std(axis=0, ddof=1) / np.sqrt(len(diffs))).tolist())
    print(f"\n{args.case}: {ids.size} fitted pixels; Gauss-Newton step Mitsuba <- glasspt "
          f"(Jacobian {args.jac_spp} spp), mean of {args.renders} pairs:")
    print("| entry | truth | step | s.e. | step / s.e. |")
    print("|---|---|---|---|---|")
    for i, n in enumerate(st.names):
        print(f"| {n} | {theta[i]:g} | {step[i]:+.5f} | {se[i]:.5f} | {step[i] / se[i]:+.1f} |")
    if fit_target is not None:
        print(f"  the fit's target ({args.target_spp} spp, seed 7), step from glasspt's mean: "
              + ", ".join(f"{n} {a:+.5f} +- {b:.5f}" for n, a, b in zip(st.names, *fit_target, strict=True)))
    for name, (mean, err) in rel.items():
        print(f"  sums, {name} ({int(parts[name].sum())} px): glasspt / Mitsuba - 1 = "
              + ", ".join(f"{a:+.4f} +- {b:.4f}" for a, b in zip(mean, err, strict=True)))
    if args.json:
        out = {**{k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}, "names": st.names,
               "truth": theta.tolist(), "pixels": int(ids.size), "steps": per.tolist(), "step": step.tolist(),
               "step_se": se.tolist(), "relative_sums": rel,
               "fit_target_step": None if fit_target is None else fit_target[0].tolist(),
               "fit_target_step_se": None if fit_target is None else fit_target[1].tolist()}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
