"""Render the README's pictures: the room, the bunny room and the seed's three glass scenes, plus
scene1 under the balance and the power heuristic at equal spp with a number for the difference.

    python experiments/render_seed_scenes.py [--size 256] [--spp 256] [--mesh-size 96]
        [--mesh-spp 16] [--out docs/img] [--results results/render_seed_scenes.json]

The MIS comparison renders scene1 with both heuristics at the same spp and seeds, R times each
(independent seeds), and reports, per heuristic: the mean per-pixel variance across the
replicates (lower is better) and the firefly count, the number of pixels brighter than 4x the
median of the same pixel over all renders of both heuristics. The pictures and EXRs go under
``--out``, the numbers (each render's settings and time, the MIS comparison) to ``--results``.
"""

from __future__ import annotations

import os

os.environ.setdefault("GLASSPT_JAX_CACHE", "off")  # report real compile times

import argparse
import json
import time
from pathlib import Path

import numpy as np

import glasspt
from glasspt.integrator.render import Renderer
from glasspt.io import write_exr, write_png

ROOT = Path(__file__).resolve().parent.parent


def render_one(name: str, size: int, spp: int, out: Path, mis: str | None = None, seed: int = 0) -> dict:
    scene = glasspt.load_scene(ROOT / "scenes" / f"{name}.toml")
    r = Renderer(scene, width=size, height=size, mis=mis)
    img, st = r.render(spp, seed)
    tag = name if mis is None else f"{name}_{mis}"
    write_exr(out / f"{tag}.exr", img)
    write_png(out / f"{tag}.png", img)
    row = {"scene": name, "mis": r.cfg.mis, "size": size, "spp": spp, "depth": r.cfg.max_depth,
           "backend": r.backend_name, "compile_s": round(st.compile_s, 1),
           "render_s": round(st.render_s, 1), "samples_per_s": round(st.samples_per_s)}
    print(json.dumps(row), flush=True)
    return row


def mis_comparison(size: int, spp: int, reps: int, out: Path) -> dict:
    scene = glasspt.load_scene(ROOT / "scenes" / "scene1.toml")
    imgs = {}
    for mis in ("balance", "power"):
        r = Renderer(scene, width=size, height=size, mis=mis)
        imgs[mis] = np.stack([r.render(spp, 1000 + k)[0] for k in range(reps)])
        write_png(out / f"scene1_{mis}_{spp}spp.png", imgs[mis][0])
    lum = {k: v @ np.array([0.2126, 0.7152, 0.0722]) for k, v in imgs.items()}
    median = np.median(np.concatenate([lum["balance"], lum["power"]]), axis=0)
    res = {"size": size, "spp": spp, "replicates": reps}
    for mis, L in lum.items():
        res[f"{mis}_mean_pixel_variance"] = float(L.var(axis=0, ddof=1).mean())
        res[f"{mis}_fireflies_per_image"] = float((L > 4 * median[None] + 1e-3).sum() / reps)
        res[f"{mis}_image_mean"] = float(L.mean())
    res["variance_ratio_balance_over_power"] = res["balance_mean_pixel_variance"] / res["power_mean_pixel_variance"]
    print(json.dumps(res), flush=True)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--spp", type=int, default=256)
    ap.add_argument("--mesh-size", type=int, default=96, help="film size for scenes with meshes")
    ap.add_argument("--mesh-spp", type=int, default=16, help="spp for scenes with meshes")
    ap.add_argument("--mis-spp", type=int, default=32)
    ap.add_argument("--mis-reps", type=int, default=4)
    ap.add_argument("--scenes", default="room,bunny_room,scene1,scene2,scene3")
    ap.add_argument("--out", default=str(ROOT / "docs" / "img"), help="folder of the pictures and EXRs")
    ap.add_argument("--results", default=str(ROOT / "results" / "render_seed_scenes.json"),
                    help="the JSON of the numbers")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = Path(args.results)
    results.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    rows = []
    for n in (n for n in args.scenes.split(",") if n):
        has_mesh = len(glasspt.load_scene(ROOT / "scenes" / f"{n}.toml").triangles.material) > 0
        size, spp = (args.mesh_size, args.mesh_spp) if has_mesh else (args.size, args.spp)
        rows.append(render_one(n, size, spp, out))
    mis = mis_comparison(args.size // 2, args.mis_spp, args.mis_reps, out)
    results.write_text(json.dumps({"renders": rows, "mis": mis}, indent=2))
    print(f"done in {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
