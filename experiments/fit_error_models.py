"""Error models of the fit, compared on the coverage study's own fits (no refitting).

    python experiments/fit_error_models.py [--scene scene1]

Reads results/fit_coverage_SCENE.json and each fit's averaged renders
(experiments/.cache/fit_coverage_SCENE_steps.npz, written by experiments/fit_coverage.py) and
prints, per entry, the mean z^2 over the targets of three sandwich estimates of the estimate's
covariance: the fit's own (glasspt.inverse.errors: scores from each pixel's mean Jacobian over
the averaged steps), scores from each step's own Jacobian (it counts the Jacobian columns' noise
times the residuals', heavy-tailed for ior's difference column), and the two mixed (per-step
scores for the forward-mode columns only). Also the slope of each averaged step's target error
on its point's error (0 when a Gauss-Newton step contracts fully; the targets are recovered from
the running mean's points).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from glasspt.inverse import errors

ROOT = Path(__file__).resolve().parent.parent


def mixed_scores(steps: dict, value: np.ndarray, per_step: np.ndarray) -> np.ndarray:
    """(K, P) per-pixel scores: each step's own Jacobian for the entries ``per_step``, the
    pixel's mean Jacobian for the others (glasspt.inverse.errors.scores, whose residuals move
    to ``value`` along the pixel's noise-free curvature either way)."""
    count, r, jac = steps["count"], steps["r"], steps["jac"]
    n = count.shape[0]
    jac_mean = jac.sum(axis=0) / np.maximum(count.sum(axis=0), 1.0)[:, None, None]
    g_mean = errors.scores(steps, 1.0, value)
    own = np.einsum("ikcp,ikc->kp", jac, r) - np.einsum("kcp,kc->kp", jac_mean, r.sum(axis=0))
    g_step = g_mean + own / n
    return np.where(per_step[None, :], g_step, g_mean)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="scene1")
    args = ap.parse_args()
    res = json.loads((ROOT / "results" / f"fit_coverage_{args.scene}.json").read_text())
    data = np.load(ROOT / "experiments" / ".cache" / f"fit_coverage_{args.scene}_steps.npz")
    truth = np.array(res["truth"])
    names = res["summary"]["names"]
    fd = np.array([n.endswith(".ior") for n in names])
    models = ("fit's (mean Jacobian, leverage-corrected)", "mean Jacobian, no leverage correction",
              "per-step Jacobian", "mixed")
    z: dict[str, list] = {name: [] for name in models}
    var: dict[str, list] = {name: [] for name in models}
    errs = []
    x_err, t_err = [], []
    for t, row in enumerate(res["rows"]):
        steps = {k: data[f"target{t}_{k}"] for k in ("count", "r", "jac", "theta", "normal")}
        targets_mean = truth + np.array(row["error_targets_mean"])
        wide = np.full(truth.size, 1e6)
        value = errors.pool(steps, steps["count"].shape[1], targets_mean, -wide, wide).value
        err = value - truth
        errs.append(err)
        a_inv = np.linalg.pinv(errors.normal_matrix(steps, 1.0))
        g0 = errors.scores(steps, 1.0, value)
        g1 = g0 / (1.0 - errors.leverage(steps, a_inv))[:, None]
        covs = {models[0]: a_inv @ (g1.T @ g1) @ a_inv, models[1]: a_inv @ (g0.T @ g0) @ a_inv}
        for name, per_step in ((models[2], np.ones_like(fd)), (models[3], ~fd)):
            g = mixed_scores(steps, value, per_step)
            covs[name] = a_inv @ (g.T @ g) @ a_inv
        for name, cov in covs.items():
            z[name].append(err / np.sqrt(np.diag(cov)))
            var[name].append(np.diag(cov))
        th = steps["theta"]
        n = len(th)
        targets = np.array([th[j] + (j + 1) * (th[j + 1] - th[j]) for j in range(n - 1)])
        targets = np.vstack([targets, n * targets_mean - targets.sum(axis=0)])
        x_err.append(th - th.mean(axis=0))
        t_err.append(targets - targets.mean(axis=0))
    print(f"{len(res['rows'])} targets of {args.scene}; mean z^2 per entry (1 when calibrated, "
          f"s.d. about {np.sqrt(2 / len(res['rows'])):.2f})")
    print("| error model | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for name, zs in z.items():
        print(f"| {name} | " + " | ".join(f"{v:.2f}" for v in (np.array(zs) ** 2).mean(axis=0)) + " |")
    mse = (np.array(errs) ** 2).mean(axis=0)
    print("mean squared error over mean variance (1 when calibrated on average; the mean z^2 is also raised "
          "by the scatter of each fit's own variance):")
    for name in models:
        print(f"| {name} | " + " | ".join(f"{v:.2f}" for v in mse / np.mean(var[name], axis=0)) + " |")
    x, y = np.concatenate(x_err), np.concatenate(t_err)
    slopes = [np.polyfit(x[:, k], y[:, k], 1)[0] for k in range(len(names))]
    print("within-fit slope of a step's target on its point: " + ", ".join(f"{s:.2f}" for s in slopes))


if __name__ == "__main__":
    main()
