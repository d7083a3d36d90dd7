"""The camera model, host side (numpy): one pinhole model with OpenCV's conventions for both
forms of :class:`~glasspt.scene.types.Camera` (``docs/camera.md``).

- Image points are OpenCV's: pixel centres at integer coordinates, (0, 0) the centre of the
  top-left pixel, x right, y down; the image of a ``W`` x ``H`` film spans [-0.5, W - 0.5] x
  [-0.5, H - 0.5].
- The camera's axes are OpenCV's: x right, y down, z forward (the viewing direction). A point
  ``X_cam`` in the camera's frame projects to the normalised point ``(X/Z, Y/Z)``, is distorted
  (:func:`distort`) and mapped to pixels by ``u = fx x_d + cx``, ``v = fy y_d + cy``.
- A look-at camera (eye, target, up, full vertical ``fov``) is the calibrated camera with
  ``f = (H / 2) / tan(fov / 2)``, ``fx = fy = f``, ``cx = W / 2 - 0.5``, ``cy = H / 2 - 0.5``,
  camera axes ``right = normalize(forward x up)``, ``down = right x forward`` and no
  distortion; its intrinsics depend on the film size (fixed vertical fov, square pixels).
- A calibrated camera's intrinsics are in pixels of its own ``width`` x ``height``; at another
  film size the image is resampled: ``fx W / width`` and ``(cx + 0.5) W / width - 0.5`` (and
  likewise in y), which keeps every ray's place on the image.

The renderer's primary rays (:func:`glasspt.integrator.camera.primary_ray`) invert this
projection with the same Newton steps (:func:`newton_step`, :data:`UNDISTORT_ITERATIONS`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from .types import Camera

__all__ = [
    "UNDISTORT_ITERATIONS",
    "CameraModel",
    "camera_model",
    "camera_to_world",
    "distort",
    "distortion",
    "intrinsics",
    "look_at_pose",
    "newton_step",
    "project",
    "undistort",
    "undistortion_failure",
]

UNDISTORT_ITERATIONS = 6
"""Newton steps of the undistortion (the inverse of :func:`distort`), a fixed number so that the
jitted primary ray has no data-dependent loop. Measured over a 640x480 image (161 x 121 points
from corner to corner, principal point 7 px off centre) with k1 = -0.3, k2 = 0.1, p1 = p2 =
1e-3 (and with k3 = -0.02, and k1 = 0.2, k2 = -0.05 instead), for f = 500 px (the corners at a
normalised radius of 0.82), 350 px (1.17) and 300 px (1.36): the reprojection error in float64
after 3, 4 and 5 steps is at most 1e-1, 3e-5 and 3e-12 px, and in float32 every case is at its
rounding floor (~1e-4 px) after 5 (k3 = -0.02 at 350 and 300 px is not invertible over the
image: the lens model folds over before the corners). The sixth step is a margin for stronger
lenses; the loader refuses a distortion that six steps do not invert to 1e-3 px over the image
(:func:`undistortion_failure`). OpenCV's fixed-point iteration (``cv2.undistortPoints``: x =
(x_d - tangential) / radial) leaves 0.1 px (500 px) and 3.7 px (350 px) after its default 5
steps, needs 20 to 50, and does not converge at 300 px: hence Newton's method. Started at the
distorted point, Newton's iterates for a barrel distortion (k1 < 0: the radial map concave)
approach the root from inside and so stay on the branch before the map folds over."""

_UNDISTORT_TOLERANCE_PX = 1e-3  # reprojection error a distortion must be inverted to (loader check)
_DET_EPS = 1e-12  # a Newton step with a Jacobian determinant below this is not taken


class CameraModel(NamedTuple):
    """A camera reduced to the common model at one film size (host side, float64)."""

    fx: float
    fy: float
    cx: float
    cy: float
    pose: np.ndarray  # (4, 4) camera-to-world, columns x (right), y (down), z (forward), centre
    dist: np.ndarray  # (5,) k1, k2, p1, p2, k3


def look_at_pose(eye: Any, target: Any, up: Any) -> np.ndarray:
    """The (4, 4) camera-to-world matrix (OpenCV axes) of a camera at ``eye`` looking at
    ``target`` with ``up`` up: columns right, down, forward, eye."""
    eye = np.asarray(eye, np.float64)
    fwd = np.asarray(target, np.float64) - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, np.asarray(up, np.float64))
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)  # = -(right x forward): the image's y axis points down
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, down, fwd, eye
    return m


def intrinsics(cam: Camera, width: int, height: int) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in pixels of a ``width`` x ``height`` film (see the module doc)."""
    if not cam.calibrated:
        assert cam.fov is not None
        f = (height / 2.0) / math.tan(math.radians(cam.fov) / 2.0)
        return f, f, width / 2.0 - 0.5, height / 2.0 - 0.5
    assert cam.fx is not None and cam.fy is not None and cam.cx is not None and cam.cy is not None
    sx = width / cam.width if cam.width else 1.0
    sy = height / cam.height if cam.height else 1.0
    return cam.fx * sx, cam.fy * sy, (cam.cx + 0.5) * sx - 0.5, (cam.cy + 0.5) * sy - 0.5


def camera_to_world(cam: Camera) -> np.ndarray:
    """The (4, 4) float64 camera-to-world matrix, OpenCV camera axes (x right, y down, z forward)."""
    if cam.calibrated:
        assert cam.pose is not None
        return np.asarray(cam.pose, np.float64)
    return look_at_pose(cam.eye, cam.target, cam.up)


def distortion(cam: Camera) -> np.ndarray:
    """(5,) float64 ``[k1, k2, p1, p2, k3]``; zeros for a look-at camera."""
    if cam.dist is None:
        return np.zeros(5)
    return np.asarray(cam.dist, np.float64)


def camera_model(cam: Camera, width: int, height: int) -> CameraModel:
    """``cam`` as the common model at a ``width`` x ``height`` film."""
    fx, fy, cx, cy = intrinsics(cam, width, height)
    return CameraModel(fx, fy, cx, cy, camera_to_world(cam), distortion(cam))


def distort(x: Any, y: Any, dist: Any) -> tuple[Any, Any]:
    """Brown-Conrady distortion of normalised points (OpenCV's model, ``dist = [k1, k2, p1, p2,
    k3]``): ``x_d = x R + 2 p1 x y + p2 (r^2 + 2 x^2)``, ``y_d = y R + p1 (r^2 + 2 y^2) + 2 p2 x
    y``, ``R = 1 + k1 r^2 + k2 r^4 + k3 r^6``. Arithmetic only: numpy or jax arrays."""
    k1, k2, p1, p2, k3 = (dist[i] for i in range(5))
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def _distort_jacobian(x: Any, y: Any, dist: Any) -> tuple[Any, Any, Any]:
    """The distortion's Jacobian at (x, y): (d x_d/dx, d x_d/dy = d y_d/dx, d y_d/dy); it is
    symmetric."""
    k1, k2, p1, p2, k3 = (dist[i] for i in range(5))
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r^2
    a = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
    b = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
    c = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
    return a, b, c


def newton_step(x: Any, y: Any, xd: Any, yd: Any, dist: Any, where: Callable[..., Any]) -> tuple[Any, Any]:
    """One Newton step toward the (x, y) that :func:`distort` maps to (xd, yd). ``where`` is
    ``np.where`` or ``jnp.where``: a step whose Jacobian determinant is not above a tiny positive
    bound (the map folding over, far outside a valid lens's image) is not taken."""
    fx, fy = distort(x, y, dist)
    ex, ey = fx - xd, fy - yd
    a, b, c = _distort_jacobian(x, y, dist)
    det = a * c - b * b
    ok = det > _DET_EPS
    inv = 1.0 / where(ok, det, 1.0)
    return where(ok, x - (c * ex - b * ey) * inv, x), where(ok, y - (a * ey - b * ex) * inv, y)


def undistort(xd: Any, yd: Any, dist: Any, iterations: int = UNDISTORT_ITERATIONS) -> tuple[np.ndarray, np.ndarray]:
    """The normalised points that :func:`distort` maps to (xd, yd): Newton's method from (xd, yd),
    ``iterations`` steps (numpy, float64)."""
    xd, yd = np.asarray(xd, np.float64), np.asarray(yd, np.float64)
    dist = np.asarray(dist, np.float64)
    x, y = xd, yd
    with np.errstate(all="ignore"):
        for _ in range(iterations):
            x, y = newton_step(x, y, xd, yd, dist, np.where)
    return x, y


def project(camera: Camera, points_world: Any, width: int, height: int) -> np.ndarray:
    """OpenCV pixel coordinates, (N, 2) float64, of world points (N, 3) seen by ``camera`` on a
    ``width`` x ``height`` film: the model that the renderer's primary rays invert (host side,
    numpy). Points behind the camera (z <= 0 in its frame) get NaN."""
    m = camera_model(camera, width, height)
    p = np.asarray(points_world, np.float64).reshape(-1, 3)
    rot, centre = m.pose[:3, :3], m.pose[:3, 3]
    cam = (p - centre) @ rot  # rows: R_c2w^T (p - c)
    z = cam[:, 2]
    with np.errstate(all="ignore"):
        x = np.where(z > 0, cam[:, 0] / z, np.nan)
        y = np.where(z > 0, cam[:, 1] / z, np.nan)
    xd, yd = distort(x, y, m.dist)
    return np.stack([m.fx * xd + m.cx, m.fy * yd + m.cy], axis=1)


def undistortion_failure(fx: float, fy: float, cx: float, cy: float, dist: Any, width: int, height: int,
                         iterations: int = UNDISTORT_ITERATIONS) -> str | None:
    """Why the undistortion of ``dist`` fails somewhere on a ``width`` x ``height`` image, or
    None: at points along the image's border (every pixel's corner, up to 256 a side) and a
    32 x 32 grid inside, :func:`undistort` must come back to the image point within 1e-3 px after
    ``iterations`` steps, at a point where the distortion is locally invertible (its Jacobian's
    determinant > 0: not beyond the radius where the lens model folds over)."""
    dist = np.asarray(dist, np.float64)
    if not np.any(dist != 0):
        return None
    nx, ny = min(width, 256) + 1, min(height, 256) + 1
    bx, by = np.linspace(-0.5, width - 0.5, nx), np.linspace(-0.5, height - 0.5, ny)
    gx, gy = np.meshgrid(np.linspace(-0.5, width - 0.5, 32), np.linspace(-0.5, height - 0.5, 32))
    u = np.concatenate([bx, bx, np.full(ny, -0.5), np.full(ny, width - 0.5), gx.ravel()])
    v = np.concatenate([np.full(nx, -0.5), np.full(nx, height - 0.5), by, by, gy.ravel()])
    xd, yd = (u - cx) / fx, (v - cy) / fy
    x, y = undistort(xd, yd, dist, iterations)
    with np.errstate(all="ignore"):
        rx, ry = distort(x, y, dist)
        err = np.hypot((rx - xd) * fx, (ry - yd) * fy)
        a, b, c = _distort_jacobian(x, y, dist)
        det = a * c - b * b
    bad = ~(np.isfinite(err) & (err <= _UNDISTORT_TOLERANCE_PX) & (det > 0))
    if not np.any(bad):
        return None
    i = int(np.argmax(bad))
    where = f"at pixel ({u[i]:g}, {v[i]:g}) of the {width}x{height} image"
    if np.isfinite(err[i]) and err[i] <= _UNDISTORT_TOLERANCE_PX:
        return (f"the distortion is not invertible over the image: the lens model folds over {where} "
                f"(its Jacobian's determinant is {det[i]:.2g})")
    shown = f"{err[i]:.3g} px" if np.isfinite(err[i]) else "not finite"
    return (f"the distortion is not invertible over the image: its inverse does not converge {where} "
            f"(reprojection error {shown} after {iterations} Newton steps)")
