"""Photographs as targets: a synthetic camera pipeline, then fits with gains and several views.

    python experiments/fit_photos.py [--scene scene1] [--size 128] [--views 3] [--starts 0,1,2,3,4]
                                     [--photons 10000] [--read-noise 0.002] [--variants gain,nogain,oneview]
                                     [--target-spp 1024] [--roi-target-spp 16384] [--json PATH]

The scene (its red sphere for scene1, its bunny for scene2) is rendered from ``--views``
cameras: the scene's own and others looking at the object from the side (:data:`CAMERAS`),
each a ``--target-spp`` render whose pixels that see the fitted material are rendered again at
``--roi-target-spp`` (cached under experiments/.cache). Each becomes a photograph: multiplied
by the per-channel gains :data:`GAINS` (exposure times white balance), given Poisson noise of
``--photons`` photons at a value of 1 and Gaussian read noise of ``--read-noise``, clipped at
1 and written as a 16-bit sRGB PNG with its camera file (experiments/.cache/photos_*).

Variants, each fitted from the fixed starts of :mod:`fit_recovery` with ``--fit-gain`` and the
camera's noise model (``target_noise = (1 / photons, read_noise^2)``):

- ``gain``: every view, the gains fitted (the acceptance: ior within 0.005, Kt within 0.01,
  gains within 1%);
- ``nogain``: every view, no gain (the gain is taken as 1): what ignoring exposure costs;
- ``oneview``: the scene's camera alone, the gains fitted.

Writes results/fit_photos_SCENE_VARIANTS.json (or ``--json PATH``) after every fit (a run over
some of the starts keeps the other starts' rows of an earlier run with the same settings), each
fit's averaged steps to experiments/.cache/fit_photos_*_steps.npz, and prints a table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from fit_recovery import STARTS

import glasspt
from glasspt.integrator.render import Renderer, enable_compilation_cache

ROOT = Path(__file__).resolve().parent.parent
CACHE = ROOT / "experiments" / ".cache"
MATERIALS = {"scene1": "glass_red", "scene2": "glass_pink"}
GAINS = (1.7, 1.4, 0.9)
# The side cameras (look-at, vertical fov in degrees): each sees the object before another part
# of the room than the scene's camera does.
CAMERAS = {
    "scene1": [{"eye": [0.9, 1.3, 3.0], "target": [0.25, 0.6, -0.15], "fov": 32.0},
               {"eye": [-0.7, 0.8, 3.1], "target": [0.3, 0.6, -0.15], "fov": 32.0}],
    "scene2": [{"eye": [0.9, 1.3, 3.0], "target": [0.0, 0.7, -0.2], "fov": 36.0},
               {"eye": [-0.8, 0.9, 3.1], "target": [0.0, 0.7, -0.2], "fov": 36.0}],
}
ROI_SPP_PER_RENDER = 4096
PHOTONS, READ_NOISE = 10000.0, 0.002  # the camera's defaults: photons at a value of 1, read noise


def camera_file(scene: str, k: int, cam: dict) -> Path:
    path = CACHE / f"photos_{scene}_camera{k}.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("[camera]\n" + "".join(f"{key} = {json.dumps(v)}\n" for key, v in cam.items()))
    return path


def clean_view(renderer: Renderer, material: int, spp: int, roi_spp: int, key: str, seed: int) -> np.ndarray:
    """(H, W, 3) render at the scene's values, its material's pixels at ``roi_spp`` (cached)."""
    cache = CACHE / f"photos_clean_{key}_{spp}_{roi_spp}_{seed}.npy"
    if cache.is_file():
        return np.load(cache)
    t0 = time.perf_counter()
    image, _ = renderer.render(spp, seed=seed)
    roi = np.flatnonzero(renderer.touch_fraction([material], 64, seed=seed + 1).reshape(-1) >= 0.2)
    n = max(1, roi_spp // ROI_SPP_PER_RENDER)
    acc = np.zeros((roi.size, 3), np.float64)
    for i in range(n):
        acc += np.asarray(renderer.render_pixels_refill_jax(renderer.materials, roi, ROI_SPP_PER_RENDER,
                                                            seed + 2 + i), np.float64)
    flat = image.reshape(-1, 3).copy()
    flat[roi] = (acc / n).astype(np.float32)
    image = flat.reshape(image.shape)
    print(f"clean view {key}: {roi.size} material pixels at {n * ROI_SPP_PER_RENDER} spp "
          f"({time.perf_counter() - t0:.0f} s)", flush=True)
    np.save(cache, image)
    return image


def photograph(clean: np.ndarray, photons: float, read_noise: float, seed: int) -> np.ndarray:
    """The camera: gain, Poisson photon noise and Gaussian read noise, clipped to [0, 1]."""
    rng = np.random.default_rng(seed)
    exposed = np.maximum(clean * np.asarray(GAINS), 0.0)
    counts = rng.poisson(exposed * photons)
    return np.clip(counts / photons + rng.normal(0.0, read_noise, clean.shape), 0.0, 1.0)


def photographs(scene, name: str, size: int, views: int, spp: int, roi_spp: int, photons: float,
                read_noise: float) -> tuple[list[Path | None], list[Path]]:
    """The ``views`` cameras (None: the scene's own, then camera files) and their photographs,
    written as 16-bit sRGB PNGs under experiments/.cache (their clean renders cached too)."""
    from glasspt.io.png import write_png16

    material = scene.materials.index(MATERIALS[name])
    base = Renderer(scene, width=size, height=size)
    cams: list[Path | None] = [None] + [camera_file(name, k, c) for k, c in enumerate(CAMERAS[name][:views - 1])]
    photos = []
    for k, cam in enumerate(cams):
        r = base if cam is None else base.with_cameras([glasspt.scene.load_camera(cam, scene.film)])
        clean = clean_view(r, material, spp, roi_spp, f"{name}_{size}_view{k}", 1000 + 17 * k)
        path = CACHE / f"photos_{name}_{size}_view{k}_{photons:g}_{read_noise:g}.png"
        write_png16(path, photograph(clean, photons, read_noise, 5000 + k))
        photos.append(path)
    return cams, photos


def write_results(dest: Path, out: dict) -> None:
    """Write ``out`` as JSON to ``dest`` atomically (after every fit, so a stopped run keeps its rows)."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(out, indent=1))
    tmp.replace(dest)


def kept_rows(dest: Path, args: argparse.Namespace) -> list[dict]:
    """The rows of an earlier run's ``dest`` with the same settings that this run does not redo
    (other starts): a run over some of the starts adds to the file instead of replacing it."""
    if not dest.is_file():
        return []
    old = json.loads(dest.read_text())
    same = all(old.get(k) == v for k, v in vars(args).items() if k not in ("starts", "json"))
    starts = [list(STARTS[int(x)]) for x in args.starts.split(",")]
    return [r for r in old["rows"] if r["start"] not in starts] if same else []


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=sorted(MATERIALS), default="scene1")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--starts", default="0,1,2,3,4")
    ap.add_argument("--photons", type=float, default=PHOTONS, help="photons at a value of 1 (after the gain)")
    ap.add_argument("--read-noise", type=float, default=READ_NOISE)
    ap.add_argument("--target-spp", type=int, default=1024)
    ap.add_argument("--roi-target-spp", type=int, default=16384)
    ap.add_argument("--variants", default="gain,nogain,oneview")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None,
                    help="results file (default results/fit_photos_SCENE_VARIANTS.json)")
    args = ap.parse_args()
    enable_compilation_cache()
    scene = glasspt.load_scene(ROOT / "scenes" / f"{args.scene}.toml")
    material = MATERIALS[args.scene]
    m = scene.materials
    truth = np.array([m.ior[m.index(material)], *m.Kt[m.index(material)]])
    cams, photos = photographs(scene, args.scene, args.size, args.views, args.target_spp, args.roi_target_spp,
                               args.photons, args.read_noise)
    noise = (1.0 / args.photons, args.read_noise**2)
    fit = [f"{material}.ior", f"{material}.Kt"]
    dest = args.json or ROOT / "results" / f"fit_photos_{args.scene}_{args.variants.replace(',', '+')}.json"
    rows = kept_rows(dest, args)
    for variant in args.variants.split(","):
        views = [glasspt.View(c, p, name=f"view{k}") for k, (c, p) in enumerate(zip(cams, photos, strict=True))][1:]
        if variant == "oneview":
            views = []
        for s in (int(x) for x in args.starts.split(",")):
            ior0, kt0 = STARTS[s]
            t0 = time.perf_counter()
            res = glasspt.fit(scene, photos[0], fit, views=views, fit_gain=variant != "nogain", target_noise=noise,
                              init={fit[0]: ior0, fit[1]: kt0}, seed=args.seed, width=args.size, height=args.size,
                              progress=lambda line: print("  " + line, flush=True))
            k_mat = len(res.names) - res.gain_entries
            err = res.value[:k_mat] - truth
            gains = res.gains
            row = {"variant": variant, "start": [ior0, kt0], "names": res.names, "value": res.value.tolist(),
                   "stderr": res.stderr.tolist(), "error": err.tolist(),
                   "z": (err / res.stderr[:k_mat]).tolist(),
                   "gain_rel_error": None if gains is None else (gains / np.asarray(GAINS) - 1.0).tolist(),
                   "targets_mean": res.extra["targets_mean"],
                   "pixels": res.pixels_fitted, "steps": len(res.iterations), "stop_reason": res.stop_reason,
                   "wall_s": time.perf_counter() - t0}
            rows.append(row)
            print(json.dumps(row), flush=True)
            if res.averaged_steps:  # the renders the estimate and its errors come from, for later study
                np.savez_compressed(CACHE / f"fit_photos_{args.scene}_{variant}_start{s}_seed{args.seed}_steps.npz",
                                    **res.averaged_steps)
            settings = {k: v for k, v in vars(args).items() if k != "json"}
            write_results(dest, {**settings, "gains": GAINS, "truth": truth.tolist(), "material": material,
                                 "rows": rows})
    print("| variant | start (ior, Kt) | ior err | max Kt err | max gain err | max abs z | wall |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        e = np.array(r["error"])
        g = "-" if r["gain_rel_error"] is None else f"{100 * np.max(np.abs(r['gain_rel_error'])):.2f}%"
        print(f"| {r['variant']} | ({r['start'][0]}, {r['start'][1]}) | {e[0]:+.4f} | {np.max(np.abs(e[1:])):.4f} | "
              f"{g} | {np.max(np.abs(r['z'])):.1f} | {r['wall_s']:.0f} s |")


if __name__ == "__main__":
    main()
