"""Noise at equal time for the new lights, and the README's pictures of the two light scenes.

    python experiments/light_sampling_noise.py [--reps 8] [--spp 32] [--out docs/img]
        [--results results/light_sampling.json]

Two comparisons, each between two estimators of the same image, rendered R times with
independent seeds at the same spp:

- ``lamps_room`` (a ceiling panel of 12 emissive triangles and 100 small lamps of unequal
  power): next-event estimation choosing its light in proportion to power against choosing
  uniformly (``render.light_select``), both with the power heuristic;
- ``sky_glass`` (glass and a diffuse ground under the sun-and-sky map): importance sampling of
  the map (NEE by luminance x solid angle, power heuristic) against cosine sampling (BSDF
  sampling alone, which for the diffuse ground is the cosine-weighted hemisphere).

For each: the per-pixel variance of the luminance across the replicates, averaged over all
pixels and over the "lit" pixels only: those whose camera rays (32 per pixel) see no emitter
and no sky directly (found by a render with max_depth 0). Pixels that see a sub-pixel lamp or
the sky directly have the same noise under both estimators (same seeds, same camera rays) and,
for the lamps, far more of it (their antialiasing), so they would hide the difference. Render
time: per replicate, after compilation, in the same process. A variance ratio at
equal time is the ratio at equal spp times ``time_b / time_a``: how many times more time b
needs to reach a's noise. The replicates of a and b alternate (a, b, a, b, ...) so that load
from other processes on a shared machine falls on both alike, and the time ratio is the ratio
of their median replicate times. Writes the numbers to ``--results`` and the pictures
``sky_glass.png``, ``lamps_room.png`` (+ EXR) under ``--out``.
"""

from __future__ import annotations

import os

os.environ.setdefault("GLASSPT_JAX_CACHE", "off")  # report real compile times

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

import glasspt
from glasspt.integrator.render import Renderer
from glasspt.io import write_exr, write_png

ROOT = Path(__file__).resolve().parent.parent
LUM = np.array([0.2126, 0.7152, 0.0722])


def lit_pixels(scene, size: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: pixels none of whose 32 camera rays sees an emitter or the sky."""
    direct, _ = Renderer(scene, width=size[0], height=size[1], max_depth=0).render(32, seed=7)
    return np.max(direct, axis=-1) == 0.0


def _summary(imgs: list[np.ndarray], secs: list[float], lit: np.ndarray) -> dict:
    lum = np.stack(imgs) @ LUM
    var = lum.var(axis=0, ddof=1)
    return {"mean_pixel_variance": float(var.mean()), "lit_mean_pixel_variance": float(var[lit].mean()),
            "median_render_s": float(np.median(secs)), "image_mean": float(lum.mean())}


def compare(name: str, a: tuple[str, object, str], b: tuple[str, object, str], size, spp, reps, out) -> dict:
    lit = lit_pixels(a[1], size)
    res = {"scene": name, "size": list(size), "spp": spp, "replicates": reps,
           "lit_pixels": int(lit.sum()), "pixels": int(lit.size)}
    runs = {}
    for label, scene, mis in (a, b):
        r = Renderer(scene, width=size[0], height=size[1], mis=mis)
        r.render(spp, seed=999)  # compile outside the timing
        runs[label] = (r, [], [])
    for k in range(reps):
        for label in (a[0], b[0]):
            r, imgs, secs = runs[label]
            img, st = r.render(spp, seed=1000 + k)
            imgs.append(img)
            secs.append(st.render_s)
    for label in (a[0], b[0]):
        _, imgs, secs = runs[label]
        write_png(out / f"{name}_{label}_{spp}spp.png", imgs[0])
        res[label] = _summary(imgs, secs, lit)
    va, vb = res[a[0]], res[b[0]]
    res["time_ratio"] = vb["median_render_s"] / va["median_render_s"]
    for which in ("", "lit_"):
        ratio = vb[f"{which}mean_pixel_variance"] / va[f"{which}mean_pixel_variance"]
        res[f"{which}variance_ratio_equal_spp"] = ratio
        res[f"{which}variance_ratio_equal_time"] = ratio * res["time_ratio"]
    print(json.dumps(res), flush=True)
    return res


def picture(name: str, size: tuple[int, int], spp: int, out: Path) -> dict:
    scene = glasspt.load_scene(ROOT / "scenes" / f"{name}.toml")
    r = Renderer(scene, width=size[0], height=size[1])
    img, st = r.render(spp, 0)
    write_exr(out / f"{name}.exr", img)
    write_png(out / f"{name}.png", img)
    row = {"scene": name, "size": list(size), "spp": spp, "compile_s": round(st.compile_s, 1),
           "render_s": round(st.render_s, 1), "samples_per_s": round(st.samples_per_s)}
    print(json.dumps(row), flush=True)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=8)
    ap.add_argument("--spp", type=int, default=32)
    ap.add_argument("--picture-spp", type=int, default=128)
    ap.add_argument("--no-pictures", action="store_true", help="only the noise comparisons")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img", help="folder of the pictures")
    ap.add_argument("--results", type=Path, default=ROOT / "results" / "light_sampling.json",
                    help="the JSON of the numbers")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    a.results.parent.mkdir(parents=True, exist_ok=True)

    room = glasspt.load_scene(ROOT / "scenes" / "lamps_room.toml")
    uniform = replace(room, settings=replace(room.settings, light_select="uniform"))
    lamps = compare("lamps_room", ("power", room, "power"), ("uniform", uniform, "power"),
                    (64, 64), a.spp, a.reps, a.out)
    sky = glasspt.load_scene(ROOT / "scenes" / "sky_glass.toml")
    skyres = compare("sky_glass", ("importance", sky, "power"), ("cosine", sky, "bsdf"),
                     (96, 72), a.spp, a.reps, a.out)
    pics = [] if a.no_pictures else [picture("sky_glass", (256, 192), a.picture_spp, a.out),
                                     picture("lamps_room", (192, 192), a.picture_spp // 2, a.out)]
    a.results.write_text(json.dumps(
        {"lamps_room_power_vs_uniform": lamps, "sky_glass_importance_vs_cosine": skyres, "pictures": pics},
        indent=2) + "\n")


if __name__ == "__main__":
    main()
