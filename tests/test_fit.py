"""``glasspt fit``: each stage on a problem with a known answer (the global step on a synthetic
loss with known basins and noise, the loop and its errors on a linear model with known noise,
the seed streams, the pixel draws, the coordinates), the residual model's columns, every bad
input's one-line error, and a small end-to-end fit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenEXR
import pytest

from glasspt.cli import main
from glasspt.inverse.basin import Scan, bounded_step, margin
from glasspt.inverse.config import FitConfig
from glasspt.inverse.coords import Coordinates
from glasspt.inverse.errors import half_normals, pool
from glasspt.inverse.pixels import PixelData, draw
from glasspt.inverse.seeds import Stream, seed_of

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
    ("scan_spp", "--scan-spp: expected a positive number, got 0"),
    ("scan_max_spp", "--scan-max-spp: 16 is below --scan-spp 32"),
    ("average", "--average: expected a positive number, got 0"),
    ("jacobian_fraction", "--jacobian-fraction: expected a fraction in (0, 1], got 2.0"),
    ("max_steps", "--max-steps: 4 leaves no room for 3 burn-in and 10 averaged steps"),
    ("step_paths", "--step-paths: expected a positive number, got -5"),
    ("roi", "--roi-threshold: expected a fraction in (0, 1], got 0.0"),
])
def test_bad_fit_inputs_are_one_line_errors(case, words, scene_file, tmp_path, capsys):
    target = tmp_path / "target.exr"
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
    extra = {"mask_size": ["--mask", str(write_raw(tmp_path / "mask.exr", {"Y": np.ones((4, 4), np.float32)}))],
             "init_range": ["--init", "glass.ior=3.5"], "init_form": ["--init", "glass.ior"],
             "range_outside": ["--range", "glass.Kt=0.2,1.5"], "devices": ["--devices", "64"],
             "scan_spp": ["--scan-spp", "0"], "scan_max_spp": ["--scan-max-spp", "16"],
             "average": ["--average", "0"], "jacobian_fraction": ["--jacobian-fraction", "2"],
             "max_steps": ["--max-steps", "4"], "step_paths": ["--step-paths", "-5"],
             "roi": ["--roi-threshold", "0"]}.get(case, [])
    if case == "material":
        fits = ["nope.ior"]
    if case == "field":
        fits = ["glass.roughness"]
    args = ["fit", str(scene_file), "--target", str(target), "--out", str(tmp_path / "out")]
    for f in fits:
        args += ["--fit", f]
    code, err = run_cli(args + extra, capsys)
    assert code == 2
    assert err.count("\n") == 0 and err.startswith("glasspt: error:"), err
    assert words in err, err
    if case in ("size", "channels", "nan"):
        assert str(target) in err


def test_config_rejects_unknown_settings():
    import glasspt
    from glasspt.errors import UsageError

    with pytest.raises(UsageError, match="unexpected keyword argument 'polish_spp'"):
        glasspt.fit("scene.toml", np.zeros((2, 2, 3)), ["glass.ior"], polish_spp=8)


def test_coordinates_round_trip_and_fold_back_into_range():
    """Kt maps to sigma = -log Kt, alpha to log alpha, ior stays; a step past an end is reflected
    back (d theta / d u changes sign there, keeping its size)."""
    import jax.numpy as jnp

    c = Coordinates(("ior", "Kt", "Kt", "alpha"), np.array([1.0, 0.0, 0.0, 0.0]), np.array([3.0, 1.0, 1.0, np.inf]))
    theta = np.array([1.25, 0.9, 1.0, 1e4])
    u = c.to_internal(theta)
    np.testing.assert_allclose(u, [1.25, -np.log(0.9), 0.0, np.log(1e4)], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(c.to_theta(jnp.asarray(u, jnp.float32))), theta, rtol=1e-5)
    out = np.asarray(c.to_theta(jnp.asarray([3.2, -0.1, 0.05, 9.0], jnp.float32)))
    np.testing.assert_allclose(out, [2.8, np.exp(-0.1), np.exp(-0.05), np.exp(9.0)], rtol=1e-5)
    d = np.asarray(c.dtheta_du(jnp.asarray([3.2, -0.1, 0.05, 9.0], jnp.float32)))
    np.testing.assert_allclose(d, [-1.0, np.exp(-0.1), -np.exp(-0.05), np.exp(9.0)], rtol=1e-5)


def test_seed_streams_are_distinct_and_reproducible():
    """Each (stream, index) names its own seed, the same pair the same one; over all streams and
    64 indices of two fit seeds no two of the 2 x 10 x 64 seeds coincide (for independent
    uniform uint32 seeds a collision has probability about 1280^2 / 2^33 = 2e-4)."""
    seeds = {(fs, s, i): seed_of(fs, s, i) for fs in (0, 1) for s in Stream for i in range(64)}
    assert len(set(seeds.values())) == len(seeds)
    assert seed_of(0, Stream.RESIDUAL, 3) == seeds[(0, Stream.RESIDUAL, 3)]


def test_seed_streams_give_independent_renders(scene_file):
    """Two streams' renders of the same pixels have uncorrelated noise: with two further
    independent renders c, d, the differences a - c and b - d have zero expected correlation
    when the four seeds give independent renders (a shared seed would correlate them). Glass
    renders have heavy-tailed pixel noise (a few bright paths), under which Pearson's
    correlation scatters far more than 1 / sqrt(N); Spearman's rank correlation of independent
    samples has standard deviation 1 / sqrt(N - 1) whatever the tails, so |rho| < 4 / sqrt(N)
    fails with probability about 6e-5. The same seed twice gives the same render."""
    from scipy.stats import spearmanr

    import glasspt
    from glasspt.integrator.render import Renderer

    scene = glasspt.load_scene(scene_file)
    r = Renderer(scene, rr_depth=scene.settings.max_depth + 1)
    ids = np.arange(r.npix)
    render = lambda seed: np.asarray(r.render_pixels_jax(r.materials, ids, 8, seed), np.float64)  # noqa: E731
    a, b = render(seed_of(0, Stream.RESIDUAL, 0)), render(seed_of(0, Stream.JACOBIAN, 0))
    c, d = render(seed_of(0, Stream.CHECK, 0)), render(seed_of(0, Stream.WEIGHTS, 0))
    na, nb = (a - c).reshape(-1), (b - d).reshape(-1)
    live = (np.abs(na) + np.abs(nb)) > 0
    rho = spearmanr(na[live], nb[live])[0]
    assert abs(rho) < 4.0 / np.sqrt(live.sum()), rho
    np.testing.assert_array_equal(render(seed_of(0, Stream.RESIDUAL, 0)), a)


def test_stratified_draw_covers_every_stratum_with_equal_probability():
    """1000 positions, draws of 100: one per stratum of 10 consecutive positions, each position
    drawn in 10% of 2000 draws: counts Binomial(2000, 0.1), mean 200, s.d. 13.4; all 1000
    within 5 s.d. fails with probability below 1e-3. Fewer positions than the draw: all of
    them, padded and marked invalid."""
    rng = np.random.default_rng(0)
    positions = np.arange(1000)
    counts = np.zeros(1000)
    for _ in range(2000):
        pick, valid = draw(positions, 100, rng)
        assert valid.all() and np.all(pick // 10 == np.arange(100))
        counts[pick] += 1
    assert np.all(np.abs(counts - 200) < 5 * 13.4)
    pick, valid = draw(np.arange(7), 10, rng)
    np.testing.assert_array_equal(pick[:7], np.arange(7))
    assert valid.tolist() == [True] * 7 + [False] * 3


def test_bounded_step_matches_a_bounded_least_squares_solver():
    """The global step's profile of the other entries, kept in their ranges, against scipy's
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


def test_margin_is_the_least_gap_to_another_basin_over_its_noise():
    """Candidates 0..5 with losses (3, 1, 2, 5, 4, 9): the best (1) climbs to 2 and 5, then
    falls to 4: the best basin is candidates 0 to 3, the other basin holds 4 and 5. Candidate
    4's two renders' per-block margins differ by (1, -1): noise sqrt((1 + 1) / 4), z = 3 /
    sqrt(0.5) = 4.2 (candidate 5 has no noise). Give candidate 5 (gap 8) a noise of
    sqrt((10^2 + 10^2) / 4) = 7.07 and the margin is its z = 1.13, though its loss is the
    higher: the noise leaves it plausible. A window whose loss only climbs from its best holds
    one basin: z is inf."""
    loss = np.array([3.0, 1.0, 2.0, 5.0, 4.0, 9.0])
    d_a, d_b = np.zeros((6, 2)), np.zeros((6, 2))
    d_a[4], d_b[4] = [3.0, 2.0], [2.0, 3.0]
    z, noise, basin = margin(loss, d_a, d_b, 1)
    assert basin.tolist() == [True, True, True, True, False, False]
    assert z == pytest.approx(3.0 / np.sqrt(0.5)) and noise[4] == pytest.approx(np.sqrt(0.5))
    d_a[5], d_b[5] = [10.0, 0.0], [0.0, 10.0]
    z, noise, _ = margin(loss, d_a, d_b, 1)
    assert z == pytest.approx(8.0 / np.sqrt(50.0)) and noise[5] == pytest.approx(np.sqrt(50.0))
    z, _, basin = margin(np.array([3.0, 1.0, 2.0, 5.0]), np.zeros((4, 2)), np.zeros((4, 2)), 1)
    assert z == float("inf") and basin.all()


class _ShiftModel:
    """A stand-in for the renderer with a known loss along ior: a 1-D film of 256 pixels whose
    image g(x) = sin(2 pi x / 8) + 0.6 sin(2 pi x / 64) moves by 40 px per unit of ior, the
    target being the image at ior 1.5. The fine pattern realigns every 0.2 in ior (shallow
    false basins at 1.3, 1.7, ...), the coarse one does not: the true basin is the only deep
    one, and much narrower than the first level's 0.087 spacing at the single-pixel scale.
    Render noise: standard deviation ``noise`` at 32 spp, falling as 1 / sqrt(spp), the same at
    every ior for one seed (common random numbers) plus a fifth of it that is not."""

    pixels = 256

    def __init__(self, noise: float):
        self.noise = noise
        self.renders = []

    def spp_of(self, spp):
        return int(spp)

    def select_table(self, theta):
        return None

    def image(self, theta, select, ids, seed, spp):
        self.renders.append(spp)
        x = ids.astype(np.float64) + 40.0 * (theta[0] - 1.5)
        g = np.sin(2 * np.pi * x / 8) + 0.6 * np.sin(2 * np.pi * x / 64)
        common = np.random.default_rng(seed).normal(size=ids.size)
        own = np.random.default_rng([seed, int(theta[0] * 1e6)]).normal(size=ids.size)
        value = g + self.noise * np.sqrt(32.0 / spp) * (common + 0.2 * own)
        return np.repeat(value[:, None], 3, axis=1)


def _shift_scan(noise: float, seed: int) -> tuple[float, list]:
    model = _ShiftModel(noise)
    ids = np.arange(256)
    x = ids.astype(np.float64)
    target = np.sin(2 * np.pi * x / 8) + 0.6 * np.sin(2 * np.pi * x / 64)
    data = PixelData(ids, np.repeat(target[:, None], 3, axis=1), np.ones((256, 3)))
    coords = Coordinates(("ior",), np.array([1.0]), np.array([3.0]))
    scan = Scan(model, data, coords, width=256, config=FitConfig(seed=seed))
    theta, levels = scan.find(np.array([2.0]), 0, [], np.arange(256))
    return float(theta[0]), levels, model


@pytest.mark.parametrize("seed", range(8))
def test_global_step_finds_the_narrow_true_basin(seed):
    """From ior 2.0, with noise that swamps the basins at 32 spp, the global step lands in the
    true basin for every seed (within 0.05 of 1.5: a quarter of the way to the nearest false
    basin, and one capped loop step), and it raised the spp of some level to get there."""
    value, levels, model = _shift_scan(noise=3.0, seed=seed)
    assert abs(value - 1.5) <= 0.05, [(lv.best, lv.spp, lv.margin_z) for lv in levels]
    assert levels[-1].block <= 2 and max(lv.spp for lv in levels) > 32


def test_global_step_without_noise_spends_the_least_spp():
    """Without noise every level stops at its first round, and the last lands within its
    spacing of the truth, that spacing within a capped loop step (max_step x 0.05) of it."""
    value, levels, _ = _shift_scan(noise=1e-4, seed=0)
    spacing = levels[-1].values[1] - levels[-1].values[0]
    assert abs(value - 1.5) <= spacing and 2.0 * spacing <= 0.05
    assert all(lv.spp == 32 for lv in levels)


class _AbsorbedShiftModel(_ShiftModel):
    """:class:`_ShiftModel`'s film seen through an absorber: entries (ior, Kt), the image
    Kt^3 g(x), so that the profile's linearised step in sigma = -log Kt overshoots far from
    the truth (0.9); the two renders' noise is independent (s.d. ``noise``)."""

    def residual_jacobian(self, theta, select, ids, target, w, seeds, spp, jac_spp, entries=None, second=False):
        x = ids.astype(np.float64) + 40.0 * (theta[0] - 1.5)
        g = np.sin(2 * np.pi * x / 8) + 0.6 * np.sin(2 * np.pi * x / 64)
        rows = []
        for sd in (seeds[0], seeds[1]):
            value = theta[1] ** 3 * g + self.noise * np.random.default_rng(sd).normal(size=ids.size)
            rows.append((np.repeat(value[:, None], 3, axis=1) - target).reshape(-1) * w.reshape(-1))
        jac = np.zeros((rows[0].size, 2))
        jac[:, 1] = np.repeat(3.0 * theta[1] ** 2 * g, 3)
        return rows[0], jac, np.sum(jac * jac, axis=0), rows[1]


def test_a_level_whose_profile_moves_the_others_far_is_rendered_again_from_there():
    """From (ior 2.0, Kt 0.2) on a film whose brightness goes as Kt^3, the first level's
    profiled step of Kt, linearised at 0.2, is many step scales long. That level is rendered
    again at the same block size until its step is within the loop's ``max_step`` (or
    ``MAX_RELINEARISE`` times), each candidate linearised at its own profiled point; the scan
    then ends with ior
    within 0.05 of 1.5 and Kt within 0.01 of 0.9. Noise s.d. 1e-3 per pixel: Kt's own error
    from it is about 1e-5. Measured without the redo (``MAX_RELINEARISE = 0``): the first
    level's best is 2.304 at a margin of 2949 times its noise, and the scan ends at (2.195,
    0.115); with it, the redone first level's best is 1.522 and the scan ends at (1.5005,
    0.9001)."""
    from glasspt.inverse.basin import MAX_RELINEARISE

    model = _AbsorbedShiftModel(1e-3)
    ids = np.arange(256)
    x = ids.astype(np.float64)
    target = 0.9**3 * (np.sin(2 * np.pi * x / 8) + 0.6 * np.sin(2 * np.pi * x / 64))
    data = PixelData(ids, np.repeat(target[:, None], 3, axis=1), np.ones((256, 3)))
    coords = Coordinates(("ior", "Kt"), np.array([1.0, 0.0]), np.array([3.0, 1.0]))
    config = FitConfig()
    theta, levels = Scan(model, data, coords, width=256, config=config).find(np.array([2.0, 0.2]), 0, [1],
                                                                             np.arange(256))
    assert levels[0].moved > config.max_step, [lv.moved for lv in levels]
    redone = [i for i in range(1, len(levels)) if levels[i - 1].moved > config.max_step]
    assert redone and all(levels[i].block == levels[i - 1].block for i in redone)
    assert all(lv.moved <= config.max_step for lv in levels[MAX_RELINEARISE + 1:]), [lv.moved for lv in levels]
    assert abs(theta[0] - 1.5) <= 0.05 and abs(theta[1] - 0.9) < 0.01, (theta, [lv.best for lv in levels])
    # A level to be rendered again stops at its first round: with a margin no round can reach
    # (scan_z 1e9), the first level ends at 32 spp and its redone pass rises to scan_max_spp.
    _, levels = Scan(model, data, coords, width=256, config=FitConfig(scan_z=1e9)).find(np.array([2.0, 0.2]), 0,
                                                                                        [1], np.arange(256))
    assert levels[0].spp == 32 and levels[1].spp == config.scan_max_spp, [lv.spp for lv in levels]


@pytest.mark.parametrize("seed", range(4))
def test_profile_is_not_fooled_by_a_firefly_in_the_render_its_jacobian_shares(seed):
    """Three candidates of a single-pixel level, 64 pixels, one profiled entry (sigma): the true
    one (residuals of pure noise, s.d. 0.3), one off by 1 in every pixel (a ridge between two
    basins) and one off by 0.5, one path of whose second render is a firefly: +40 in that
    render's residual at pixel 7 and, being the same path, a spike of 80 in the forward-mode
    Jacobian taken from that render. A step fitted to the mean of the two renders cancels pixel
    7's mean and splits it into about -20 and +20: the wrong candidate's loss was about -197
    against the truth's -0.3 to 0.7, and the level decided for it at a margin of about 50 times
    its noise (measured with these seeds). With the step fitted to the first render alone the
    firefly stays where it is, in the noise: the level prefers the truth or does not decide."""
    rng = np.random.default_rng(seed)
    data = PixelData(np.arange(64), np.zeros((64, 1)), np.ones((64, 1)))
    coords = Coordinates(("ior", "Kt"), np.array([1.0, 0.0]), np.array([3.0, 1.0]))
    scan = Scan(_ShiftModel(0.0), data, coords, width=64, config=FitConfig())
    offset = np.array([0.0, 1.0, 0.5])[:, None, None]
    mean_a = offset + 0.3 * rng.normal(size=(3, 64, 1))
    mean_b = offset + 0.3 * rng.normal(size=(3, 64, 1))
    mean_b[2, 7] += 40.0
    mean_j = 1.0 + 0.1 * rng.normal(size=(3, 64, 1, 1))
    mean_j[2, 7] = 80.0
    base = np.repeat(coords.to_internal(np.array([1.5, 0.5]))[None, [1]], 3, axis=0)
    loss, d_a, d_b, _ = scan._profile(base, [1], mean_a, mean_b, mean_j)
    best = int(np.argmin(loss))
    z, _, basin = margin(loss, d_a, d_b, best)
    assert not (basin[0] and basin[2]), (loss, basin)  # the ridge parts two basins
    assert best == 0 or z < FitConfig().scan_z, (loss, best, z)


def _linear_fits(jacobian_noise: float, drawn: int, halves: bool = False, replicates: int = 40, n_steps: int = 40):
    """The loop and its errors on a linear model with known noise: K = 300 pixels of one
    channel, r = X theta - y, y = X truth + target noise (s.d. 0.05, fixed per replicate) +
    render noise (s.d. 0.1, fresh per step), and a Jacobian with its own noise (s.d.
    ``jacobian_noise`` per entry against X's 1, fresh per step: the difference column's kind),
    whose columns the step rescales to their noise-free norm (as the loop's attenuation gain
    does). With ``halves``, column 0 is a difference column as the loop's ior: the mean of two
    halves with independent noise, the second kept as ``jac2``, and column 1 is noise-free.
    Each step renders a fresh random ``drawn`` of the K pixels. One compiled solve,
    vmapped over the replicates. Returns, per replicate, the pooled estimate, the mean of the
    steps' targets and the sandwich covariance at the pooled estimate, and the truth."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import optimistix as optx

    from glasspt.inverse.solver import StepCap, StochasticGaussNewton

    k, p = 300, 2
    truth = np.array([0.4, -0.7])
    xs, ys = [], []
    for rep in range(replicates):
        rng = np.random.default_rng(1000 + rep)
        xs.append(rng.normal(size=(k, p)))
        ys.append(xs[-1] @ truth + 0.05 * rng.normal(size=k))

    class Args(eqx.Module):
        step: jax.Array
        key: jax.Array
        x: jax.Array
        y: jax.Array

    def fn(theta, args):
        key = jax.random.fold_in(args.key, args.step)
        k1, k2, k3, k4 = jax.random.split(key, 4)
        mask = jnp.zeros(k).at[jax.random.permutation(k3, k)[:drawn]].set(1.0)
        fixed = jax.lax.stop_gradient(theta)
        x, y = args.x, args.y
        r = (x @ fixed - y + 0.1 * jax.random.normal(k1, (k,))) * mask
        if halves:  # each half's noise sqrt(2) times the mean's
            c_1, c_2 = (x[:, 0] + np.sqrt(2.0) * jacobian_noise * jax.random.normal(kk, (k,)) for kk in (k2, k4))
            jac = jnp.stack([0.5 * (c_1 + c_2), x[:, 1]], axis=1) * mask[:, None]
            jac2 = jac.at[:, 0].set(c_2 * mask)
            normal = (jac.T @ jac).at[0, 0].set(jnp.sum(c_1 * c_2 * mask))
            extra = {"jac2": jac2[:, None, :], "fd": jnp.array([True, False])}
        else:
            jac = (x + jacobian_noise * jax.random.normal(k2, (k, p))) * mask[:, None]
            normal = jac.T @ jac - drawn * jacobian_noise**2 * jnp.eye(p)
            extra = {}
        gain = jnp.sum(x * x * mask[:, None], axis=0) / jnp.sum(jac * jac, axis=0)
        aux = {"count": mask, "r": r[:, None], "jac": jac[:, None, :], "theta": fixed, "normal": normal, **extra}
        return r + (jac * gain) @ (theta - fixed), aux

    solver = StochasticGaussNewton(average=n_steps, burn_in=2, settle=1, search=StepCap(10.0))

    def solve(key, x, y):
        sol = optx.least_squares(fn, solver, jnp.zeros(p), Args(jnp.int32(0), key, x, y), has_aux=True,
                                 max_steps=n_steps + 10, throw=False)
        return sol.value, sol.stats["late_aux"]

    keys = jax.vmap(jax.random.key)(jnp.arange(replicates))
    values, late_aux = jax.jit(jax.vmap(solve))(keys, jnp.asarray(np.array(xs), jnp.float32),
                                                jnp.asarray(np.array(ys), jnp.float32))
    out = []
    for rep in range(replicates):
        steps = {key: np.asarray(v[rep], np.float64) for key, v in late_aux.items()}
        targets_mean = np.asarray(values[rep], np.float64)
        pooled = pool(steps, drawn, targets_mean, np.full(p, -10.0), np.full(p, 10.0))
        out.append((pooled.value, targets_mean, pooled.covariance))
    return out, truth


@pytest.mark.parametrize("jacobian_noise, drawn, halves, n_steps", [(0.3, 300, False, 40), (1.0, 300, False, 40),
                                                                     (3.0, 90, False, 40), (2.0, 36, True, 10)])
def test_loop_estimate_and_errors_on_a_linear_model(jacobian_noise, drawn, halves, n_steps):
    """Over 40 replicates (fixed seeds), the pooled estimate is unbiased and its sandwich
    errors are calibrated: the mean z^2 over 40 x 2 entries (each chi^2_1 for calibrated
    errors) has standard deviation sqrt(2 / 80) = 0.16, so [0.6, 1.5] is a 2.5-sigma band; the
    mean error is within 4 standard errors of 0. The pooled estimate differs from the mean of
    the steps' targets by less than one standard error (the same estimate to first order).
    The last case draws 90 of the 300 pixels per step with a Jacobian mostly noise (9 times
    its signal's power per entry), as the bunny's ior column. Measured on these 40 replicates:
    residuals moved along the other steps' Jacobians (the estimate before) gave a slope of the
    scores 1.77 times A on the diagonal, and a mean z^2 of 2.45 (rms error 0.0084 against a
    mean s.e. of 0.0052); moved along each pixel's noise-free curvature, the mean z^2 is 1.00,
    and the rms error 0.0054 against a mean s.e. of 0.0052, below the mean of the steps'
    targets' 0.0088. The fourth case is the photo bunny's regime: 10 averaged steps, each
    drawing 12% of the pixels (1.2 draws a pixel), and a difference column made of two
    independent halves (each 8 times its signal's power). Measured: with each pixel's normal
    from pairs of distinct steps alone (the estimate before), the mean s.e. of entry 0 was 7.3
    and its rms error 0.16, 11 times the steps' targets' 0.0144; from every pair of independent
    halves (a step's own included), the mean z^2 is 1.07 and 0.92, the rms error 0.029 (twice the
    targets'; the bound is 3 times) and the mean s.e. 0.037."""
    z2, errs, gaps, sq = [], [], [], []
    fits, truth = _linear_fits(jacobian_noise, drawn, halves, n_steps=n_steps)
    for value, targets_mean, cov in fits:
        se = np.sqrt(np.diag(cov))
        z2.append(((value - truth) / se) ** 2)
        errs.append((value - truth) / se)
        gaps.append(np.abs(value - targets_mean) / se)
        sq.append([np.sum((value - truth) ** 2), np.sum((targets_mean - truth) ** 2)])
    z2 = np.array(z2)
    assert 0.6 < z2.mean() < 1.5, z2.mean(axis=0)
    assert np.all(np.abs(np.mean(errs, axis=0)) < 4.0 / np.sqrt(40))
    rms = np.sqrt(np.mean(sq, axis=0))
    if drawn == 300:
        assert np.max(gaps) < 1.0, np.max(gaps)
    elif n_steps == 40:  # the targets' own Jacobians' noise is no longer small: the pooled estimate is better
        assert rms[0] < rms[1], rms
    else:  # few pairs of steps: the estimate must not rest on them alone
        assert rms[0] < 3.0 * rms[1], rms


class _LinearPixels:
    """A stand-in for the fit's renders: 60 pixels of 3 channels, r = X theta - y + noise (s.d.
    0.01, from the step's residual seed), Jacobian X (no difference columns)."""

    pixels = 60
    fd_steps: dict = {}

    def __init__(self):
        rng = np.random.default_rng(3)
        self.x = rng.normal(size=(60 * 3, 2))
        self.y = self.x @ np.array([1.4, 0.6])

    def spp_of(self, spp):
        return int(spp)

    def select_table(self, theta):
        return None

    def residual_jacobian(self, theta, select, ids, target, w, seeds, spp, jac_spp, second=False):
        rows = (3 * ids[:, None] + np.arange(3)).ravel()
        noise = 0.01 * np.random.default_rng(seeds[0]).normal(size=rows.size)
        jac = self.x[rows]
        out = (jac @ theta - self.y[rows] + noise, jac, np.sum(jac * jac, axis=0), None)
        return out + (jac,) if second else out


def test_fits_of_one_shape_share_one_compiled_solver_step(caplog):
    """Every fit builds its own objective and solver; both hold only sizes and settings, so the
    first loop compiles one solver step (not a second for a weak-typed first state) and a
    second loop of the same shape compiles nothing (the stand-in renders in numpy; a compile
    per fit costs its time and keeps its executable's memory maps for the process's life).
    Each loop lands on the linear model's solution (1.4, 0.6) within 4 of its own standard
    errors (the sandwich of the residual noise, s.d. 0.01: about 0.0004 per entry); calibrated
    errors fail that with probability 6e-5 per entry."""
    import logging

    import jax

    from glasspt.inverse.loop import run_loop

    data = PixelData(np.arange(60), np.zeros((60, 3)), np.ones((60, 3)))
    coords = Coordinates(("ior", "ior"), np.array([1.0, 0.0]), np.array([3.0, 2.0]))
    compiles = []
    for seed in (0, 1):
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="jax"), jax.log_compiles():
            res = run_loop(_LinearPixels(), data, coords, np.array([1.2, 0.8]),
                           FitConfig(seed=seed, step_paths=60 * 16, average=4, max_steps=12))
        compiles.append([r.getMessage().split()[1] for r in caplog.records if r.getMessage().startswith("Compiling")])
        se = np.sqrt(np.diag(res.covariance))
        assert np.all(np.abs(res.value - [1.4, 0.6]) < 4.0 * se), (res.value, se)
    assert compiles[0].count("jit(_solver_step)") == 1 and compiles[1] == [], compiles


def test_a_second_fit_of_one_problem_compiles_nothing(scene_file, caplog):
    """Two fits of one scene with the same settings and seed (so the same fitted pixels): the
    second calls the first's compiled renders and solver step, and compiles nothing."""
    import logging

    import jax

    import glasspt
    from glasspt.integrator.render import Renderer

    scene = glasspt.load_scene(scene_file)
    target, _ = Renderer(scene).render(64, seed=1)
    compiles = []
    for _ in range(2):
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="jax"), jax.log_compiles():
            glasspt.fit(scene, target, ["glass.ior", "glass.Kt"], init={"glass.ior": 1.45}, global_step=False,
                        step_paths=64 * 100, average=3, max_steps=6, seed=0)
        compiles.append([r.getMessage().split()[1] for r in caplog.records if r.getMessage().startswith("Compiling")])
    assert compiles[0] and compiles[1] == [], compiles


@pytest.mark.parametrize("draws", [1, 3])
def test_pixel_normals_leave_out_the_columns_noise(draws):
    """A pixel drawn by ``draws`` steps: its normal J^T J from those steps' columns, with the
    difference column (in each step the mean of c_1, which shares its seed's noise with the
    forward column, and an independent c_2) entered through products of renders that share
    no seed. Over 20,000 pixels of one noise-free Jacobian, the mean of each entry in the
    difference column's row is within 4 of its standard errors (the per-pixel estimates'
    spread over sqrt(20,000)) of the noise-free J^T J, where the plain square of the steps'
    mean Jacobian, which holds the columns' noise, is off by more than 20 of them; with one
    draw the other entries are the plain square's."""
    rng = np.random.default_rng(11)
    k, c = 20_000, 3
    j = rng.normal(size=(c, 3))
    fd = np.array([True, False, False])
    jac = np.repeat(np.repeat(j[None, None], draws, axis=0), k, axis=1)  # (draws, K, C, P)
    shared = 2.0 * rng.normal(size=(draws, k, c))  # each step's seed 1 noise, in c_1 and the forward column 1
    c_1 = j[:, 0] + shared + rng.normal(size=(draws, k, c))
    c_2 = j[:, 0] + 2.0 * rng.normal(size=(draws, k, c))
    jac[..., 0] = 0.5 * (c_1 + c_2)
    jac[..., 1] += 0.5 * shared
    jac2 = jac.copy()
    jac2[..., 0] = c_2
    truth = (j.T @ j)[0]
    each = half_normals(np.ones((draws, k)), jac, jac2, fd)
    mean_jac = jac.mean(axis=0)
    plain = np.einsum("kcp,kcq->kpq", mean_jac, mean_jac)
    se = each[:, 0].std(axis=0) / np.sqrt(k)
    assert np.all(np.abs(each[:, 0].mean(axis=0) - truth) < 4.0 * se), (each[:, 0].mean(axis=0) - truth) / se
    assert np.all(np.abs(plain[:, 0, :2].mean(axis=0) - truth[:2]) > 20.0 * se[:2])
    if draws == 1:
        np.testing.assert_allclose(each[:, 1:, 1:], plain[:, 1:, 1:], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(each, np.swapaxes(each, 1, 2))


def test_sandwich_corrects_for_a_pixel_of_high_leverage():
    """Least squares on 40 pixels, one of which holds half of entry 0's information (x = (6, 0),
    leverage 0.47): its residual at the estimate understates its noise, and the plain sandwich's
    mean z^2 for entry 0 is 1.80 over these replicates. With the leverage correction it is 1.13
    (measured). Over 1000 replicates the mean of z^2 has a standard error of about 0.07, so
    [0.85, 1.4] holds the corrected value with room and leaves out the plain one."""
    z2 = []
    for seed in range(1000):
        rng = np.random.default_rng(seed)
        x = rng.normal(size=(40, 2))
        x[0] = (6.0, 0.0)
        truth = np.array([0.3, -0.2])
        eps = 0.1 * rng.normal(size=40)  # the target's noise, shared by both steps
        theta = np.zeros((2, 2))
        r = np.stack([x @ (theta[i] - truth) - eps + 0.05 * rng.normal(size=40) for i in range(2)])
        steps = {"count": np.ones((2, 40)), "r": r[..., None], "jac": np.repeat(x[None, :, None, :], 2, axis=0),
                 "theta": theta, "normal": np.repeat((x.T @ x)[None], 2, axis=0)}
        pooled = pool(steps, 40, np.zeros(2), np.full(2, -10.0), np.full(2, 10.0))
        z2.append((pooled.value - truth) ** 2 / np.diag(pooled.covariance))
    mean = np.mean(z2, axis=0)
    assert 0.85 < mean[0] < 1.4 and 0.85 < mean[1] < 1.4, mean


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
    for c in range(3):
        _, tc = jax.jvp(plain, (kt,), (jnp.eye(3)[c],))
        others = [d for d in range(3) if d != c]
        assert float(jnp.max(jnp.abs(tc[:, others]))) == 0.0
        np.testing.assert_allclose(np.asarray(tc[:, c]), np.asarray(t1[:, c]), rtol=1e-5, atol=1e-7)


def test_ior_column_is_the_mean_of_two_independent_differences(scene_file):
    """The ior column is the mean of two forward differences at independent seeds, c_1 (the
    Jacobian's seed) and c_2 (the second seed), with their cross product c_1 . c_2 returned as
    its noise-free squared norm; the Kt columns (forward mode) at the Jacobian's spp and the
    residuals at their own seed and spp. Rebuilt here from plain renders at the same seeds, so a
    wrong seed, step, spp or formula shows (one estimator; only float summation order differs).
    A call without the ior entry (the global step's) gets the same other columns and residuals
    from the same compiled function."""
    import glasspt
    from glasspt.integrator.render import Renderer
    from glasspt.inverse.problem import PixelModel
    from glasspt.params import parse_params

    scene = glasspt.load_scene(scene_file)
    r = Renderer(scene, rr_depth=scene.settings.max_depth + 1)
    params = parse_params(["glass.ior", "glass.Kt"], scene.materials, flag="--fit")
    ids = np.arange(60, 200)
    model = PixelModel(r, params, {0: 0.01}, False, ids.size)
    theta = np.array([1.5, 0.7, 0.5, 0.3])
    sel = model.select_table(theta)
    target = np.full((ids.size, 3), 0.3, np.float32)
    w = np.ones((ids.size, 3), np.float32)
    seeds = (3, 11, 12)
    lo, hi = model.chunk, 2 * model.chunk  # two spp that are whole numbers of chunks
    res, jac, cross, _ = model.residual_jacobian(theta, sel, ids, target, w, seeds, hi, lo)
    plain = lambda th, s, spp: (model.image(th, sel, ids, s, spp) - target).reshape(-1)  # noqa: E731
    th_h = theta + np.array([0.01, 0, 0, 0])
    c = [(plain(th_h, s, lo) - plain(theta, s, lo)) / 0.01 for s in seeds[1:]]
    mean = 0.5 * (c[0] + c[1])
    assert np.linalg.norm(mean) > 0
    np.testing.assert_allclose(jac[:, 0], mean, rtol=1e-3, atol=1e-3 * np.abs(mean).max())
    assert cross[0] == pytest.approx(float(c[0] @ c[1]), rel=1e-3)
    # With ``second`` the same call also gives c_2 alone in the difference column (the other
    # columns as they are), for the pooling's once-drawn pixels.
    jac2 = model.residual_jacobian(theta, sel, ids, target, w, seeds, hi, lo, second=True)[4]
    np.testing.assert_allclose(jac2[:, 0], c[1], rtol=1e-3, atol=1e-3 * np.abs(c[1]).max())
    np.testing.assert_array_equal(jac2[:, 1:], jac[:, 1:])
    np.testing.assert_allclose(res, plain(theta, 3, hi), rtol=1e-5, atol=1e-6)
    assert not np.allclose(res, plain(theta, 3, lo), rtol=1e-3)
    kt_fd = (plain(theta + np.array([0, 1e-3, 0, 0]), 11, lo) - plain(theta - np.array([0, 1e-3, 0, 0]), 11, lo)) / 2e-3
    np.testing.assert_allclose(jac[:, 1], kt_fd, rtol=2e-2, atol=2e-2 * np.abs(kt_fd).max())
    # The global step's call (every entry but ior) runs the same compiled function with the
    # difference's renders at 0 samples: the same residuals and Kt columns, no ior column.
    compiled = len(model._rj)
    res_s, jac_s, cross_s, _ = model.residual_jacobian(theta, sel, ids, target, w, seeds, hi, lo, (1, 2, 3))
    assert len(model._rj) == compiled
    np.testing.assert_array_equal(res_s, res)
    np.testing.assert_array_equal(jac_s[:, 1:], jac[:, 1:])
    assert not jac_s[:, 0].any() and cross_s[0] == 0.0


def test_difference_column_gain_is_pooled_over_the_last_steps_at_one_spp():
    """A step whose own cross product is below 0 (noise) would get the gain's floor and a
    step 1 / GAIN_MIN times too long; pooled with the steps before it at its Jacobian spp
    (ratio of the sums over the window), its gain stays near theirs. A step at another spp
    (the ramp's) and steps past the window are left out."""
    from glasspt.inverse.loop import GAIN_WINDOW, pooled_gain
    from glasspt.inverse.problem import GAIN_MIN, attenuation_gain

    n2 = np.array([200.0, 4.0])
    lone = [(576, np.array([-10.0, 4.0]), n2)]
    assert pooled_gain(lone)[0] == GAIN_MIN
    history = [(192, np.array([190.0, 4.0]), n2)] + [(576, np.array([c, 4.0]), n2) for c in (500.0, 60.0, 40.0, 50.0)]
    history += lone
    window = history[-GAIN_WINDOW:]
    want = attenuation_gain(sum(h[1] for h in window), sum(h[2] for h in window))
    np.testing.assert_allclose(pooled_gain(history), want)
    assert pooled_gain(history)[0] == pytest.approx((60 + 40 + 50 - 10) / 800)
    assert pooled_gain(history)[1] == 1.0
    ramp = [(192, np.array([190.0, 4.0]), n2), (576, np.array([40.0, 4.0]), n2)]
    assert pooled_gain(ramp)[0] == pytest.approx(40 / 200)


@pytest.mark.slow
def test_small_fit_recovers_ior_and_kt(scene_file, tmp_path):
    """32x32, a smooth glass sphere before a red/blue backdrop. Target: 4096 spp at the scene's
    values (ior 1.5, Kt (0.7, 0.5, 0.3)); fit from ior 2.0 and Kt 0.5 with the global step, a
    small loop (64 spp per step). Each fitted value must lie within 4 of its reported standard
    errors of the truth: for a calibrated error that fails with probability 6e-5 per entry.
    The output folder must hold every file the report promises."""
    import json

    import glasspt
    from glasspt.integrator.render import Renderer

    text = scene_file.read_text().replace("width = 16", "width = 32").replace("height = 16", "height = 32")
    scene_file.write_text(text)
    scene = glasspt.load_scene(scene_file)
    target, _ = Renderer(scene).render(4096, seed=12345)
    out = tmp_path / "fit"
    res = glasspt.fit(scene, target, ["glass.ior", "glass.Kt"], init={"glass.Kt": 0.5, "glass.ior": 2.0},
                      step_paths=64 * 329, seed=0, out_dir=out)
    truth = np.array([1.5, 0.7, 0.5, 0.3])
    err = np.abs(res.value - truth)
    assert np.all(err <= 4.0 * res.stderr), (res.value.tolist(), res.stderr.tolist())
    assert np.all(res.stderr > 0) and np.all(np.isfinite(res.stderr))
    np.testing.assert_allclose(res.sigma[1:], -np.log(res.value[1:]), rtol=1e-6)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["parameters"]["glass.ior"]["stderr"] == pytest.approx(res.stderr[0])
    assert summary["parameters"]["glass.Kt[0]"]["sigma"] == pytest.approx(res.sigma[1])
    assert summary["stop_reason"].startswith("pooled estimate of 10 averaged steps")
    for name in ("summary.json", "history.json", "scan.json", "convergence.png", "scan.png",
                 "fitted.exr", "fitted.png", "residual.exr", "residual.png"):
        assert (out / name).is_file(), name



def _curved_fits(replicates: int, n_steps: int = 10) -> np.ndarray:
    """The loop's errors on a 1-D model whose residuals bend: r_i = a_i (t + 5 t^2) + noise
    (s.d. 0.5 per pixel, fresh per step), t = theta - 0.3, K = 100 pixels with a_i ~ N(0, 1),
    and the Jacobian a_i of the solution (as a difference over a fixed step sees it, not the
    tangent at the point), from theta = 0.32: one step's noise in theta has s.d. s of about
    0.05. One compiled solve, vmapped over the replicates' keys."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import optimistix as optx

    from glasspt.inverse.solver import StepCap, StochasticGaussNewton

    k = 100
    a = jnp.asarray(np.random.default_rng(7).normal(size=k), jnp.float32)

    class Args(eqx.Module):
        step: jax.Array
        key: jax.Array

    def fn(theta, args):
        noise = jax.random.normal(jax.random.fold_in(args.key, args.step), (k,))
        t = jax.lax.stop_gradient(theta[0]) - 0.3
        r = a * (t + 5.0 * t * t) + 0.5 * noise
        jac = a
        return r + jac * (theta[0] - jax.lax.stop_gradient(theta[0])), {"t": t}

    solver = StochasticGaussNewton(average=n_steps, burn_in=2, settle=1, search=StepCap(0.2))

    def solve(key):
        sol = optx.least_squares(fn, solver, jnp.full(1, 0.32), Args(jnp.int32(0), key), has_aux=True,
                                 max_steps=n_steps + 10, throw=False)
        return sol.value[0] - 0.3

    keys = jax.vmap(jax.random.key)(jnp.arange(500, 500 + replicates))
    return np.asarray(jax.jit(jax.vmap(solve))(keys), np.float64)


def test_averaging_keeps_curvature_from_biasing_the_estimate():
    """Where the residuals bend, a point that scatters by one step's noise (s.d. s) has a mean
    residual that is not the residual at its mean: t' = -5 t^2 - noise, so the mean of the
    full-step iterates is off by about -5 s^2 = -0.0125 (measured over these 200 replicates:
    -0.0195 +- 0.0036, spread 0.051). The running mean of the step targets renders ever
    closer to the estimate (measured: -0.0063 +- 0.0014, spread 0.019). Bounds: the mean error
    within 0.012 of 0 (4 of its standard errors from what this averaging leaves) and the spread
    under 0.03 (the s / sqrt(10) = 0.016 of ten independent steps, with room for the residual
    steps' coupling)."""
    errs = _curved_fits(200)
    assert abs(errs.mean()) < 0.012 and errs.std() < 0.03, (errs.mean(), errs.std())
