"""A small scene file (a floor, a glass sphere, a light, and optionally a mesh of 80 triangles:
above brute force's 64, so "auto" picks Embree), written into a test's folder for the CLI and
subprocess tests of progressive, multi-device and multi-process rendering."""

from __future__ import annotations

from pathlib import Path

import trimesh

SCENE = """
[film]
width = 16
height = 16

[camera]
eye = [0.0, 1.0, 3.4]
target = [0.0, 0.8, 0.0]
fov = 40.0

[render]
spp = 8
max_depth = 6
seed = 3

[materials.white]
Kd = 0.7
[materials.glass]
Ks = 1.0
Kt = [0.9, 0.6, 0.5]
ior = 1.4
alpha = 300.0
[materials.light]
emission = 12.0

[[shapes]]
type = "quad"
corner = [-1.0, 0.0, -1.0]
edge1 = [0.0, 0.0, 2.0]
edge2 = [2.0, 0.0, 0.0]
material = "white"

[[shapes]]
type = "sphere"
center = [0.35, 0.3, 0.1]
radius = 0.3
material = "glass"

[[shapes]]
type = "sphere"
center = [0.0, 2.2, 0.5]
radius = 0.4
material = "light"
"""

MESH = """
[[shapes]]
type = "mesh"
file = "ico.obj"
scale = 0.35
translate = [-0.3, 0.4, 0.0]
material = "white"
"""


def write_scale_scene(folder: Path, mesh: bool = False) -> Path:
    """Write ``scene.toml`` (and with ``mesh``, its ``ico.obj``) into ``folder``; returns its path."""
    if mesh:
        trimesh.creation.icosphere(subdivisions=1).export(folder / "ico.obj")
    path = folder / "scene.toml"
    path.write_text(SCENE + (MESH if mesh else ""))
    return path
