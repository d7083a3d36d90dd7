"""``glasspt fit``: bad inputs get one-line errors; the bounds keep parameters physical; the
standard errors follow from J and r; a small fit recovers ior and Kt."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenEXR
import pytest

from glasspt.cli import main
from glasspt.inverse.bounds import bounds_for
from glasspt.inverse.solver import bounded_step, covariance, parabola_minimum, parabola_minimum_stderr

SCENE = """
[film]
width = 16
height = 16
[camera]
eye = [0.0, 1.0, 3.0]
target = [0.0, 1.0, 0.0]
fov = 30.0
[render]
spp = 4
max_depth = 6
[materials.red]
Kd = [0.8, 0.1, 0.1]
[materials.blue]
Kd = [0.1, 0.2, 0.8]
[materials.light]
emission = 6.0
[materials.glass]
Ks = 1.0
Kt = [0.7, 0.5, 0.3]
ior = 1.5
alpha = 1e4
[[shapes]]
type = "quad"
corner = [-2.0, -1.0, -1.0]
edge1 = [2.0, 0.0, 0.0]
edge2 = [0.0, 4.0, 0.0]
material = "red"
[[shapes]]
type = "quad"
corner = [0.0, -1.0, -1.0]
edge1 = [2.0, 0.0, 0.0]
edge2 = [0.0, 4.0, 0.0]
material = "blue"
[[shapes]]
type = "sphere"
center = [0.0, 2.4, 1.5]
radius = 0.4
material = "light"
[[shapes]]
type = "sphere"
center = [0.0, 1.0, 0.0]
radius = 0.5
material = "glass"
"""


def write_raw(path: Path, channels: dict[str, np.ndarray]) -> Path:
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 channels).write(str(path))
    return path


@pytest.fixture()
def scene_file(tmp_path) -> Path:
    p = tmp_path / "small.toml"
    p.write_text(SCENE)
    return p


def rgb(h=16, w=16, value=0.5) -> dict[str, np.ndarray]:
    return {c: np.full((h, w), value, np.float32) for c in "RGB"}


def run_cli(args, capsys) -> tuple[int, str]:
    code = main(args)
    err = capsys.readouterr().err.strip()
    return code, err


@pytest.mark.parametrize("case, words", [
    ("size", "target is 8x16 but the fit renders 16x16"),
    ("channels", "missing channel(s) B"),
    ("nan", "NaN/Inf"),
    ("mask_size", "mask is 4x4 but the fit renders 16x16"),
    ("material", "unknown material 'nope'"),
    ("field", "unknown field 'roughness'"),
    ("init_range", "outside its range"),
    ("init_form", "expected MATERIAL.FIELD=VALUE"),
    ("range_outside", "must lie inside the physical range"),
    ("devices", "--devices: 64 requested"),
    ("scan_spp", "--scan-spp: expected a positive integer, got 0"),
    ("polish_jacobian_spp", "--polish-jacobian-spp: expected a positive integer, got -8"),
])
def test_bad_fit_inputs_are_one_line_errors(case, words, scene_file, tmp_path, capsys):
    target = tmp_path / "target.exr"
    mask = None
    fits = ["glass.ior", "glass.Kt"]
    extra: list[str] = []
    if case == "size":
        write_raw(target, rgb(16, 8))
    elif case == "channels":
        write_raw(target, {"R": np.ones((16, 16), np.float32), "G": np.ones((16, 16), np.float32)})
    elif case == "nan":
        ch = rgb()
        ch["G"][3, 4] = np.nan
        write_raw(target, ch)
    else:
        write_raw(target, rgb())
    if case == "mask_size":
        mask = write_raw(tmp_path / "mask.exr", {"Y": np.ones((4, 4), np.float32)})
        extra = ["--mask", str(mask)]
    if case == "material":
        fits = ["nope.ior"]
    if case == "field":
        fits = ["glass.roughness"]
    if case == "init_range":
        extra = ["--init", "glass.ior=3.5"]
    if case == "init_form":
        extra = ["--init", "glass.ior"]
    if case == "range_outside":
        extra = ["--range", "glass.Kt=0.2,1.5"]
    if case == "devices":
        extra = ["--devices", "64"]
    if case == "scan_spp":
        extra = ["--scan-spp", "0"]
    if case == "polish_jacobian_spp":
        extra = ["--polish-jacobian-spp", "-8"]
    args = ["fit", str(scene_file), "--target", str(target), "--out", str(tmp_path / "out")]
    for f in fits:
        args += ["--fit", f]
    code, err = run_cli(args + extra, capsys)
    assert code == 2
    assert err.count("\n") == 0 and err.startswith("glasspt: error:"), err
    assert words in err, err
    if case in ("size", "channels", "nan"):
        assert str(target) in err


def test_bounds_keep_values_inside_and_round_trip():
    b = bounds_for(["ior", "Kt", "Kt", "Kt", "alpha"], {0: (1.1, 2.0)})
    theta = np.array([1.37, 0.9, 0.1, 1.0, 250.0])
    z = b.to_z(theta)
    back = np.asarray(b.to_theta(z), np.float64)
    np.testing.assert_allclose(back[:3], theta[:3], rtol=1e-5)
    assert back[3] == pytest.approx(1.0, abs=2e-6)  # the open end, moved inside by 1e-6
    assert back[4] == pytest.approx(250.0, rel=1e-5)
    wild = np.asarray(b.to_theta(np.array([40.0, -40.0, 40.0, 0.0, -30.0], np.float32)))
    assert 1.1 <= wild[0] <= 2.0 and 0.0 <= wild[1] <= 1.0 and wild[4] >= 0.0


def test_covariance_matches_ordinary_least_squares():
    """For a linear model with independent noise, the classical covariance is s^2 (X^T X)^-1 and
    the robust one agrees with it to sampling error when the noise is homoscedastic."""
    rng = np.random.default_rng(0)
    x = rng.standard_normal((3000, 2))
    r = 0.1 * rng.standard_normal(3000)
    robust, classical = covariance(x, r, channels=1)
    expected = (r @ r / (3000 - 2)) * np.linalg.inv(x.T @ x)
    np.testing.assert_allclose(classical, expected, rtol=1e-10)
    # The robust variance is a mean of x^2 r^2 over n = 3000 rows; for Gaussian x and r its
    # relative standard deviation is sqrt((E[x^4] E[r^4] - 1) / n) = sqrt(8 / n) = 5.2%, so
    # 15% is a 3-sigma bound (the seed is fixed).
    np.testing.assert_allclose(np.diag(robust), np.diag(classical), rtol=0.15)


def test_covariance_of_several_jacobians_uses_their_cross_products():
    """With noisy Jacobian estimates J_i = X + E_i, the normal matrix is the mean of J_i^T J_j
    over pairs i != j (each unbiased for X^T X), not J^T J (which adds E^T E). Checked against
    the explicit pair mean, and against X^T X: the noise (0.7 per entry, as large as the
    signal) would inflate a single J^T J by 1.5x, while one pair's diagonal has relative error
    sqrt((2 * 0.49 + 0.49^2) / 3000) = 2.0% (x e_1 + x e_2 + e_1 e_2 per row), and the mean
    of the 3 pairs no more, so 8% is a 4-sigma bound."""
    rng = np.random.default_rng(1)
    x = rng.standard_normal((3000, 2))
    jacs = [x + 0.7 * rng.standard_normal(x.shape) for _ in range(3)]
    r = 0.1 * rng.standard_normal(3000)
    _, classical = covariance(jacs[0], r, 1, jacs[1:])
    pairs = [jacs[i].T @ jacs[j] for i in range(3) for j in range(3) if i != j]
    a = np.mean(pairs, axis=0)
    s2 = r @ r / (3000 - 2)
    np.testing.assert_allclose(classical, s2 * np.linalg.inv(a), rtol=1e-9)
    np.testing.assert_allclose(np.diag(a), np.diag(x.T @ x), rtol=0.08)
    assert np.all(np.diag(jacs[0].T @ jacs[0]) > 1.3 * np.diag(x.T @ x))


def test_scan_minimum_stderr_matches_the_spread_of_minima():
    """Each of K = 300 pixels has a loss 0.5 (a_p (x - 1.25) + e_p)^2 along x, e_p ~ N(0, 1), on
    5 points: the minimum is the least-squares x, whose variance is 1 / sum a_p^2. Over 400
    replicates (fixed seed) the mean estimated variance must match the spread of the minima;
    the spread's own relative error is sqrt(2 / 399) = 7%, so 25% is a 3.5-sigma bound, and
    the mean z^2 (relative error about sqrt(2 / 400) = 7% too) must be within 25% of 1."""
    rng = np.random.default_rng(3)
    x = np.linspace(1.22, 1.28, 5)
    a = rng.normal(0.0, 10.0, 300)  # s.d. of the minimum 0.006, inside the 0.03 half-width
    minima, variances = [], []
    for _ in range(400):
        e = rng.normal(0.0, 1.0, a.size)
        per_pixel = 0.5 * (a[None, :] * (x[:, None] - 1.25) + e[None, :]) ** 2
        minima.append(parabola_minimum(x, per_pixel.sum(1)))
        variances.append(parabola_minimum_stderr(x, per_pixel) ** 2)
    minima, variances = np.array(minima), np.array(variances)
    truth = 1.0 / np.sum(a**2)
    assert np.all(np.isfinite(variances))
    assert abs(minima.var() / truth - 1.0) < 0.25
    assert abs(variances.mean() / minima.var() - 1.0) < 0.25
    assert abs(np.mean((minima - 1.25) ** 2 / variances) - 1.0) < 0.25


def test_bounded_step_matches_a_bounded_least_squares_solver():
    """The profiled scans' step of the other entries, kept in their ranges, against scipy's
    lsq_linear on random problems where no bound, one bound or two bounds bind."""
    from scipy.optimize import lsq_linear

    rng = np.random.default_rng(5)
    for hi0, hi1 in ((1.0, 1.0), (0.3, 1.0), (0.3, -0.3)):
        jac = rng.normal(size=(200, 3))
        r = -(jac @ np.array([0.5, -0.2, 0.1])) + 0.05 * rng.normal(size=200)
        lo, hi = -np.ones(3), np.array([hi0, hi1, 1.0])
        got = bounded_step(jac, r, lo, hi)
        want = lsq_linear(jac, -r, bounds=(lo, hi)).x
        np.testing.assert_allclose(got, want, atol=1e-6)


def test_chunked_pixel_render_is_the_same_estimator(scene_file):
    """The fit renders ``n_chunks`` chunks of samples in a loop (one compile for every spp): the
    same sample indices, so the same paths and the same numbers (up to float summation order)
    as the plain pixel render at that spp, in value and in the Kt tangent. Kt's channels are
    separable in the render, exactly."""
    import jax
    import jax.numpy as jnp

    import glasspt
    from glasspt.integrator.render import Renderer
    from glasspt.params import parse_params, set_vector

    scene = glasspt.load_scene(scene_file)
    r = Renderer(scene, rr_depth=scene.settings.max_depth + 1)
    params = parse_params(["glass.Kt"], scene.materials, flag="--fit")
    ids = jnp.arange(40, 200, 3, dtype=jnp.int32)
    kt = jnp.asarray([0.7, 0.5, 0.3], jnp.float32)
    sel = jax.lax.stop_gradient(set_vector(r.materials, params, kt))

    def plain(x):
        return r.render_pixels_jax(set_vector(r.materials, params, x), ids, 12, 3, select=sel)

    def chunked(x):
        return r.render_pixels_chunks_jax(set_vector(r.materials, params, x), ids, 4, jnp.int32(3), 3, select=sel)

    v1, t1 = jax.jvp(plain, (kt,), (jnp.ones(3),))
    v2, t2 = jax.jvp(chunked, (kt,), (jnp.ones(3),))
    assert float(jnp.max(v1)) > 0 and float(jnp.max(jnp.abs(t1))) > 0
    np.testing.assert_allclose(np.asarray(v2), np.asarray(v1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(t2), np.asarray(t1), rtol=1e-4, atol=1e-6)
    # Kt is channel-separable (the fit takes its three Jacobian columns from the one tangent of
    # ones above): channel c of Kt moves channel c of the render only.
    for c in range(3):
        _, tc = jax.jvp(plain, (kt,), (jnp.eye(3)[c],))
        others = [d for d in range(3) if d != c]
        assert float(jnp.max(jnp.abs(tc[:, others]))) == 0.0
        np.testing.assert_allclose(np.asarray(tc[:, c]), np.asarray(t1[:, c]), rtol=1e-5, atol=1e-7)


@pytest.mark.slow
def test_small_fit_recovers_ior_and_kt(scene_file, tmp_path):
    """32x32, a smooth glass sphere before a red/blue backdrop. Target: 1024 spp at the scene's
    values (ior 1.5, Kt (0.7, 0.5, 0.3)); fit: 16 spp (64 in the polish and the errors) from ior
    scanned over (1, 3) and Kt 0.5, residuals weighted by inverse variance.
    Each fitted value must lie within 4 of its reported (robust) standard errors of the truth:
    for a calibrated error that fails with probability 6e-5 per entry. The output folder must
    hold every file the report promises."""
    import glasspt
    from glasspt.integrator.render import Renderer

    text = scene_file.read_text().replace("width = 16", "width = 32").replace("height = 16", "height = 32")
    scene_file.write_text(text)
    scene = glasspt.load_scene(scene_file)
    target, _ = Renderer(scene).render(1024, seed=12345)
    out = tmp_path / "fit"
    res = glasspt.fit(scene, target, ["glass.ior", "glass.Kt"], init={"glass.Kt": 0.5}, spp=16,
                      polish_spp=64, seed=0, out_dir=out)
    truth = np.array([1.5, 0.7, 0.5, 0.3])
    err = np.abs(res.value - truth)
    assert np.all(err <= 4.0 * res.stderr), (res.value.tolist(), res.stderr.tolist())
    assert np.all(res.stderr > 0) and np.all(np.isfinite(res.stderr))
    import json

    summary = json.loads((out / "summary.json").read_text())
    assert summary["parameters"]["glass.ior"]["stderr"] == pytest.approx(res.stderr[0])
    assert "stderr_jacobian" in summary["parameters"]["glass.ior"]
    assert summary["parameters"]["glass.ior"]["stderr_polish_seeds"] > 0
    assert summary["stop_reason"].startswith("mean of the last 3 of 4 polish steps")
    for name in ("summary.json", "history.json", "scan.json", "convergence.png", "scan.png",
                 "fitted.exr", "fitted.png", "residual.exr", "residual.png"):
        assert (out / name).is_file(), name


def test_ior_column_is_the_mean_of_two_independent_differences(scene_file):
    """The ior column is the mean of two forward differences with independent seeds, c_1 (at the
    Jacobian's seed) and c_2 (that plus FD_SECOND_SEED_OFFSET); its gain is (c_1 . c_2) / |mean|^2
    clipped to [FD_GAIN_MIN, 1], and ``corrected`` scales the column by it and nothing else.
    Rebuilt here from plain residual renders at the same seeds, so a wrong seed, step or
    formula shows (the two sides are one estimator; only float summation order differs)."""
    import jax
    import jax.numpy as jnp

    import glasspt
    from glasspt.inverse.inputs import Target
    from glasspt.inverse.problem import FD_GAIN_MIN, FD_SECOND_SEED_OFFSET, FitProblem
    from glasspt.inverse.bounds import bounds_for
    from glasspt.integrator.render import Renderer
    from glasspt.params import parse_params, set_vector

    scene = glasspt.load_scene(scene_file)
    r = Renderer(scene, rr_depth=scene.settings.max_depth + 1)
    params = parse_params(["glass.ior", "glass.Kt"], scene.materials, flag="--fit")
    theta = np.array([1.5, 0.7, 0.5, 0.3])
    sel = jax.lax.stop_gradient(set_vector(r.materials, params, jnp.asarray(theta, jnp.float32)))
    target = np.full((16, 16, 3), 0.3, np.float32)
    h = 0.01
    prob = FitProblem(r, params, bounds_for(["ior", "Kt", "Kt", "Kt"], {}), Target("<t>", target),
                      np.ones((16, 16), np.float32), 8, 3, sel, np.arange(60, 200), {0: h})
    jac_seed = 11
    res, jac, gain = prob.residual_jacobian_gain(jnp.asarray(theta, jnp.float32), jac_seed)
    th_h = theta.copy()
    th_h[0] += h
    cols = []
    for s in (jac_seed, jac_seed + FD_SECOND_SEED_OFFSET):
        r0 = np.asarray(prob.residual(jnp.asarray(theta, jnp.float32), seed=s), np.float64)
        r1 = np.asarray(prob.residual(jnp.asarray(th_h, jnp.float32), seed=s), np.float64)
        cols.append((r1 - r0) / h)
    mean = 0.5 * (cols[0] + cols[1])
    assert np.linalg.norm(mean) > 0
    np.testing.assert_allclose(np.asarray(jac)[:, 0], mean, rtol=1e-3, atol=1e-3 * np.abs(mean).max())
    want_gain = np.clip(cols[0] @ cols[1] / (mean @ mean), FD_GAIN_MIN, 1.0)
    assert float(gain[0]) == pytest.approx(want_gain, rel=1e-3)
    np.testing.assert_array_equal(np.asarray(gain)[1:], 1.0)
    np.testing.assert_allclose(np.asarray(prob.residual(jnp.asarray(theta, jnp.float32))), np.asarray(res),
                               rtol=1e-5, atol=1e-6)
    _, jac_c = prob.residual_and_jacobian(jnp.asarray(theta, jnp.float32), jac_seed, corrected=True)
    np.testing.assert_allclose(np.asarray(jac_c)[:, 0], np.asarray(jac)[:, 0] * float(gain[0]), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(jac_c)[:, 1:], np.asarray(jac)[:, 1:], rtol=1e-6)


def test_jacobian_renders_at_its_own_spp(scene_file):
    """A problem with ``jacobian_spp`` below its ``spp`` (the polish's) gives the residuals of a
    render at ``spp`` and the Jacobian (forward mode and ior's differences alike) of renders at
    ``jacobian_spp``: the same as two problems at those spp, each computing both. Deterministic
    (fixed seeds); only float summation order could differ."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    import glasspt
    from glasspt.inverse.inputs import Target
    from glasspt.inverse.problem import FitProblem
    from glasspt.inverse.bounds import bounds_for
    from glasspt.integrator.render import Renderer
    from glasspt.params import parse_params, set_vector

    scene = glasspt.load_scene(scene_file)
    r = Renderer(scene, rr_depth=scene.settings.max_depth + 1)
    params = parse_params(["glass.ior", "glass.Kt"], scene.materials, flag="--fit")
    theta = jnp.asarray([1.5, 0.7, 0.5, 0.3], jnp.float32)
    sel = jax.lax.stop_gradient(set_vector(r.materials, params, theta))
    low = FitProblem(r, params, bounds_for(["ior", "Kt", "Kt", "Kt"], {}), Target("<t>", np.full((16, 16, 3), 0.3,
                     np.float32)), np.ones((16, 16), np.float32), 8, 3, sel, np.arange(60, 200), {0: 0.01})
    high = dataclasses.replace(low, spp=24, jacobian_spp=None)
    split = dataclasses.replace(low, spp=24, jacobian_spp=8)
    assert (split.spp, split.jacobian_spp, high.jacobian_spp) == (24, 8, 24)
    r_low, j_low, g_low = low.residual_jacobian_gain(theta, 11)
    r_high, j_high, _ = high.residual_jacobian_gain(theta, 11)
    r_split, j_split, g_split = split.residual_jacobian_gain(theta, 11)
    assert not np.allclose(np.asarray(r_low), np.asarray(r_high), rtol=1e-3)
    assert not np.allclose(np.asarray(j_low), np.asarray(j_high), rtol=1e-3)
    np.testing.assert_allclose(np.asarray(r_split), np.asarray(r_high), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(j_split), np.asarray(j_low), rtol=1e-4, atol=1e-5 * np.abs(j_low).max())
    np.testing.assert_allclose(np.asarray(g_split), np.asarray(g_low), rtol=1e-4)
