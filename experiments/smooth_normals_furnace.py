"""Energy of smooth-shaded glass in a white furnace: flat against smooth shading, both side rules.

    PYTHONPATH=. python experiments/smooth_normals_furnace.py [--subdivisions 1] [--size 64] [--spp 256]
                                                              [--replicates 4] [--mitsuba]

A non-absorbing (Kt = 1), near-smooth glass icosphere (ior 1.5, GGX a = 0.01, exact Fresnel)
under a constant white sky of radiance 1 and nothing else. A lossless surface in such a furnace
returns radiance 1 on every pixel: energy in equals energy out (the eta^2 of radiance-mode
transport cancels between entering and leaving). The icosphere is a low-polygon mesh (80 faces
at ``--subdivisions 1``) whose vertex normals are the sphere's radial directions, so its
interpolated shading normals disagree with the flat faces by up to about 20 degrees.

Variants: the same mesh flat shaded (the control: it must give 1 up to paths truncated at
``max_depth``), smooth shaded with glasspt's side rule (``side_normal = "geometric"``: the side
from the geometric normal, a direction on the wrong geometric side for its lobe dropped), smooth
shaded with Mitsuba 3's (``"shading"``: the shading normal alone), and with ``--mitsuba`` the
smooth mesh in Mitsuba 3 (``scalar_rgb``) through glasspt's translator. Reports, per variant,
the mean radiance over the pixels whose camera ray hits the glass, with its standard error
from the spread of the replicates' means, and writes results/smooth_normals_furnace.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import glasspt  # noqa: E402
from glasspt.integrator.render import Renderer, enable_compilation_cache  # noqa: E402

CACHE = ROOT / "experiments" / ".cache"
GGX_WIDTH = 0.01


def icosphere_obj(subdivisions: int) -> Path:
    """An icosphere of radius 1 as OBJ with its radial directions as vertex normals."""
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    v = np.asarray(mesh.vertices)
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    lines = [f"v {a:.9f} {b:.9f} {c:.9f}" for a, b, c in v]
    lines += [f"vn {a:.9f} {b:.9f} {c:.9f}" for a, b, c in n]
    lines += [f"f {i + 1}//{i + 1} {j + 1}//{j + 1} {k + 1}//{k + 1}" for i, j, k in np.asarray(mesh.faces)]
    path = CACHE / f"icosphere_{subdivisions}.obj"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def furnace_scene(obj: Path, normals: str, side_normal: str, size: int, max_depth: int) -> glasspt.Scene:
    from glasspt.reference.suite import phong_exponent
    from glasspt.scene.loader import parse_scene

    data = {
        "film": {"width": size, "height": size},
        "camera": {"eye": [0.0, 0.0, 3.2], "target": [0.0, 0.0, 0.0], "fov": 40.0},
        "render": {"max_depth": max_depth, "ndf": "ggx", "fresnel": "exact", "side_normal": side_normal},
        "environment": {"radiance": [1.0, 1.0, 1.0]},
        "materials": {"glass": {"Kd": 0.0, "Ks": 1.0, "alpha": phong_exponent(GGX_WIDTH), "Kt": 1.0, "ior": 1.5}},
        "shapes": [{"type": "mesh", "file": obj.name, "material": "glass", "normals": normals}],
    }
    return parse_scene(data, obj.parent / "furnace.toml")


def glass_mask(renderer: Renderer) -> np.ndarray:
    """(H, W) bool: the pixels whose every pilot camera ray hits the glass."""
    return renderer.touch_fraction([0], 16, seed=99) >= 1.0


def summarise(images: np.ndarray, mask: np.ndarray) -> dict:
    means = np.array([im[mask].mean() for im in images])  # replicate means over the glass pixels
    return {"mean": float(means.mean()), "stderr": float(means.std(ddof=1) / np.sqrt(len(means))),
            "replicate_means": means.tolist()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subdivisions", type=int, default=1)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--spp", type=int, default=256)
    ap.add_argument("--replicates", type=int, default=4)
    ap.add_argument("--max-depth", type=int, default=64)
    ap.add_argument("--mitsuba", action="store_true", help="also render the smooth mesh in Mitsuba 3")
    args = ap.parse_args()
    enable_compilation_cache()
    obj = icosphere_obj(args.subdivisions)
    variants = {"flat": ("face", "geometric"), "smooth, geometric side": ("vertex", "geometric"),
                "smooth, shading side": ("vertex", "shading")}
    mask = None
    rows = {}
    for name, (normals, side) in variants.items():
        scene = furnace_scene(obj, normals, side, args.size, args.max_depth)
        r = Renderer(scene)
        if mask is None:
            mask = glass_mask(r)
        images = np.stack([r.render(args.spp, seed=1 + k)[0] for k in range(args.replicates)])
        rows[name] = summarise(images.mean(axis=-1), mask)
        print(f"{name}: {rows[name]['mean']:.4f} +- {rows[name]['stderr']:.4f}", flush=True)
    if args.mitsuba:
        from glasspt.reference.mitsuba_render import render_mitsuba

        scene = furnace_scene(obj, "vertex", "shading", args.size, args.max_depth)
        m = render_mitsuba(scene, args.spp, args.replicates, first_seed=1000)
        rows["smooth, Mitsuba 3"] = summarise(m.images.mean(axis=-1), mask)
        print(f"smooth, Mitsuba 3: {rows['smooth, Mitsuba 3']['mean']:.4f} +- "
              f"{rows['smooth, Mitsuba 3']['stderr']:.4f}", flush=True)
    out = {**vars(args), "glass_pixels": int(mask.sum()), "faces": 20 * 4**args.subdivisions, "rows": rows}
    dest = ROOT / "results" / "smooth_normals_furnace.json"
    dest.write_text(json.dumps(out, indent=1))
    print("| variant | mean radiance on the glass pixels | loss |")
    print("|---|---|---|")
    for name, row in rows.items():
        print(f"| {name} | {row['mean']:.4f} +- {row['stderr']:.4f} | {100 * (1 - row['mean']):+.2f}% |")


if __name__ == "__main__":
    main()
