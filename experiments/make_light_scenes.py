"""Write the bundled light scenes' assets: the procedural sky ``scenes/sky.exr`` and the
many-lights room ``scenes/lamps_room.toml`` (a ceiling panel of emissive triangles,
``scenes/ceiling_panel.obj``, and 100 small sphere lamps of unequal power).

    python experiments/make_light_scenes.py

Deterministic: the same files every run (the lamps' colours come from a fixed seed).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from glasspt.io import write_exr

SCENES = Path(__file__).resolve().parent.parent / "scenes"

SUN_ELEVATION_DEG = 35.0
SUN_AZIMUTH_DEG = 40.0  # phi of the map convention (0 = -z, 90 = +x)
SUN_RADIUS_DEG = 2.5  # a large sun (the real one is 0.27 deg), so a 128-row map resolves it
SUN_RADIANCE = np.array([1.0, 0.92, 0.8]) * 400.0


def sky_radiance(d: np.ndarray) -> np.ndarray:
    """Radiance (..., 3) of the procedural sky along map directions d (..., 3), +y up: a blue
    gradient from horizon to zenith, a glow and a disc for the sun, a dim brown ground."""
    y = d[..., 1]
    elev = np.clip(y, 0.0, 1.0)
    zenith = np.array([0.20, 0.38, 0.95])
    horizon = np.array([0.85, 0.90, 1.00])
    t = (1.0 - elev) ** 3
    sky = (zenith * (1.0 - t[..., None]) + horizon * t[..., None]) * 1.2
    e, a = math.radians(SUN_ELEVATION_DEG), math.radians(SUN_AZIMUTH_DEG)
    sun = np.array([math.cos(e) * math.sin(a), math.sin(e), -math.cos(e) * math.cos(a)])
    cos_to_sun = np.clip(d @ sun, -1.0, 1.0)
    angle = np.degrees(np.arccos(cos_to_sun))
    glow = 6.0 * np.exp(-angle / 6.0)[..., None] * np.array([1.0, 0.9, 0.7])
    disc = (angle <= SUN_RADIUS_DEG)[..., None] * SUN_RADIANCE
    ground = np.array([0.30, 0.24, 0.18]) * 0.6
    above = (y >= 0.0)[..., None]
    return np.where(above, sky + glow + disc, ground + 0.2 * glow)


def make_sky(height: int = 128, supersample: int = 4) -> np.ndarray:
    """(H, 2H, 3) equirectangular map of :func:`sky_radiance`, each texel the mean of
    supersample^2 directions spread over it (the convention of glasspt.lights.environment)."""
    w, s = 2 * height, supersample
    rows = (np.arange(height * s) + 0.5) / (height * s) * math.pi
    cols = -math.pi + (np.arange(w * s) + 0.5) / (w * s) * 2.0 * math.pi
    theta, phi = np.meshgrid(rows, cols, indexing="ij")
    d = np.stack([np.sin(theta) * np.sin(phi), np.cos(theta), -np.sin(theta) * np.cos(phi)], -1)
    rad = sky_radiance(d)
    return rad.reshape(height, s, w, s, 3).mean(axis=(1, 3)).astype(np.float32)


PANEL_OBJ = """# ceiling_panel.obj: a thin closed box, 0.6 x 0.02 x 0.6, centred at the origin (12 triangles)
v -0.3 -0.01 -0.3
v 0.3 -0.01 -0.3
v 0.3 -0.01 0.3
v -0.3 -0.01 0.3
v -0.3 0.01 -0.3
v 0.3 0.01 -0.3
v 0.3 0.01 0.3
v -0.3 0.01 0.3
f 1 2 3
f 1 3 4
f 5 8 7
f 5 7 6
f 1 5 6
f 1 6 2
f 2 6 7
f 2 7 3
f 3 7 8
f 3 8 4
f 4 8 5
f 4 5 1
"""


ROOM_HEAD = """# lamps_room.toml: a room lit by a ceiling panel of emissive triangles and 100 small lamps.
# Written by experiments/make_light_scenes.py (edit that script, not this file).
#
# The room of room.toml (x in [-1, 1], y in [0, 2], z in [-1, 1], open front), with a glass
# sphere and a diffuse sphere. The lamps hang in a garland along the back and side walls; their
# powers are log-uniform over a factor of 200, and together they give about as much light as the panel.

[film]
width = 128
height = 128

[camera]
eye = [0.0, 1.0, 3.4]
target = [0.0, 1.0, 0.0]
fov = 40.0

[render]
spp = 64
max_depth = 6
seed = 0

[materials.white]
Kd = 0.75

[materials.red]
Kd = [0.75, 0.10, 0.10]

[materials.green]
Kd = [0.12, 0.60, 0.12]

[materials.floor]
Kd = 0.5
Ks = 0.2
alpha = 100.0

[materials.glass]
Ks = 1.0
Kt = [0.95, 0.97, 1.0]
ior = 1.5
alpha = 1e4

[materials.blue_diffuse]
Kd = [0.15, 0.25, 0.70]

[materials.panel]
emission = 8.0

[[shapes]]
name = "floor"
type = "quad"
corner = [-1.0, 0.0, -1.0]
edge1 = [0.0, 0.0, 2.0]
edge2 = [2.0, 0.0, 0.0]
material = "floor"

[[shapes]]
name = "ceiling"
type = "quad"
corner = [-1.0, 2.0, -1.0]
edge1 = [2.0, 0.0, 0.0]
edge2 = [0.0, 0.0, 2.0]
material = "white"

[[shapes]]
name = "back wall"
type = "quad"
corner = [-1.0, 0.0, -1.0]
edge1 = [2.0, 0.0, 0.0]
edge2 = [0.0, 2.0, 0.0]
material = "white"

[[shapes]]
name = "left wall"
type = "quad"
corner = [-1.0, 0.0, -1.0]
edge1 = [0.0, 2.0, 0.0]
edge2 = [0.0, 0.0, 2.0]
material = "red"

[[shapes]]
name = "right wall"
type = "quad"
corner = [1.0, 0.0, -1.0]
edge1 = [0.0, 0.0, 2.0]
edge2 = [0.0, 2.0, 0.0]
material = "green"

[[shapes]]
name = "ceiling panel"       # 12 emissive triangles, light-sampled by power
type = "mesh"
file = "ceiling_panel.obj"
translate = [0.0, 1.97, -0.1]
normals = "face"
material = "panel"

[[shapes]]
name = "glass sphere"
type = "sphere"
center = [0.4, 0.3, 0.1]
radius = 0.3
material = "glass"

[[shapes]]
name = "diffuse sphere"
type = "sphere"
center = [-0.45, 0.25, -0.3]
radius = 0.25
material = "blue_diffuse"
"""


def lamp_positions(n: int) -> np.ndarray:
    """(n, 3) points of a sagging garland: left wall, back wall, right wall, 4 cm off the walls."""
    t = (np.arange(n) + 0.5) / n * 3.0  # 0..1 left wall (front to back), 1..2 back, 2..3 right
    out = np.zeros((n, 3))
    for k, tk in enumerate(t):
        seg, f = int(tk), tk - int(tk)
        sag = 1.55 - 0.25 * math.sin(math.pi * f)
        if seg == 0:
            out[k] = (-0.96, sag, 0.6 - 1.56 * f)
        elif seg == 1:
            out[k] = (-0.96 + 1.92 * f, sag, -0.96)
        else:
            out[k] = (0.96, sag, -0.96 + 1.56 * f)
    return out


def lamps_room(n: int = 100, seed: int = 7) -> str:
    rng = np.random.default_rng(seed)
    parts = [ROOM_HEAD]
    colours = np.array([[1.0, 0.75, 0.45], [1.0, 0.55, 0.35], [0.6, 0.8, 1.0], [1.0, 0.95, 0.8]])
    for k, p in enumerate(lamp_positions(n)):
        c = colours[k % len(colours)] * float(np.exp(rng.uniform(0.0, math.log(200.0))))
        parts.append(f"""
[materials.lamp{k}]
emission = [{c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}]

[[shapes]]
type = "sphere"
center = [{p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f}]
radius = 0.012
material = "lamp{k}"
""")
    return "".join(parts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=SCENES)
    a = ap.parse_args()
    write_exr(a.out / "sky.exr", make_sky(), extra_header={"glasspt_source": "experiments/make_light_scenes.py"})
    (a.out / "ceiling_panel.obj").write_text(PANEL_OBJ)
    (a.out / "lamps_room.toml").write_text(lamps_room())
    print(f"wrote {a.out / 'sky.exr'}, {a.out / 'ceiling_panel.obj'}, {a.out / 'lamps_room.toml'}")


if __name__ == "__main__":
    main()
