"""Pinhole camera rays with a box pixel filter: the device side of the camera model of
:mod:`glasspt.scene.camera` (OpenCV's conventions, optional Brown-Conrady distortion).

Both forms of :class:`~glasspt.scene.types.Camera` (look-at and calibrated) become the same
:class:`CameraFrame`, so there is one primary-ray code path. :func:`project` (host side, numpy)
is the forward projection that :func:`primary_ray` inverts.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..mathutil import normalize
from ..scene.camera import UNDISTORT_ITERATIONS, camera_model, newton_step, project
from ..scene.types import Camera

__all__ = ["CameraFrame", "camera_frame", "primary_ray", "project", "undistort"]


class CameraFrame(NamedTuple):
    """A camera at one film size, float32 device arrays only (frames of several views stack
    along a leading axis). OpenCV's conventions (see :mod:`glasspt.scene.camera`)."""

    origin: Array  # (3,) the camera's centre, world coordinates
    rotation: Array  # (3, 3) camera-to-world: columns the camera's x (right), y (down), z (forward)
    intrinsics: Array  # (4,) fx, fy, cx, cy in pixels of the film the frame was made for
    distortion: Array  # (5,) k1, k2, p1, p2, k3 (zeros: none)


def camera_frame(cam: Camera, width: int, height: int) -> CameraFrame:
    """The frame of ``cam`` on a ``width`` x ``height`` film."""
    m = camera_model(cam, width, height)
    f32 = lambda a: jnp.asarray(np.asarray(a, np.float64), jnp.float32)  # noqa: E731
    return CameraFrame(f32(m.pose[:3, 3]), f32(m.pose[:3, :3]), f32([m.fx, m.fy, m.cx, m.cy]), f32(m.dist))


def undistort(xd: Array, yd: Array, dist: Array) -> tuple[Array, Array]:
    """The normalised point that the distortion ``dist`` maps to (xd, yd): Newton's method
    from (xd, yd), :data:`~glasspt.scene.camera.UNDISTORT_ITERATIONS` steps (why that many:
    there). The first steps run on stopped gradients and the last one carries them, so that the
    derivative is the implicit one, ``-J^-1 (d distort - d (xd, yd))`` at the solution, and no
    NaN can come from differentiating the iteration itself (a step whose Jacobian determinant is
    not positive is skipped). Zero distortion gives back (xd, yd) exactly."""
    sg = jax.lax.stop_gradient
    x0, y0, d0 = sg(xd), sg(yd), sg(dist)
    x, y = x0, y0
    for _ in range(UNDISTORT_ITERATIONS - 1):
        x, y = newton_step(x, y, x0, y0, d0, jnp.where)
    return newton_step(x, y, xd, yd, dist, jnp.where)


def primary_ray(frame: CameraFrame, px: Array, py: Array, jitter: Array, width: int, height: int):
    """Ray (origin, unit direction) through pixel (px, py) (row 0 at the top) at sub-pixel offset
    ``jitter`` in [0,1)^2: the sample's OpenCV image point is (px + jx - 0.5, py + jy - 0.5),
    undistorted to the normalised point (x, y); the direction is R (x, y, 1) normalised.
    ``width``/``height`` are the film's (the frame's intrinsics are already in its pixels)."""
    del width, height
    fx, fy, cx, cy = (frame.intrinsics[..., i] for i in range(4))
    u = px.astype(jnp.float32) + jitter[0] - 0.5
    v = py.astype(jnp.float32) + jitter[1] - 0.5
    x, y = undistort((u - cx) / fx, (v - cy) / fy, frame.distortion)
    r = frame.rotation
    d = normalize(r[..., :, 0] * x + r[..., :, 1] * y + r[..., :, 2])
    return frame.origin, d


def view_ray(frame: CameraFrame, pixel: Array, jitter: Array, width: int, height: int):
    """Ray of the flat pixel id ``pixel`` at sub-pixel offset ``jitter``.

    ``frame`` is one camera's frame (``pixel = y * width + x``) or the frames of V views
    stacked along a leading axis (:meth:`glasspt.integrator.render.Renderer.with_cameras`):
    then ``pixel = v * width * height + y * width + x`` is pixel (x, y) of view v."""
    if frame.origin.ndim == 1:
        return primary_ray(frame, pixel % width, pixel // width, jitter, width, height)
    npix = width * height
    view = jax.tree_util.tree_map(lambda a: a[pixel // npix], frame)
    local = pixel % npix
    return primary_ray(view, local % width, local // width, jitter, width, height)
