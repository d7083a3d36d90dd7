"""The camera against OpenCV: glasspt's projection (:func:`glasspt.scene.camera.project`) matches
``cv2.projectPoints`` for look-at and calibrated cameras, with and without distortion; the
renderer's primary rays invert it; a look-at camera and its calibrated equivalent give the same
rays and render; every bad ``[camera]`` gives its one-line error; the TOML writer and the
Mitsuba translation (dict and XML, and the XML import) keep a calibrated camera."""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from glasspt.errors import SceneError
from glasspt.integrator.camera import camera_frame, primary_ray, project, undistort
from glasspt.integrator.render import Renderer
from glasspt.scene import load_scene, parse_scene
from glasspt.scene.camera import UNDISTORT_ITERATIONS, distort, undistortion_failure
from glasspt.scene.export import camera_table, to_toml, write_toml_values

SCENES = Path(__file__).resolve().parent.parent / "scenes"
FILE = "dir/cam.toml"
W, H = 64, 48
TOL_PX = 0.05

DIST5 = [-0.3, 0.1, 1e-3, -1e-3, 0.01]  # k1, k2, p1, p2, k3
RVEC = np.array([0.2, -2.6, 0.1])  # world-to-camera rotation (Rodrigues): looks roughly down -z
CENTRE = np.array([0.3, 1.1, 3.0])


def r_w2c() -> np.ndarray:
    return cv2.Rodrigues(RVEC)[0]


def c2w_matrix() -> list[list[float]]:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r_w2c().T, CENTRE
    return m.tolist()


def base(camera: dict, film: tuple[int, int] | None = (W, H)) -> dict:
    d = {
        "camera": camera,
        "materials": {"white": {"Kd": 0.5}},
        "shapes": [{"type": "sphere", "center": [0, 0, 0], "radius": 1.0, "material": "white"}],
    }
    if film is not None:
        d["film"] = {"width": film[0], "height": film[1]}
    return d


def calibrated(pose: str = "matrix", dist: list[float] | None = None, **extra) -> dict:
    cam: dict = {"fx": 70.0, "fy": 66.0, "cx": 35.2, "cy": 21.7}
    if pose == "matrix":
        cam["matrix"] = c2w_matrix()
    else:
        cam["R"] = r_w2c().tolist()
        cam["t"] = (-r_w2c() @ CENTRE).tolist()
    if dist is not None:
        cam["dist"] = dist
    cam.update(extra)
    return cam


LOOK_AT = {"eye": [0.4, 1.3, 3.1], "target": [-0.2, 0.8, 0.1], "up": [0.1, 1.0, 0.0], "fov": 37.0}


def look_at_opencv(cam: dict, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """OpenCV's (K, R world-to-camera, t) of a look-at camera, from its definition."""
    eye, target, up = (np.asarray(cam[k], np.float64) for k in ("eye", "target", "up"))
    fwd = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    r = np.stack([right, down, fwd])  # rows: the camera's axes in world coordinates
    f = (height / 2) / math.tan(math.radians(cam["fov"]) / 2)
    k = np.array([[f, 0, width / 2 - 0.5], [0, f, height / 2 - 0.5], [0, 0, 1]])
    return k, r, -r @ eye


def opencv_of(cam: dict, width: int = W, height: int = H, calib: tuple[int, int] = (W, H)):
    """(K, rvec, t, dist) for cv2.projectPoints, from the scene file's [camera] (a calibrated
    camera's intrinsics rescaled from the ``calib`` size to ``width`` x ``height``)."""
    if "fov" in cam:
        k, r, t = look_at_opencv(cam, width, height)
        return k, cv2.Rodrigues(r)[0], t, np.zeros(5)
    sx, sy = width / calib[0], height / calib[1]
    k = np.array([[cam["fx"] * sx, 0, (cam["cx"] + 0.5) * sx - 0.5], [0, cam["fy"] * sy, (cam["cy"] + 0.5) * sy - 0.5],
                  [0, 0, 1]])
    r, t = r_w2c(), -r_w2c() @ CENTRE
    dist = np.zeros(5)
    dist[: len(cam.get("dist", []))] = cam.get("dist", [])
    return k, cv2.Rodrigues(r)[0], t, dist


def cv_project(points: np.ndarray, k, rvec, t, dist) -> np.ndarray:
    out, _ = cv2.projectPoints(points.reshape(-1, 1, 3).astype(np.float64), rvec, np.asarray(t, np.float64), k, dist)
    return out.reshape(-1, 2)


def points_across_the_image(k, rvec, t, dist, width, height, rng) -> np.ndarray:
    """World points seen at pixels spread over the whole image (corners included), at depths
    from 0.5 to 8."""
    u, v = np.meshgrid(np.linspace(-0.5, width - 0.5, 9), np.linspace(-0.5, height - 0.5, 7))
    pix = np.stack([u.ravel(), v.ravel()], 1)
    norm = cv2.undistortPoints(pix.reshape(-1, 1, 2), k, dist).reshape(-1, 2)
    z = rng.uniform(0.5, 8.0, len(norm))
    cam = np.stack([norm[:, 0] * z, norm[:, 1] * z, z], 1)
    r = cv2.Rodrigues(rvec)[0]
    return (cam - t) @ r  # X_world = R^T (X_cam - t)


CAMERAS = {
    "look-at": LOOK_AT,
    "look-at, scene1": {"eye": [0, 1, 3.4], "target": [0, 1, 0], "up": [0, 1, 0], "fov": 40.0},
    "matrix": calibrated("matrix"),
    "R, t": calibrated("Rt"),
    "matrix, dist 5": calibrated("matrix", DIST5),
    "R, t, dist 4": calibrated("Rt", DIST5[:4]),
    "R, t, dist 5": calibrated("Rt", DIST5),
}


# --- (a) projection against cv2.projectPoints ------------------------------------------------


@pytest.mark.parametrize("name", list(CAMERAS))
def test_projection_matches_opencv(name):
    cam = CAMERAS[name]
    scene = parse_scene(base(cam), FILE)
    k, rvec, t, dist = opencv_of(cam)
    pts = points_across_the_image(k, rvec, t, dist, W, H, np.random.default_rng(1))
    ref = cv_project(pts, k, rvec, t, dist)
    assert ref[:, 0].min() < 1 and ref[:, 0].max() > W - 2 and ref[:, 1].min() < 1 and ref[:, 1].max() > H - 2
    ours = project(scene.camera, pts, W, H)
    assert np.max(np.abs(ours - ref)) < TOL_PX, np.max(np.abs(ours - ref))


def test_look_at_meaning():
    """The target is seen at the film's centre; a point fov/2 above the axis (along up) at the
    top edge of the image (v = -0.5); the look-at mapping holds at any film size."""
    for width, height in ((W, H), (17, 31)):
        scene = parse_scene(base(LOOK_AT, (width, height)), FILE)
        k, r, t = look_at_opencv(LOOK_AT, width, height)
        eye, target = np.array(LOOK_AT["eye"]), np.array(LOOK_AT["target"])
        fwd = (target - eye) / np.linalg.norm(target - eye)
        up = -r[1]
        half = math.radians(LOOK_AT["fov"]) / 2
        top = eye + 2.0 * (math.cos(half) * fwd + math.sin(half) * up)
        uv = project(scene.camera, np.stack([target, top]), width, height)
        np.testing.assert_allclose(uv[0], [width / 2 - 0.5, height / 2 - 0.5], atol=1e-5)  # eye etc. are float32
        np.testing.assert_allclose(uv[1], [width / 2 - 0.5, -0.5], atol=1e-5)


def test_points_behind_the_camera_project_to_nan():
    scene = parse_scene(base(calibrated()), FILE)
    behind = CENTRE - 2.0 * r_w2c()[2]  # two units against the viewing direction
    assert np.all(np.isnan(project(scene.camera, behind[None], W, H)))


# --- (b) primary rays invert the projection -------------------------------------------------


_RAYS = jax.jit(jax.vmap(primary_ray, in_axes=(None, 0, 0, 0, None, None)), static_argnums=(4, 5))


def rays(frame, px, py, jitter, width, height):
    """primary_ray over arrays of pixels and jitters, as float64 (origin broadcast)."""
    o, d = _RAYS(frame, jnp.asarray(px, jnp.int32), jnp.asarray(py, jnp.int32), jnp.asarray(jitter, jnp.float32),
                 width, height)
    return np.broadcast_to(np.asarray(o, np.float64), d.shape), np.asarray(d, np.float64)


def pixel_grid(width, height, rng):
    """Every corner pixel and a spread of others, each at jitters (0, 0), (0.5, 0.5), (0.999,
    0.001) and a random one."""
    xs = np.unique(np.r_[0, width - 1, np.linspace(0, width - 1, 6).round()]).astype(int)
    ys = np.unique(np.r_[0, height - 1, np.linspace(0, height - 1, 5).round()]).astype(int)
    px, py = (a.ravel() for a in np.meshgrid(xs, ys))
    jit = [np.array([0.0, 0.0]), np.array([0.5, 0.5]), np.array([0.999, 0.001])]
    px = np.concatenate([px] * 4)
    py = np.concatenate([py] * 4)
    jitter = np.concatenate([np.tile(j, (len(xs) * len(ys), 1)) for j in jit]
                            + [rng.uniform(0, 1, (len(xs) * len(ys), 2)) * 0.999])
    return px, py, jitter.astype(np.float32)


@pytest.mark.parametrize("name", list(CAMERAS))
@pytest.mark.parametrize("size", [(W, H), (32, 24), (40, 40)])
def test_primary_rays_invert_the_projection(name, size):
    """For pixels and jitters over the film, a point along primary_ray's direction projects
    (cv2.projectPoints) back to (px + jx - 0.5, py + jy - 0.5); the ray starts at the camera's
    centre. Films other than the calibration's size (the scene's 64x48) rescale its intrinsics."""
    cam = CAMERAS[name]
    width, height = size
    scene = parse_scene(base(cam), FILE)
    frame = camera_frame(scene.camera, width, height)
    assert all(isinstance(a, jax.Array) and a.dtype == jnp.float32 for a in frame)
    rng = np.random.default_rng(2)
    px, py, jitter = pixel_grid(width, height, rng)
    o, d = rays(frame, px, py, jitter, width, height)
    assert np.all(np.isfinite(d))
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    k, rvec, t, dist = opencv_of(cam, width, height)
    centre = np.asarray(cam["eye"]) if "eye" in cam else CENTRE
    np.testing.assert_allclose(o, np.broadcast_to(centre, o.shape), atol=1e-6)
    depth = rng.uniform(0.3, 6.0, (len(d), 1))
    uv = cv_project(o + depth * d, k, rvec, t, dist)
    want = np.stack([px + jitter[:, 0] - 0.5, py + jitter[:, 1] - 0.5], 1)
    assert np.max(np.abs(uv - want)) < TOL_PX, np.max(np.abs(uv - want))


def test_undistortion_accuracy_and_forward_derivatives():
    """Over a 640x480 image with k1 = -0.3, k2 = 0.1, p1 = p2 = 1e-3 and f = 300 px (corners at a
    normalised radius of 1.36), the jitted float32 undistortion reprojects within 1e-3 px, as
    does the float64 one within 1e-9 px; forward-mode tangents (with respect to the image point
    and the coefficients) are finite and match central differences."""
    dist = np.array([-0.3, 0.1, 1e-3, 1e-3, 0.0])
    f, cx, cy = 300.0, 326.5, 234.5
    u, v = np.meshgrid(np.linspace(-0.5, 639.5, 65), np.linspace(-0.5, 479.5, 49))
    xd, yd = (u.ravel() - cx) / f, (v.ravel() - cy) / f
    assert undistortion_failure(f, f, cx, cy, dist, 640, 480) is None
    from glasspt.scene.camera import undistort as undistort64

    for x, y, tol in ((*undistort64(xd, yd, dist), 1e-9),
                      (*jax.jit(undistort)(jnp.asarray(xd, jnp.float32), jnp.asarray(yd, jnp.float32),
                                           jnp.asarray(dist, jnp.float32)), 1e-3)):
        rx, ry = distort(np.asarray(x, np.float64), np.asarray(y, np.float64), dist)
        assert np.max(np.hypot(rx - xd, ry - yd)) * f < tol
    # derivatives: with respect to (xd, yd) and k1, forward mode, at a few points
    pts = jnp.asarray([[0.1, -0.2], [1.0, 0.7], [-1.05, -0.78], [0.0, 0.0]])
    d32 = jnp.asarray(dist)

    def fn(p, k1):
        x, y = undistort(p[0], p[1], d32.at[0].set(k1))
        return jnp.stack([x, y])

    for p in pts:
        for tangent in ((jnp.array([1.0, 0.0]), 0.0), (jnp.array([0.0, 1.0]), 0.0), (jnp.zeros(2), 1.0)):
            val, tan = jax.jvp(fn, (p, jnp.float32(-0.3)), (tangent[0], jnp.float32(tangent[1])))
            assert np.all(np.isfinite(np.asarray(tan)))
            pp, k, h = np.asarray(p, np.float64), -0.3, 1e-6
            dp, dk = np.asarray(tangent[0], np.float64), tangent[1]
            hi = np.array(undistort64(*(pp + h * dp), np.r_[k + h * dk, dist[1:]]))
            lo = np.array(undistort64(*(pp - h * dp), np.r_[k - h * dk, dist[1:]]))
            np.testing.assert_allclose(np.asarray(tan), (hi - lo) / (2 * h), atol=2e-4, rtol=1e-3)


def test_zero_distortion_is_exactly_the_identity():
    x = jnp.linspace(-2.0, 2.0, 101, dtype=jnp.float32)
    ux, uy = jax.jit(undistort)(x, x[::-1], jnp.zeros(5, jnp.float32))
    assert np.array_equal(np.asarray(ux), np.asarray(x)) and np.array_equal(np.asarray(uy), np.asarray(x[::-1]))
    assert UNDISTORT_ITERATIONS >= 5


# --- (c) look-at and its calibrated equivalent ----------------------------------------------


def equivalent_calibrated(cam: dict, width: int, height: int) -> dict:
    """The look-at camera ``cam`` written out as intrinsics and a camera-to-world matrix."""
    k, r, t = look_at_opencv(cam, width, height)
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r.T, cam["eye"]
    return {"fx": k[0, 0], "fy": k[1, 1], "cx": k[0, 2], "cy": k[1, 2], "matrix": m.tolist()}


def test_look_at_and_calibrated_equivalent_give_the_same_rays_and_render():
    width, height = 20, 14
    data = tomllib.loads((SCENES / "scene1.toml").read_text())
    data["film"] = {"width": width, "height": height}
    data.setdefault("render", {})["max_depth"] = 4
    look = copy.deepcopy(data)
    look["camera"] = dict(LOOK_AT)
    cal = copy.deepcopy(data)
    cal["camera"] = equivalent_calibrated(LOOK_AT, width, height)
    a, b = parse_scene(look, SCENES / "look.toml"), parse_scene(cal, SCENES / "cal.toml")
    assert not a.camera.calibrated and b.camera.calibrated
    px, py, jitter = pixel_grid(width, height, np.random.default_rng(3))
    oa, da = rays(camera_frame(a.camera, width, height), px, py, jitter, width, height)
    ob, db = rays(camera_frame(b.camera, width, height), px, py, jitter, width, height)
    np.testing.assert_allclose(oa, ob, atol=1e-5)
    np.testing.assert_allclose(da, db, atol=1e-5)
    ia, _ = Renderer(a).render(2, seed=5)
    ib, _ = Renderer(b).render(2, seed=5)
    assert np.all(np.isfinite(ia)) and ia.max() > 0
    assert np.max(np.abs(ia - ib)) <= 1e-5 * ia.max(), np.max(np.abs(ia - ib))


# --- (d) errors -----------------------------------------------------------------------------


def error_of(data: dict) -> SceneError:
    with pytest.raises(SceneError) as info:
        parse_scene(data, FILE)
    err = info.value
    assert str(err).startswith(f"{FILE}: {err.field}: ") and "\n" not in str(err)
    return err


def with_camera(**changes) -> dict:
    cam = calibrated()
    for k, v in changes.items():
        if v is None:
            cam.pop(k, None)
        else:
            cam[k] = v
    return cam


def scaled_matrix() -> list[list[float]]:
    m = np.array(c2w_matrix())
    m[:3, :3] *= 1.03
    return m.tolist()


def mirrored_matrix() -> list[list[float]]:
    m = np.array(c2w_matrix())
    m[:3, 0] *= -1
    return m.tolist()


def skewed_r() -> list[list[float]]:
    r = r_w2c()
    r[0, 1] += 0.03
    return r.tolist()


BAD = [
    (with_camera(fx=0.0), "camera.fx", ["> 0"]),
    (with_camera(fy=-5), "camera.fy", ["> 0"]),
    (with_camera(fx=True), "camera.fx", ["number", "boolean"]),
    (with_camera(cx=math.nan), "camera.cx", ["finite"]),
    (with_camera(cy=math.inf), "camera.cy", ["finite"]),
    (with_camera(fy=None), "camera.fy", ["missing"]),
    (with_camera(matrix=None), "camera.matrix", ["missing", "pose"]),
    (with_camera(matrix=[[1, 0, 0, 0]] * 3), "camera.matrix", ["4 rows of 4"]),
    (with_camera(matrix=[r + [0] for r in np.eye(3).tolist()] + [[0, 0, 0]]), "camera.matrix", ["4 rows of 4"]),
    (with_camera(matrix=np.where(np.eye(4) > 0, math.inf, 0.0).tolist()), "camera.matrix[0][0]", ["finite"]),
    (with_camera(matrix=scaled_matrix()), "camera.matrix", ["not a rotation", "R R^T differs from I by 6e-2"]),
    (with_camera(matrix=mirrored_matrix()), "camera.matrix", ["not a rotation", "reflection"]),
    (with_camera(matrix=np.vstack([np.array(c2w_matrix())[:3], [0, 0, 0, 2]]).tolist()), "camera.matrix",
     ["last row", "[0, 0, 0, 1]"]),
    (with_camera(matrix=None, R=skewed_r(), t=[0, 0, 1]), "camera.R", ["not a rotation (R R^T differs from I by"]),
    (with_camera(matrix=None, R=np.eye(2).tolist(), t=[0, 0, 1]), "camera.R", ["3 rows of 3"]),
    (with_camera(matrix=None, R=np.eye(3).tolist()), "camera.t", ["missing"]),
    (with_camera(matrix=None, R=np.eye(3).tolist(), t=[0, 1]), "camera.t", ["3 components", "got 2"]),
    (with_camera(matrix=None, R=np.eye(3).tolist(), t=[0, "1", 2]), "camera.t[1]", ["number"]),
    (with_camera(R=np.eye(3).tolist(), t=[0, 0, 1]), "camera.R", ["either matrix"]),
    (with_camera(dist=[0.1, 0.0, 0.0]), "camera.dist", ["4 or 5 components", "got 3"]),
    (with_camera(dist=[0.1, 0.0, 0.0, 0.0, 0.0, 0.0]), "camera.dist", ["4 or 5", "got 6"]),
    (with_camera(dist=0.1), "camera.dist", ["array"]),
    (with_camera(dist=[0.1, math.nan, 0, 0]), "camera.dist[1]", ["finite"]),
    (with_camera(dist=[-1.5, 0.0, 0.0, 0.0]), "camera.dist", ["not invertible", "pixel", "64x48"]),
    (with_camera(dist=[-0.3, 0.1, 1e-3, 1e-3, -1.5]), "camera.dist", ["not invertible"]),  # folds at r = 0.64
    (with_camera(eye=[0, 0, 1]), "camera.fx", ["look-at", "eye"]),
    (dict(LOOK_AT, dist=[0.1, 0, 0, 0]), "camera.dist", ["look-at", "fov"]),
    (with_camera(width=W), "camera.height", ["missing"]),
    (with_camera(width=W + 1, height=H), "camera.width", ["film.width", "65", "64"]),
    (with_camera(width=W, height=H - 1), "camera.height", ["film.height"]),
    (with_camera(width=0, height=H), "camera.width", [">= 1"]),
    (with_camera(focus=1.0), "camera.focus", ["unknown key"]),
]


@pytest.mark.parametrize("camera, field, words", BAD, ids=[f"{b[1]}-{i}" for i, b in enumerate(BAD)])
def test_bad_camera_gives_its_one_line_error(camera, field, words):
    err = error_of(base(camera))
    assert err.field == field, str(err)
    for w in words:
        assert w in err.message, str(err)


def test_rotation_error_message():
    err = error_of(base(with_camera(matrix=None, R=skewed_r(), t=[0, 0, 1])))
    assert str(err) == f"{FILE}: camera.R: not a rotation (R R^T differs from I by 3e-2)"


def test_camera_size_is_the_film_when_film_is_absent_and_otherwise_must_match():
    s = parse_scene(base(with_camera(width=W, height=H), film=None), FILE)
    assert (s.film.width, s.film.height) == (W, H) and (s.camera.width, s.camera.height) == (W, H)
    s = parse_scene(base(with_camera(width=W, height=H)), FILE)
    assert (s.camera.width, s.camera.height) == (W, H)
    s = parse_scene(base(calibrated(), film=(30, 20)), FILE)  # no size given: the film's
    assert (s.camera.width, s.camera.height) == (30, 20)
    assert error_of(base(calibrated(), film=None)).field == "film"
    assert error_of(base(LOOK_AT, film=None)).field == "film"


def test_near_rotation_is_made_exact():
    r = r_w2c() + 2e-5 * np.random.default_rng(0).standard_normal((3, 3))
    s = parse_scene(base(with_camera(matrix=None, R=r.tolist(), t=[0, 0, 1])), FILE)
    rot = s.camera.pose[:3, :3]
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(rot, r.T, atol=1e-4)


# --- the TOML writer ------------------------------------------------------------------------


def same_camera(a, b) -> None:
    assert a.calibrated == b.calibrated
    for key in ("fx", "fy", "cx", "cy", "fov", "width", "height"):
        assert getattr(a, key) == getattr(b, key), key
    for key in ("pose", "dist", "eye", "target", "up"):
        x, y = getattr(a, key), getattr(b, key)
        assert (x is None) == (y is None), key
        if x is not None:
            np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("name", ["R, t, dist 5", "matrix, dist 5", "matrix", "look-at"])
def test_toml_writer_round_trips_a_calibrated_camera(tmp_path, name):
    cam = dict(CAMERAS[name])
    if "fx" in cam:
        cam.update(width=W, height=H)
    src = tmp_path / "cam.toml"
    src.write_text(to_toml(base(cam, film=None if "fx" in cam else (W, H))))
    dest = write_toml_values(src, tmp_path / "out" / "fitted.toml", {"white": {"Kd": [0.25, 0.5, 0.75]}})
    a, b = load_scene(src), load_scene(dest)
    same_camera(a.camera, b.camera)
    np.testing.assert_allclose(b.materials.Kd[0], [0.25, 0.5, 0.75])
    # and the camera object itself written as a [camera] table
    again = tmp_path / "again.toml"
    again.write_text(to_toml(base(camera_table(a.camera), film=(W, H))))
    same_camera(a.camera, load_scene(again).camera)


# --- Mitsuba: the translated sensor sees points where glasspt's camera does ----------------

OFF_CENTRE = {"fx": 60.0, "fy": 60.0, "cx": 38.3, "cy": 18.9, "matrix": c2w_matrix()}


def mitsuba_pixels(sensor, points: np.ndarray) -> np.ndarray:
    import mitsuba as mi

    out = []
    for p in points:
        it = mi.Interaction3f()
        it.p = mi.Point3f(*[float(x) for x in p])
        ds, _ = sensor.sample_direction(it, mi.Point2f(0.5, 0.5))
        assert ds.pdf > 0
        out.append(np.array(ds.uv, np.float64) - 0.5)  # Mitsuba's film coordinates -> OpenCV's
    return np.array(out)


@pytest.mark.reference
@pytest.mark.parametrize("size", [(W, H), (32, 24)])
def test_mitsuba_sensor_projects_like_glasspt(tmp_path, size):
    """An off-centre calibrated camera (fx = fy, no distortion) in Mitsuba's dict and XML forms
    sees points at glasspt's pixels (within 1e-3 px), also at a film other than the calibration's;
    the XML imports back as the same camera."""
    pytest.importorskip("mitsuba")
    from glasspt.reference.mitsuba_render import use_variant
    from glasspt.reference.mitsuba_scene import mitsuba_scene_dict
    from glasspt.reference.mitsuba_xml import write_mitsuba_xml

    mi = use_variant("scalar_rgb")
    width, height = size
    scene = parse_scene(base(OFF_CENTRE), FILE)
    k, rvec, t, dist = opencv_of(OFF_CENTRE, width, height)
    pts = points_across_the_image(k, rvec, t, dist, width, height, np.random.default_rng(4))
    inside = cv_project(pts, k, rvec, t, dist)
    keep = (inside[:, 0] > 0) & (inside[:, 0] < width - 1) & (inside[:, 1] > 0) & (inside[:, 1] < height - 1)
    pts = pts[keep]
    ours = project(scene.camera, pts, width, height)
    d = mitsuba_scene_dict(scene, width=width, height=height)
    assert d["sensor"]["principal_point_offset_x"] != 0
    sensor = mi.load_dict(d["sensor"])
    assert np.max(np.abs(mitsuba_pixels(sensor, pts) - ours)) < 1e-3

    xml = tmp_path / "cam.xml"
    write_mitsuba_xml(scene, xml, width=width, height=height)
    sensor = mi.load_file(str(xml)).sensors()[0]
    assert np.max(np.abs(mitsuba_pixels(sensor, pts) - ours)) < 1e-3
    back = load_scene(xml).camera
    assert back.calibrated and (back.width, back.height) == (width, height)
    np.testing.assert_allclose(back.pose, scene.camera.pose, atol=1e-12)
    np.testing.assert_allclose([back.fx, back.fy, back.cx, back.cy],
                               [k[0, 0], k[1, 1], k[0, 2], k[1, 2]], rtol=1e-12, atol=1e-9)


@pytest.mark.reference
def test_mitsuba_refuses_what_its_sensor_lacks(tmp_path):
    pytest.importorskip("mitsuba")
    from glasspt.reference.mitsuba_render import use_variant
    from glasspt.reference.mitsuba_scene import ReferenceError_, mitsuba_scene_dict
    from glasspt.reference.mitsuba_xml import write_mitsuba_xml

    use_variant("scalar_rgb")
    distorted = parse_scene(base(dict(OFF_CENTRE, dist=[-0.1, 0.0, 0.0, 0.0])), FILE)
    with pytest.raises(ReferenceError_) as info:
        mitsuba_scene_dict(distorted)
    assert str(info.value) == f"{FILE}: camera.dist: Mitsuba's perspective sensor has no lens distortion"
    with pytest.raises(ReferenceError_, match=r"camera\.dist"):
        write_mitsuba_xml(distorted, tmp_path / "d.xml")
    with pytest.raises(ReferenceError_, match=r"camera\.fy: .*square pixels"):
        mitsuba_scene_dict(parse_scene(base(calibrated()), FILE))
    with pytest.raises(ReferenceError_, match=r"camera\.fy: .*square pixels"):  # fx = fy, but a stretched film
        mitsuba_scene_dict(parse_scene(base(OFF_CENTRE), FILE), width=W, height=2 * H)
    # the nearest model (timings): fy for both focal lengths, no distortion
    d = mitsuba_scene_dict(distorted, aligned=False)
    assert d["sensor"]["fov"] == pytest.approx(math.degrees(2 * math.atan(H / 2 / 60.0)))
