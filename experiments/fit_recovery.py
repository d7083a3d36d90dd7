"""Recovery study: fit a glass material's (ior, Kt) from targets rendered with known values.

    python experiments/fit_recovery.py [--scene scene1] [--size 128] [--spp 32]
                                       [--polish-spp 8192] [--target-spp 1024]
                                       [--roi-target-spp 65536] [--starts 3] [--noise 0.05]
                                       [--scan-points 16] [--scan-spp N]

``--scene scene1`` fits the red sphere (ior 1.25, Kt (0.9, 0.1, 0.1)), ``scene2`` the bunny
(ior 1.5, Kt (0.9, 0.1, 0.9)). The target is a ``--target-spp`` render of the scene at its own
values whose pixels that see the material (in at least 20% of 64 pilot paths: every pixel a fit
uses) are rendered again at ``--roi-target-spp``, so that the target's own noise is small next
to the fit's (:func:`make_target`; cached under experiments/.cache). Each fit starts from one of ``--starts`` guesses spread over ior in [1.1, 2.0] and Kt in
[0.2, 0.95] (the ior guess does not change the scan, which always covers (1, 3); the Kt guess
is where the solve starts). The same fits are repeated on the target with Gaussian noise of
standard deviation ``--noise`` times the target's mean added (``--noise 0``: none). Writes
docs/img/fit_recovery_SCENE.json and prints the table for the README.
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from pathlib import Path

import numpy as np

import glasspt
from glasspt.integrator.render import Renderer

ROOT = Path(__file__).resolve().parent.parent
ROI_SPP_PER_RENDER = 4096
MATERIAL = {"scene1": "glass_red", "scene2": "glass_pink"}


def starts(n: int) -> list[tuple[float, float]]:
    """``n`` guesses (ior, Kt) spread evenly over ior in [1.1, 2.0] and Kt in [0.2, 0.95]."""
    return list(zip(np.linspace(1.1, 2.0, n).tolist(), np.linspace(0.2, 0.95, n).tolist()))


def with_ior(scene, mat: str, ior: float):
    """A copy of ``scene`` whose material ``mat`` has index ``ior``: the fit's starting ior (an
    ``--init`` ior would not be scanned), where its Kt prefit runs."""
    guess = copy.deepcopy(scene)
    guess.materials.ior[guess.materials.index(mat)] = ior
    return guess


def make_target(scene, mat: str, size: int, spp: int, roi_spp: int, seed: int = 424242) -> np.ndarray:
    """(size, size, 3) target: ``spp`` everywhere, ``roi_spp`` on the pixels that see ``mat``,
    as the mean of independent ``ROI_SPP_PER_RENDER``-spp renders of those pixels."""
    key = f"{scene.path.stem}_{mat}_{size}_{spp}_{roi_spp}_{seed}"
    cache = ROOT / "experiments" / ".cache" / f"target_{key}.npy"
    if cache.is_file():
        return np.load(cache)
    r = Renderer(scene, width=size, height=size)
    t0 = time.perf_counter()
    target, _ = r.render(spp, seed=seed)
    index = scene.materials.index(mat)
    roi = np.flatnonzero(r.touch_fraction(1 << index, 64, seed=seed + 1).reshape(-1) >= 0.2)
    n = max(1, roi_spp // ROI_SPP_PER_RENDER)
    acc = np.zeros((roi.size, 3), np.float64)
    for i in range(n):
        acc += np.asarray(r.render_pixels_jax(r.materials, roi, ROI_SPP_PER_RENDER, seed + 2 + i), np.float64)
        print(f"target: {(i + 1) * ROI_SPP_PER_RENDER} of {n * ROI_SPP_PER_RENDER} spp on {roi.size} pixels "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    flat = target.reshape(-1, 3).copy()
    flat[roi] = (acc / n).astype(np.float32)
    target = flat.reshape(target.shape)
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.save(cache, target)
    return target


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=sorted(MATERIAL), default="scene1")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--spp", type=int, default=32)
    ap.add_argument("--polish-spp", type=int, default=8192)
    ap.add_argument("--target-spp", type=int, default=1024)
    ap.add_argument("--roi-target-spp", type=int, default=65536)
    ap.add_argument("--starts", type=int, default=3)
    ap.add_argument("--noise", type=float, default=0.05)
    ap.add_argument("--scan-points", type=int, default=16, help="points of the coarse ior scan")
    ap.add_argument("--scan-spp", type=int, help="spp of the coarse ior scan (default --spp)")
    args = ap.parse_args()

    scene = glasspt.load_scene(ROOT / "scenes" / f"{args.scene}.toml")
    mat = MATERIAL[args.scene]
    truth = np.array([scene.materials.ior[scene.materials.index(mat)], *scene.materials.Kt[scene.materials.index(mat)]])
    target = make_target(scene, mat, args.size, args.target_spp, args.roi_target_spp)
    noisy = target + np.random.default_rng(1).normal(0.0, args.noise * float(target.mean()), target.shape)
    noisy = np.maximum(noisy, 0.0).astype(np.float32)
    rows = []
    for label, tgt in (("clean", target), ("noisy", noisy))[:2 if args.noise > 0 else 1]:
        for ior0, kt0 in starts(args.starts):
            t0 = time.perf_counter()
            res = glasspt.fit(with_ior(scene, mat, ior0), tgt, [f"{mat}.ior", f"{mat}.Kt"], init={f"{mat}.Kt": kt0},
                              spp=args.spp, polish_spp=args.polish_spp, seed=0, scan_points=args.scan_points,
                              scan_spp=args.scan_spp,
                              width=args.size, height=args.size)
            row = {"target": label, "start_ior": ior0, "start_kt": kt0, "value": res.value.tolist(),
                   "stderr": res.stderr.tolist(), "error": (res.value - truth).tolist(),
                   "stderr_polish_seeds": res.extra.get("stderr_polish_seeds"),
                   "steps": len(res.iterations), "renders": res.renders, "jacobians": res.jacobians,
                   "pixels": res.pixels_fitted, "wall_s": time.perf_counter() - t0}
            rows.append(row)
            print(json.dumps(row), flush=True)
    out = {**vars(args), "material": mat, "truth": truth.tolist(), "rows": rows}
    (ROOT / "docs" / "img").mkdir(parents=True, exist_ok=True)
    (ROOT / "docs" / "img" / f"fit_recovery_{args.scene}.json").write_text(json.dumps(out, indent=1))
    print("| target | start Kt | ior | Kt | ior err | max Kt err | s.e. (ior, Kt) | steps | renders + Jacobians | wall |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        v, e, s = np.array(r["value"]), np.array(r["error"]), np.array(r["stderr"])
        print(f"| {r['target']} | {r['start_kt']:.2f} | {v[0]:.4f} | ({v[1]:.3f}, {v[2]:.3f}, {v[3]:.3f}) | "
              f"{e[0]:+.4f} | {np.max(np.abs(e[1:])):.3f} | ({s[0]:.4f}, {s[1]:.3f}, {s[2]:.3f}, {s[3]:.3f}) | "
              f"{r['steps']} | {r['renders']} + {r['jacobians']} | {r['wall_s']:.0f} s |")


if __name__ == "__main__":
    main()
