"""Several views and radiometric gains in a fit: the stacked cameras' rays, the gain columns of
the residual model, the least-squares start of the gains, the target-noise weights, a small
two-view fit with gains, and every new bad input's one-line error."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from test_fit import SCENE, run_cli, write_raw

import glasspt
import glasspt.cli
from glasspt.integrator.camera import camera_frame, primary_ray, view_ray
from glasspt.integrator.render import Renderer
from glasspt.inverse.pixels import PixelData
from glasspt.inverse.problem import PixelModel
from glasspt.inverse.stages import _initial_gains
from glasspt.inverse.weighting import noise_weights
from glasspt.params import parse_params

SIDE_CAMERA = "[camera]\neye = [0.8, 1.3, 2.9]\ntarget = [0.0, 1.0, 0.0]\nfov = 30.0\n"
# OpenCV-calibrated, looking down -z from (0, 1, 3): R = diag(1, -1, -1), t = -R C
WIDE_CAMERA = ("[camera]\nfx = 30.0\nfy = 30.0\ncx = 15.5\ncy = 7.5\nwidth = 32\nheight = 16\n"
               "R = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]\nt = [0, 1, 3]\n")


@pytest.fixture()
def scene_file(tmp_path):
    p = tmp_path / "small.toml"
    p.write_text(SCENE)
    return p


@pytest.fixture()
def small(scene_file):
    scene = glasspt.load_scene(scene_file)
    side = dataclasses.replace(scene.camera, eye=np.array([0.8, 1.3, 2.9], np.float32))
    return scene, side, Renderer(scene, rr_depth=scene.settings.max_depth + 1)


def test_a_stacked_frame_gives_each_view_its_own_camera_ray(small, tmp_path):
    """Pixel id v * npix + p of the stacked views is pixel p of view v, exactly (look-at and
    calibrated cameras alike)."""
    scene, side, r = small
    (tmp_path / "wide.toml").write_text(WIDE_CAMERA)
    calibrated = glasspt.scene.load_camera(tmp_path / "wide.toml", scene.film)
    assert calibrated.calibrated
    w, h = r.width, r.height
    cameras = (scene.camera, side, calibrated)
    frames = [camera_frame(c, w, h) for c in cameras]
    stacked = r.with_cameras(list(cameras)).frame
    jitter = jnp.asarray([0.25, 0.75], jnp.float32)
    for v, frame in enumerate(frames):
        for p in (0, 17, w * h - 1):
            o1, d1 = view_ray(stacked, jnp.int32(v * w * h + p), jitter, w, h)
            o2, d2 = primary_ray(frame, jnp.int32(p % w), jnp.int32(p // w), jitter, w, h)
            np.testing.assert_array_equal(np.asarray(o1), np.asarray(o2))
            np.testing.assert_array_equal(np.asarray(d1), np.asarray(d2))
    assert not np.allclose(np.asarray(frames[0].origin), np.asarray(frames[1].origin))


def test_gain_columns_are_the_model_image_of_their_view_and_channel(small):
    """The residual w (g m - t) is linear in each view's gain: its column is w m in the view's
    rows and the gain's channel and 0 elsewhere, equal to a difference of the residuals at one
    seed (exact up to float rounding)."""
    scene, side, r = small
    rv = r.with_cameras([scene.camera, side])
    params = parse_params(["glass.Kt"], scene.materials, flag="--fit")
    npix = r.npix
    ids = np.concatenate([np.arange(60, 140), npix + np.arange(60, 140)])
    model = PixelModel(rv, params, {}, False, ids.size, gain_views=2)
    theta = np.array([0.7, 0.5, 0.3, 1.7, 1.4, 0.9, 1.2, 1.0, 0.8])
    sel = model.select_table(theta)
    target = np.full((ids.size, 3), 0.2, np.float32)
    w = np.linspace(0.5, 1.5, ids.size * 3).reshape(ids.size, 3).astype(np.float32)
    spp = model.chunk
    _, jac, _, r_jac = model.residual_jacobian(theta, sel, ids, target, w, (3, 11, 12), spp, spp)
    for k in range(3, 9):
        h = 1e-2
        up = theta.copy()
        up[k] += h
        _, _, _, r_up = model.residual_jacobian(up, sel, ids, target, w, (3, 11, 12), spp, spp)
        np.testing.assert_allclose(jac[:, k], (r_up - r_jac) / h, rtol=2e-3, atol=2e-4)
        v, c = divmod(k - 3, 3)
        rows = np.repeat(ids // npix == v, 3) & (np.arange(ids.size * 3) % 3 == c)
        assert np.all(jac[~rows, k] == 0.0) and np.any(jac[rows, k] != 0.0)


GAINS = np.array([[1.7, 1.4, 0.9], [1.2, 1.0, 0.8]])


def _two_view_gains(small):
    """The small scene from two cameras, 160 pixels each, Kt fitted with a gain per view: the
    model, the pixel ids, theta (gains of 1), and a 16-spp render at seed 99 times GAINS."""
    from glasspt.inverse.weighting import render_all

    scene, side, r = small
    rv = r.with_cameras([scene.camera, side])
    params = parse_params(["glass.Kt"], scene.materials, flag="--fit")
    ids = np.concatenate([np.arange(40, 200), r.npix + np.arange(40, 200)])
    model = PixelModel(rv, params, {}, False, 128, gain_views=2)
    theta = np.array([0.7, 0.5, 0.3, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    return model, ids, theta, render_all(model, ids, theta, 99, 16) * GAINS[ids // r.npix]


def test_initial_gains_are_the_least_squares_gains(small):
    """A target that is a render times known gains per view gives back exactly those gains."""
    r = small[2]
    model, ids, theta, target = _two_view_gains(small)
    data = PixelData(ids, target.astype(np.float32), np.ones((ids.size, 3), np.float32))
    none = np.zeros(ids.size, bool)
    found, from_context = _initial_gains(model, data, theta, 2, r.npix, (99, 99), 16, none)
    np.testing.assert_allclose(found, GAINS.reshape(-1), rtol=1e-5)
    assert not from_context


def test_initial_gains_come_from_the_context_rows_where_a_view_has_enough(small):
    """Rows that no fitted material reaches set their view's start gain alone: the other rows'
    target is off by a factor (a start material's error) that must not leak in. A view with
    fewer than MIN_CONTEXT such rows falls back to all its rows."""
    from glasspt.inverse.stages import MIN_CONTEXT

    r = small[2]
    model, ids, theta, target = _two_view_gains(small)
    local = np.arange(ids.size) % 160
    context = local < MIN_CONTEXT + 4
    off = np.where(context, 1.0, 0.5)[:, None]
    data = PixelData(ids, (target * off).astype(np.float32), np.ones((ids.size, 3), np.float32))
    found, from_context = _initial_gains(model, data, theta, 2, r.npix, (99, 99), 16, context)
    np.testing.assert_allclose(found, GAINS.reshape(-1), rtol=1e-5)
    assert from_context
    few = context & ((ids // r.npix == 0) | (local < MIN_CONTEXT - 1))
    found, from_context = _initial_gains(model, data, theta, 2, r.npix, (99, 99), 16, few)
    np.testing.assert_allclose(found[:3], GAINS[0], rtol=1e-5)
    assert not from_context and np.all(found[3:] < 0.9 * GAINS[1])


def test_target_noise_enters_the_weights(small):
    """Weights are 1 / (render variance at the loop's spp + the target's variance): a target
    variance far above the render's makes them equal; a target variance that grows with the
    pixel's value gives the brighter pixel the smaller weight."""
    scene, _, r = small
    params = parse_params(["glass.Kt"], scene.materials, flag="--fit")
    ids = np.arange(40, 200)
    model = PixelModel(r, params, {}, False, ids.size)
    theta = np.array([0.7, 0.5, 0.3])
    ones = np.ones((ids.size, 3), np.float32)
    big = PixelData(ids, ones * 0.3, ones, target_var=ones * 1e6)
    np.testing.assert_allclose(noise_weights(model, big, theta, 0, 4, 16, 1024), 1.0, rtol=1e-4)
    t = np.where(np.arange(ids.size)[:, None] % 2 == 0, 0.1, 1.0) * ones
    shot = PixelData(ids, t, ones, target_var=10.0 * t)
    w = noise_weights(model, shot, theta, 0, 4, 16, 1024)
    assert np.all(w[0::2].mean(axis=0) > 5.0 * w[1::2].mean(axis=0))


@pytest.mark.slow
def test_two_views_with_gains_recover_the_absorption_and_the_gains(scene_file, tmp_path):
    """32x32, two cameras, each target a 4096-spp render times its own gains (1.7, 1.4, 0.9)
    and (1.2, 1.0, 0.8); fit Kt and the six gains (no ior: no scan) from Kt 0.5 and gains 1.
    Each value within 4 of its reported standard errors of the truth (a calibrated error fails
    that with probability 6e-5 per entry); the report holds each view's images."""
    text = scene_file.read_text().replace("width = 16", "width = 32").replace("height = 16", "height = 32")
    scene_file.write_text(text)
    scene = glasspt.load_scene(scene_file)
    cam_file = tmp_path / "side.toml"
    cam_file.write_text(SIDE_CAMERA)
    r = Renderer(scene)
    gains = GAINS.astype(np.float32)
    t1, _ = r.render(4096, seed=12345)
    t2, _ = r.with_cameras([glasspt.scene.load_camera(cam_file, scene.film)]).render(4096, seed=777)
    out = tmp_path / "fit"
    res = glasspt.fit(scene, t1 * gains[0], ["glass.Kt"], views=[glasspt.View(cam_file, t2 * gains[1])],
                      fit_gain=True, init={"glass.Kt": 0.5}, step_paths=64 * 329 * 2, seed=0, out_dir=out)
    assert res.names[3:] == [f"{v}.gain[{c}]" for v in ("scene", "side") for c in range(3)]
    truth = np.concatenate([[0.7, 0.5, 0.3], gains.reshape(-1)])
    assert np.all(np.abs(res.value - truth) <= 4.0 * res.stderr), (res.value.tolist(), res.stderr.tolist())
    np.testing.assert_allclose(res.gains, res.value[3:].reshape(2, 3))
    assert res.material_values() == {"glass": {"Kt": pytest.approx(res.value[:3].tolist())}}
    for name in ("fitted_scene.exr", "fitted_side.png", "residual_side.exr"):
        assert (out / name).is_file(), name


@pytest.mark.parametrize("case, words", [
    ("no_target", "give --target or at least one --view"),
    ("view_form", "expected CAMERA.toml:TARGET or CAMERA.toml:TARGET:MASK"),
    ("view_camera", "camera file"),
    ("gain_luminance", "--fit-gain: the target"),
    ("noise_form", "--target-noise"),
    ("noise_negative", "--target-noise: expected GAIN,READ with both >= 0"),
    ("mask_without_target", "--mask: belongs to --target"),
    ("mixed_channels", "every view's target must be RGB, or every one luminance"),
    ("view_size", "target is 8x16 but the fit renders 16x16"),
    ("view_aspect", "view wide: its camera is calibrated for 32x16 images but the fit renders 16x16"),
])
def test_bad_view_and_gain_inputs_are_one_line_errors(case, words, scene_file, tmp_path, capsys):
    rgb_file = write_raw(tmp_path / "rgb.exr", {c: np.full((16, 16), 0.5, np.float32) for c in "RGB"})
    y_file = write_raw(tmp_path / "y.exr", {"Y": np.full((16, 16), 0.5, np.float32)})
    small_file = write_raw(tmp_path / "small.exr", {c: np.full((16, 8), 0.5, np.float32) for c in "RGB"})
    cam = tmp_path / "side.toml"
    cam.write_text(SIDE_CAMERA)
    wide = tmp_path / "wide.toml"
    wide.write_text(WIDE_CAMERA)
    base = ["fit", str(scene_file), "--fit", "glass.Kt", "--out", str(tmp_path / "out")]
    args = {
        "no_target": [],
        "view_form": ["--view", f"{cam}"],
        "view_camera": ["--target", str(rgb_file), "--view", f"{tmp_path / 'none.toml'}:{rgb_file}"],
        "gain_luminance": ["--target", str(y_file), "--fit-gain"],
        "noise_form": ["--target", str(rgb_file), "--target-noise", "1e-4"],
        "noise_negative": ["--target", str(rgb_file), "--target-noise=-1,0"],
        "mask_without_target": ["--view", f"{cam}:{rgb_file}", "--mask", str(rgb_file)],
        "mixed_channels": ["--target", str(rgb_file), "--view", f"{cam}:{y_file}"],
        "view_size": ["--target", str(rgb_file), "--view", f"{cam}:{small_file}"],
        "view_aspect": ["--target", str(rgb_file), "--view", f"{wide}:{rgb_file}"],
    }[case]
    code, err = run_cli(base + args, capsys)
    assert code == 2
    assert err.count("\n") == 0 and err.startswith("glasspt: error:"), err
    assert words in err, err
    if case == "view_camera":
        assert "none.toml" in err
    if case == "view_size":
        assert str(small_file) in err


def test_cli_fits_two_png_views_with_gains_and_a_noise_model(scene_file, tmp_path, capsys):
    """The command line end to end on 16-bit sRGB PNG photographs of two views: --view,
    --fit-gain and --target-noise reach the fit, and the report names every view's entries and
    images (a short loop: this checks the wiring, not the accuracy)."""
    import json

    from glasspt.io.png import write_png16

    scene = glasspt.load_scene(scene_file)
    cam = tmp_path / "side.toml"
    cam.write_text(SIDE_CAMERA)
    r = Renderer(scene)
    for name, rv in (("front", r), ("side", r.with_cameras([glasspt.scene.load_camera(cam, scene.film)]))):
        img, _ = rv.render(64, seed=5)
        write_png16(tmp_path / f"{name}.png", np.clip(img * np.array([0.5, 0.4, 0.3]), 0.0, 1.0))
    out = tmp_path / "fit"
    code = glasspt.cli.main(["fit", str(scene_file), "--fit", "glass.Kt", "--target", str(tmp_path / "front.png"),
                             "--view", f"{cam}:{tmp_path / 'side.png'}", "--fit-gain", "--target-noise", "1e-4,1e-6",
                             "--step-paths", "20000", "--average", "2", "--max-steps", "6", "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["views"] == ["scene", "side"] and summary["gain_entries"] == 6
    assert list(summary["parameters"])[3:] == [f"{v}.gain[{c}]" for v in ("scene", "side") for c in range(3)]
    assert summary["settings"]["target_noise"] == [1e-4, 1e-6]
    for name in ("fitted_scene.exr", "fitted_side.png", "residual_scene.png", "residual_side.exr"):
        assert (out / name).is_file(), name
