"""Pinhole camera rays with a box pixel filter."""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..mathutil import normalize
from ..scene.types import Camera


class CameraFrame(NamedTuple):
    """Precomputed camera basis: ``right``/``up`` are scaled to the image-plane half extents."""

    eye: Array  # (3,)
    forward: Array  # (3,) unit, toward the target
    right: Array  # (3,) tan(fov/2) * aspect * unit right
    up: Array  # (3,) tan(fov/2) * unit up


def camera_frame(cam: Camera, width: int, height: int) -> CameraFrame:
    eye = np.asarray(cam.eye, np.float64)
    fwd = np.asarray(cam.target, np.float64) - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, np.asarray(cam.up, np.float64))
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    half = math.tan(math.radians(cam.fov) / 2.0)
    aspect = width / height
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return CameraFrame(f32(eye), f32(fwd), f32(right * half * aspect), f32(up * half))


def primary_ray(frame: CameraFrame, px: Array, py: Array, jitter: Array, width: int, height: int):
    """Ray through pixel (px, py) (row 0 at the top) at sub-pixel offset ``jitter`` in [0,1)^2."""
    sx = 2.0 * (px.astype(jnp.float32) + jitter[0]) / width - 1.0
    sy = 1.0 - 2.0 * (py.astype(jnp.float32) + jitter[1]) / height
    d = normalize(frame.forward + sx * frame.right + sy * frame.up)
    return frame.eye, d


def view_ray(frame: CameraFrame, pixel: Array, jitter: Array, width: int, height: int):
    """Ray of the flat pixel id ``pixel`` at sub-pixel offset ``jitter``.

    ``frame`` is one camera's frame (``pixel = y * width + x``) or the frames of V views
    stacked along a leading axis (:meth:`glasspt.integrator.render.Renderer.with_cameras`):
    then ``pixel = v * width * height + y * width + x`` is pixel (x, y) of view v."""
    if frame.eye.ndim == 1:
        return primary_ray(frame, pixel % width, pixel // width, jitter, width, height)
    npix = width * height
    view = jax.tree_util.tree_map(lambda a: a[pixel // npix], frame)
    local = pixel % npix
    return primary_ray(view, local % width, local // width, jitter, width, height)
