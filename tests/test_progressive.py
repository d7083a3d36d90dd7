"""Progressive rendering: a render stopped after k rounds and resumed equals the uninterrupted one
bit for bit (Python API and CLI), Ctrl-C keeps the finished batches, a killed render leaves no
EXR or a complete one, bad checkpoints are one-line errors, and the fixed-point accumulator is
exact and order-free. Exact equality is the claim, so every comparison here is ``array_equal``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scale_scene import write_scale_scene

import glasspt.integrator.render as render_mod
from glasspt.cli import main
from glasspt.integrator.accumulator import Accumulator, to_fixed
from glasspt.integrator.render import Renderer
from glasspt.io import read_exr_channels, read_exr_rgb
from glasspt.scene import load_scene

ROOT = Path(__file__).resolve().parent.parent
PX = 16 * 16


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory) -> Path:
    return write_scale_scene(tmp_path_factory.mktemp("scale"))


@pytest.fixture(scope="module")
def renderer(scene_file) -> Renderer:
    return Renderer(load_scene(scene_file), batch_paths=2 * PX)  # 2 passes per batch: 4 batches at 8 spp


def test_fixed_point_sum_is_order_free():
    """Adding the same batches in any order, or merged, gives the same integers; the mean
    is within 2^-33 per batch of the float64 mean."""
    rng = np.random.default_rng(0)
    batches = [rng.exponential(1.0, (PX, 3)).astype(np.float32) * 10 ** rng.uniform(-6, 3) for _ in range(7)]
    a = Accumulator.empty(PX, 1, 0, "x")
    b = Accumulator.empty(PX, 1, 0, "x")
    for x in batches:
        a.add(to_fixed(x), 1)
    for x in reversed(batches):
        b.add(to_fixed(x), 1)
    assert np.array_equal(a.total, b.total)
    exact = np.sum([x.astype(np.float64) for x in batches], axis=0) / 7
    assert np.abs(a.image(16, 16).reshape(PX, 3) - exact).max() <= 2.0**-33 + 1e-7 * exact.max()


def test_resume_after_k_rounds_is_bit_for_bit(renderer, tmp_path):
    full, _ = renderer.render(8, seed=5)
    calls = []

    def stop_after_two():
        calls.append(1)
        return len(calls) >= 2

    part = renderer.render_progressive(8, 5, should_stop=stop_after_two)
    assert part.stopped == "time limit" and part.accumulator.samples_done == 4
    ckpt = tmp_path / "c.npz"
    part.accumulator.save(ckpt)
    fresh = Renderer(renderer.scene, batch_paths=2 * PX)  # a new renderer, as in a new process
    loaded = Accumulator.load(ckpt)
    loaded.check_matches(ckpt, fresh.npix, fresh.passes_per_batch(8), 5, fresh.config_fingerprint(), 8)
    rest = fresh.render_progressive(8, 5, resume=loaded)
    assert rest.stopped is None and rest.accumulator.samples_done == 8
    assert np.array_equal(rest.image, full)
    assert not np.array_equal(part.image, full)  # the half render really was half
    # a finished 4 spp render continued to 8 spp is the 8 spp render
    four = fresh.render_progressive(4, 5).accumulator
    four.check_matches(ckpt, fresh.npix, fresh.passes_per_batch(8), 5, fresh.config_fingerprint(), 8)
    assert np.array_equal(fresh.render_progressive(8, 5, resume=four).image, full)


def test_interrupt_keeps_finished_batches(renderer, monkeypatch):
    """Ctrl-C during the third batch: the two finished ones are kept, the cut one dropped."""
    real, n = render_mod.to_fixed, []

    def interrupt_third(x):
        n.append(1)
        if len(n) == 3:
            raise KeyboardInterrupt
        return real(x)

    monkeypatch.setattr(render_mod, "to_fixed", interrupt_third)
    res = renderer.render_progressive(8, 5)
    assert res.stopped == "interrupted" and res.accumulator.samples_done == 4
    n.clear()
    with pytest.raises(KeyboardInterrupt):  # the plain render() does not return a partial image
        renderer.render(8, 5)


def test_cli_time_limit_then_resume(scene_file, tmp_path, capsys):
    common = ["render", str(scene_file), "--batch-paths", str(2 * PX)]
    assert main(common + ["-o", str(tmp_path / "full.exr")]) == 0
    out = tmp_path / "part.exr"
    assert main(common + ["-o", str(out), "--time-limit", "1e-9"]) == 0  # stops after the first round
    err = capsys.readouterr().err
    assert "stopped at the time limit after 2 of 8 spp" in err
    assert read_exr_channels(out) and out.with_suffix(".ckpt.npz").is_file()
    assert Accumulator.load(out.with_suffix(".ckpt.npz")).samples_done == 2
    assert main(common + ["-o", str(out), "--resume"]) == 0
    assert np.array_equal(read_exr_rgb(out), read_exr_rgb(tmp_path / "full.exr"))
    # a checkpoint of another seed or another scene setting is refused in one line
    assert main(common + ["-o", str(out), "--resume", "--seed", "9"]) == 2
    assert capsys.readouterr().err.strip().endswith("seed: checkpoint has seed 3, the render 9")
    assert main(common + ["-o", str(out), "--resume", "--max-depth", "2"]) == 2
    assert "config: the checkpoint was made with other scene or render settings" in capsys.readouterr().err
    (tmp_path / "junk.npz").write_bytes(b"not a checkpoint")
    assert main(common + ["-o", str(out), "--resume", "--checkpoint", str(tmp_path / "junk.npz")]) == 2
    assert "not a glasspt checkpoint" in capsys.readouterr().err


@pytest.mark.slow
def test_killed_render_leaves_no_exr_or_a_complete_one(scene_file, tmp_path):
    """SIGKILL a render that rewrites its EXR about every 50 ms, at an arbitrary moment after its
    first preview: the EXR is complete and readable (writes go to a temporary file that is then
    renamed; before the first preview there is no EXR at all)."""
    out = tmp_path / "k.exr"
    cmd = [sys.executable, "-m", "glasspt.cli", "render", str(scene_file), "-o", str(out), "--spp", "4000",
           "--batch-paths", str(PX), "--preview-every", "0.05", "--width", "8", "--height", "8"]
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.monotonic()
        while not out.exists() and time.monotonic() - t0 < 120:
            time.sleep(0.05)
        assert out.exists(), "no preview was written within 120 s"
        time.sleep(0.37)  # then kill at an arbitrary moment of the preview cycle
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    img = read_exr_rgb(out)
    assert img.shape == (8, 8, 3) and np.all(np.isfinite(img)) and img.max() > 0
    assert 0 < _header_spp(out) < 4000


def _header_spp(path: Path) -> int:
    import OpenEXR

    return int(OpenEXR.File(str(path)).header()["glasspt_spp"])
