"""What the pooled estimate of a fit stands on: its normal matrix two ways, leverages, scores.

    python experiments/fit_pool_diagnostics.py STEPS.npz [--truth 1.5,0.9,...]

``STEPS.npz`` holds a fit's averaged steps (``FitResult.averaged_steps``, which
``experiments/fit_recovery.py`` saves as ``experiments/.cache/fit_recovery_SCENE_startK_steps.npz``).
Printed per entry: the noise-free normal matrix's diagonal as :func:`glasspt.inverse.errors.pool`
reads it (per pixel, products over every pair of its renders that share no seed) and as the
steps' own normal matrices give it (each step's difference diagonals from its halves' cross
products), the steps' raw squared column norms (signal and noise), how many steps drew each
pixel, the largest leverages, and the estimate and standard errors with either normal matrix,
next to the mean of the steps' points. Where the two normal matrices disagree by more than
their noise, the pooled estimate and its errors rest on too few independent pairs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from glasspt.inverse import errors  # noqa: E402


def load_steps(path) -> dict:
    """A fit's averaged steps as :func:`glasspt.inverse.errors.pool` reads them, from a saved npz."""
    z = np.load(path)
    return {k: z[k] for k in ("count", "r", "jac", "theta", "normal", "jac2", "fd") if k in z}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("steps")
    ap.add_argument("--truth", help="comma-separated true values, to print errors")
    args = ap.parse_args()
    steps = load_steps(args.steps)
    n, k = steps["count"].shape
    share = k / int(steps["count"][0].sum())
    drawn = steps["count"].sum(axis=0).astype(int)
    print(f"{n} averaged steps, {k} pixels, {int(steps['count'][0].sum())} drawn per step; "
          f"pixels drawn 0, 1, 2, ... times: {np.bincount(drawn).tolist()}")
    normals = errors.pixel_normals(steps)
    a_pool = errors.normal_matrix(steps, share, normals)
    a_steps = steps["normal"].mean(axis=0) * share
    raw = (steps["jac"] ** 2).sum(axis=(1, 2)).mean(axis=0) * share
    print("entry | diag A, as pooled | diag A, steps' own (halves) | raw |J|^2 (signal + noise)")
    for p in range(a_pool.shape[0]):
        print(f"{p} | {a_pool[p, p]:.4g} | {a_steps[p, p]:.4g} | {raw[p]:.4g}")
    mean = steps["theta"].mean(axis=0)
    truth = None if args.truth is None else np.array([float(x) for x in args.truth.split(",")])
    for name, a in (("as pooled", a_pool), ("steps' own", a_steps)):
        a_inv = np.linalg.pinv(a)
        value = mean - a_inv @ errors.scores(steps, share, mean, normals).sum(axis=0)
        lev = errors.leverage(steps, a_inv, normals)
        g = errors.scores(steps, share, value, normals) / (1.0 - lev)[:, None]
        se = np.sqrt(np.maximum(np.diag(a_inv @ (g.T @ g) @ a_inv), 0.0))
        top = np.sort((a_inv @ g.T)[0] ** 2)[::-1]
        print(f"A from {name}: largest leverage {lev.max():.3f}, their sum {lev.sum():.1f} "
              f"(about {mean.size}, the entries, if right); entry 0's variance from its top 10 pixels "
              f"{top[:10].sum() / top.sum():.2f}")
        print("  value", np.round(value, 4).tolist())
        print("  s.e.  ", np.round(se, 4).tolist())
        if truth is not None:
            print("  error", np.round(value - truth, 4).tolist())
    print("mean of the steps' points", np.round(mean, 4).tolist())


if __name__ == "__main__":
    main()
