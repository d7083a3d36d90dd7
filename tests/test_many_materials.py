"""Scenes with more than 32 materials: which paths touch a material is kept per material, with no
cap (the path state once held a uint32 bitmask that folded materials 31 and up into one bit)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from glasspt.integrator.render import Renderer
from glasspt.inverse.pixels import fitted_pixels
from glasspt.params import parse_params
from glasspt.scene import parse_scene

N, COLS, PITCH = 40, 8, 10  # materials; grid columns; pixels per grid cell
GLASS = 35


def _wall_of_materials():
    """80x50 film looking straight at the plane z = 0, where one 7x7-pixel quad per material
    sits in a grid of 10x10-pixel cells (8 columns, 5 rows, material k in row k // 8, column
    k % 8), its edges half a pixel inside pixel boundaries; material 35 is glass. Nothing else:
    a ray that leaves the plane never meets another quad (they are coplanar), so only camera
    rays touch a material and each pixel's fraction is 1 inside a quad and 0 away from it."""
    px = 0.025  # scene units per pixel at z = 0
    w, h = COLS * PITCH, (N // COLS) * PITCH
    mats = {f"m{k:02d}": {"Kd": 0.5} for k in range(N)}
    mats[f"m{GLASS}"] = {"Kd": 0.0, "Ks": 1.0, "Kt": [0.9, 0.8, 0.7], "ior": 1.5, "alpha": 1e4}
    shapes = []
    for k in range(N):
        x0 = -w / 2 * px + (PITCH * (k % COLS) + 1.5) * px
        y_top = h / 2 * px - (PITCH * (k // COLS) + 1.5) * px
        shapes.append({"type": "quad", "corner": [x0, y_top - 7 * px, 0.0], "edge1": [7 * px, 0.0, 0.0],
                       "edge2": [0.0, 7 * px, 0.0], "material": f"m{k:02d}"})
    fov = math.degrees(2.0 * math.atan(h / 2 * px / 3.0))
    return parse_scene({"film": {"width": w, "height": h},
                        "camera": {"eye": [0, 0, 3.0], "target": [0, 0, 0], "fov": fov},
                        "render": {"spp": 4, "max_depth": 2}, "materials": mats, "shapes": shapes})


def _cell_pixels(k: int, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) bool: the pixels inside material k's quad, and those that overlap it at all."""
    col, row = PITCH * (k % COLS), PITCH * (k // COLS)
    inside, overlap = np.zeros((h, w), bool), np.zeros((h, w), bool)
    inside[row + 2:row + 8, col + 2:col + 8] = True
    overlap[row + 1:row + 9, col + 1:col + 9] = True
    return inside, overlap


@pytest.fixture(scope="module")
def renderer():
    scene = _wall_of_materials()
    assert len(scene.materials.names) == N and scene.materials.index(f"m{GLASS}") == GLASS
    return Renderer(scene)


def test_touch_fraction_finds_the_pixels_of_material_35(renderer):
    w, h = renderer.width, renderer.height
    for k in (GLASS, 31, 39, 0):
        frac = renderer.touch_fraction([k], 4, seed=3)
        inside, overlap = _cell_pixels(k, w, h)
        assert np.all(frac[inside] == 1.0), k
        assert np.all(frac[~overlap] == 0.0), k  # 31 and 39 do not see 35's pixels, nor it theirs
    both = renderer.touch_fraction([31, GLASS], 4, seed=3)
    assert np.all(both[_cell_pixels(31, w, h)[0] | _cell_pixels(GLASS, w, h)[0]] == 1.0)
    assert np.all(renderer.touch_fraction([], 4, seed=3) == 0.0)


def test_fitted_pixels_of_material_35(renderer):
    params = parse_params([f"m{GLASS}.ior", f"m{GLASS}.Kt"], renderer.scene.materials)
    ids = fitted_pixels(renderer, params, roi_threshold=0.5, pilot_spp=4, seed=3)
    inside, overlap = _cell_pixels(GLASS, renderer.width, renderer.height)
    got = np.zeros(renderer.npix, bool)
    got[ids] = True
    got = got.reshape(inside.shape)
    assert np.all(got[inside]) and not np.any(got[~overlap])


def test_touch_fraction_checks_its_materials(renderer):
    with pytest.raises(TypeError, match="not an int"):
        renderer.touch_fraction(1 << 3, 4)  # the old bitmask form
    with pytest.raises(ValueError, match=r"\[0, 40\)"):
        renderer.touch_fraction([40], 4)
