"""Recovery study: fit glass materials' (ior, Kt) from targets rendered with known values,
from the five fixed starts of every scene.

    python experiments/fit_recovery.py [--scene scene1|scene2|scene3] [--size 128]
                                       [--target-spp 1024] [--roi-target-spp N]
                                       [--starts 0,1,2,3,4] [--noise 0] [--noise-seed 1] [--seed 0]
                                       [--jacobian-fraction F] [--loop-start RESULTS.json]

``scene1`` fits the red sphere (ior 1.25, Kt (0.9, 0.1, 0.1)), ``scene2`` the pink bunny (ior
1.5, Kt (0.9, 0.1, 0.9)), ``scene3`` the pink bunny and the neutral sphere together (8
entries). Each start gives every fitted material's ior and Kt with ``--init``: (ior, Kt) =
(1.1, 0.2), (1.3, 0.9), (1.55, 0.57), (1.8, 0.35), (2.0, 0.95). The target is a
``--target-spp`` render of the scene at its own values whose pixels that see a fitted material
(in at least 20% of 64 pilot paths) are rendered again at ``--roi-target-spp``, so that the
target's own noise is small next to the fit's (:func:`make_target`; cached under
experiments/.cache). ``--noise`` adds Gaussian noise of that fraction of the target's mean
(the acceptance's 5% target; one draw from ``--noise-seed`` for every start), passed to the
fit as its ``target_noise``. Every progress line
of a fit (scan levels, loop steps) is printed behind the seconds since that fit began, so one
run also times the fit step by step.
``--jacobian-fraction`` sets the fit's setting of that name (default: FitConfig's); a run with
it writes its own file (``_jfF``), as does a run with ``--loop-start`` (``_loop``: each start's
loop alone, from the point where that start's loop began in the given results file, without
the global step), as does a run of fewer than the five starts (``_startsKL``,
the starts' digits) and one with another fit ``--seed`` than 0 (``_seedS``). Writes
results/fit_recovery_SCENE[_noisy][_jfF][_loop][_startsKL][_seedS].json and
prints the README table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import glasspt
from glasspt.integrator.render import Renderer, enable_compilation_cache

ROOT = Path(__file__).resolve().parent.parent
ROI_SPP_PER_RENDER = 4096
MATERIALS = {"scene1": ["glass_red"], "scene2": ["glass_pink"], "scene3": ["glass_pink", "glass_clear"]}
CACHE = ROOT / "experiments" / ".cache"
STARTS = [(1.1, 0.2), (1.3, 0.9), (1.55, 0.57), (1.8, 0.35), (2.0, 0.95)]
# The target's own noise must be small next to the fit's. On scene1 at 65536 ROI spp it was not:
# its standard error in Kt[0] and Kt[1] was 0.7 and 0.6 of the loop's (python
# experiments/fit_target_check.py, docs/fit_results.md), hence 4x there.
ROI_TARGET_SPP = {"scene1": 262144, "scene2": 65536, "scene3": 65536}


def make_target(scene, mats: list[str], size: int, spp: int, roi_spp: int, seed: int = 424242) -> np.ndarray:
    """(size, size, 3) target: ``spp`` everywhere, ``roi_spp`` on the pixels that see ``mats``,
    as the mean of independent ``ROI_SPP_PER_RENDER``-spp renders of those pixels."""
    key = f"{scene.path.stem}_{'+'.join(mats)}_{size}_{spp}_{roi_spp}_{seed}"
    cache = CACHE / f"target_{key}.npy"
    if cache.is_file():
        return np.load(cache)
    r = Renderer(scene, width=size, height=size)
    t0 = time.perf_counter()
    target, _ = r.render(spp, seed=seed)
    fitted = [scene.materials.index(m) for m in mats]
    roi = np.flatnonzero(r.touch_fraction(fitted, 64, seed=seed + 1).reshape(-1) >= 0.2)
    n = max(1, roi_spp // ROI_SPP_PER_RENDER)
    acc = np.zeros((roi.size, 3), np.float64)
    for i in range(n):
        acc += np.asarray(r.render_pixels_refill_jax(r.materials, roi, ROI_SPP_PER_RENDER, seed + 2 + i), np.float64)
        print(f"target: {(i + 1) * ROI_SPP_PER_RENDER} of {n * ROI_SPP_PER_RENDER} spp on {roi.size} pixels "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    flat = target.reshape(-1, 3).copy()
    flat[roi] = (acc / n).astype(np.float32)
    target = flat.reshape(target.shape)
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.save(cache, target)
    return target


def truth_of(scene, mats: list[str]) -> np.ndarray:
    m = scene.materials
    return np.concatenate([[m.ior[m.index(k)], *m.Kt[m.index(k)]] for k in mats])


def recovery_case(name: str, size: int, target_spp: int, roi_spp: int):
    """(scene, fitted materials, truth (P,), target (size, size, 3), fit entries) of scene
    ``name``: its target from :func:`make_target` (cached)."""
    scene = glasspt.load_scene(ROOT / "scenes" / f"{name}.toml")
    mats = MATERIALS[name]
    target = make_target(scene, mats, size, target_spp, roi_spp)
    return scene, mats, truth_of(scene, mats), target, [f"{m}.{f}" for m in mats for f in ("ior", "Kt")]


def start_init(mats: list[str], start: int) -> dict[str, float]:
    """The ``init`` of fixed start ``start`` (an index into :data:`STARTS`) for every material."""
    ior0, kt0 = STARTS[start]
    return {f"{m}.ior": ior0 for m in mats} | {f"{m}.Kt": kt0 for m in mats}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=sorted(MATERIALS), default="scene1")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--target-spp", type=int, default=1024)
    ap.add_argument("--roi-target-spp", type=int, default=None,
                    help="default per scene: ROI_TARGET_SPP")
    ap.add_argument("--starts", default="0,1,2,3,4", help="which of the five starts (comma-separated)")
    ap.add_argument("--noise", type=float, default=0.0)
    ap.add_argument("--noise-seed", type=int, default=1)
    ap.add_argument("--jacobian-fraction", type=float, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--loop-start", type=Path, default=None,
                    help="a results file of this script: run each start's loop alone from its loop_start there")
    args = ap.parse_args()
    enable_compilation_cache()

    if args.roi_target_spp is None:
        args.roi_target_spp = ROI_TARGET_SPP[args.scene]
    scene, mats, truth, target, fit = recovery_case(args.scene, args.size, args.target_spp, args.roi_target_spp)
    target_noise = None
    if args.noise > 0:
        rng = np.random.default_rng(args.noise_seed)
        sd = args.noise * float(target.mean())
        target = np.maximum(target + rng.normal(0.0, sd, target.shape), 0.0).astype(np.float32)
        target_noise = (0.0, sd * sd)  # known to the fit, as a camera's noise model would be
    loop_starts = {}
    if args.loop_start is not None:
        earlier = json.loads(args.loop_start.read_text())
        loop_starts = {tuple(r["start"]): r["loop_start"] for r in earlier["rows"]}
    rows = []
    for s in (int(x) for x in args.starts.split(",")):
        ior0, kt0 = STARTS[s]
        init = start_init(mats, s)
        settings = {} if args.jacobian_fraction is None else {"jacobian_fraction": args.jacobian_fraction}
        if args.loop_start is not None:
            begin = loop_starts[(ior0, kt0)]
            init = {f"{m}.{f}": begin[4 * i] if f == "ior" else begin[4 * i + 1:4 * i + 4]
                    for i, m in enumerate(mats) for f in ("ior", "Kt")}
            settings["global_step"] = False
        t0 = time.perf_counter()
        res = glasspt.fit(scene, target, fit, init=init, seed=args.seed, width=args.size, height=args.size, **settings,
                          target_noise=target_noise,
                          progress=lambda line, t0=t0: print(f"  [{time.perf_counter() - t0:7.1f} s] {line}",
                                                             flush=True))
        row = {"start": [ior0, kt0], "names": res.names, "value": res.value.tolist(), "stderr": res.stderr.tolist(),
               "error": (res.value - truth).tolist(), "z": ((res.value - truth) / res.stderr).tolist(),
               "stderr_iterates": res.extra["stderr_iterates"], "loop_start": res.start.tolist(),
               "steps": len(res.iterations), "paths": res.paths, "pixels": res.pixels_fitted,
               "scan_spp": {n: [lv["spp"] for lv in lvs] for n, lvs in res.scan.items()},
               "stop_reason": res.stop_reason, "stage_s": res.extra["stage_s"], "wall_s": time.perf_counter() - t0}
        rows.append(row)
        print(json.dumps(row), flush=True)
        if res.averaged_steps:  # the renders the estimate and its errors come from, for later study
            CACHE.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(CACHE / f"fit_recovery_{args.scene}_start{s}_steps.npz", **res.averaged_steps)
    settings_out = {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}
    out = {**settings_out, "materials": mats, "truth": truth.tolist(), "rows": rows}
    noisy = "" if args.noise <= 0 else "_noisy" if args.noise_seed == 1 else f"_noisy{args.noise_seed}"
    jf = "" if args.jacobian_fraction is None else f"_jf{args.jacobian_fraction:g}"
    jf += "" if args.loop_start is None else "_loop"
    all_five = sorted(args.starts.split(",")) == [str(k) for k in range(5)]
    some = "" if all_five else "_starts" + args.starts.replace(",", "")
    seed = "" if args.seed == 0 else f"_seed{args.seed}"
    dest = ROOT / "results" / f"fit_recovery_{args.scene}{noisy}{jf}{some}{seed}.json"
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(out, indent=1))
    print("| start (ior, Kt) | ior err | max Kt err | max abs z | steps | wall |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        e = np.array(r["error"])
        ior_err = e[0::4]
        kt_err = np.concatenate([e[i * 4 + 1:i * 4 + 4] for i in range(len(mats))])
        print(f"| ({r['start'][0]}, {r['start'][1]}) | {', '.join(f'{v:+.4f}' for v in ior_err)} | "
              f"{np.max(np.abs(kt_err)):.4f} | {np.max(np.abs(r['z'])):.1f} | {r['steps']} | {r['wall_s']:.0f} s |")


if __name__ == "__main__":
    main()
