"""``glasspt bench --against mitsuba``: its one-line errors when Mitsuba or libLLVM is missing, and
the report's arithmetic (a tiny run in Mitsuba's ``scalar_rgb``, which needs no LLVM, so this
runs in CI). No timings are asserted: only how the reported numbers follow from the runs."""

from __future__ import annotations

import statistics
import sys
from pathlib import Path

import numpy as np
import pytest

from glasspt.cli import main
from glasspt.errors import GlassptError
from glasspt.reference import mitsuba_render
from glasspt.reference.against import bench_against_mitsuba, efficiency

SCENE1 = str(Path(__file__).resolve().parent.parent / "scenes" / "scene1.toml")


def _one_line_error(capsys, argv) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("glasspt: error:") and "\n" not in err and "Traceback" not in err, err
    return err


def test_missing_libllvm_is_one_line(monkeypatch, capsys):
    monkeypatch.delenv("DRJIT_LIBLLVM_PATH", raising=False)
    monkeypatch.setattr(mitsuba_render, "llvm19_path", lambda: None)
    err = _one_line_error(capsys, ["bench", "--against", "mitsuba", SCENE1])
    assert "libLLVM 19" in err and "apt-get install libllvm19" in err
    monkeypatch.setenv("DRJIT_LIBLLVM_PATH", "/nonexistent/libLLVM.so")
    assert "/nonexistent/libLLVM.so does not exist" in _one_line_error(capsys, ["bench", "--against", "mitsuba",
                                                                             SCENE1])


def test_missing_mitsuba_is_one_line(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "mitsuba", None)  # import mitsuba now fails
    err = _one_line_error(capsys, ["bench", "--against", "mitsuba", SCENE1, "--variant", "scalar_rgb"])
    assert "Mitsuba 3 is not installed" in err


def test_efficiency_arithmetic():
    """Two replicates per pixel: the per-pixel sample variance is (a - b)^2 / 2; the mask picks
    the pixels; efficiency is 1 / (mean variance x mean seconds)."""
    imgs = np.zeros((2, 2, 2, 3), np.float32)
    imgs[0, 0, 0], imgs[1, 0, 0] = 1.0, 3.0  # variance 2 on every channel
    imgs[0, 1, 1], imgs[1, 1, 1] = 0.0, 2.0  # variance 2 too
    imgs[0, 0, 1], imgs[1, 0, 1] = 5.0, 9.0  # outside the mask
    mask = np.array([[True, False], [False, True]])
    e = efficiency(imgs, [1.0, 3.0], mask)
    assert e.variance == pytest.approx(2.0) and e.seconds == pytest.approx(2.0)
    assert e.value == pytest.approx(0.25) and e.variance_rel_se == pytest.approx(0.0)
    assert e.mean == pytest.approx(1.5)
    with pytest.raises(GlassptError, match="at least 2 rounds"):
        efficiency(imgs[:1], [1.0], mask)


def test_report_of_a_tiny_scalar_run():
    """scene1 at 16x16, 2 spp, 2 rounds: every printed ratio is the ratio of the runs' numbers."""
    pytest.importorskip("mitsuba")
    from glasspt.api import load_scene

    rep = bench_against_mitsuba(load_scene(SCENE1), width=16, height=16, spp=2, max_depth=3, rounds=2,
                                variant="scalar_rgb")
    assert rep.glasspt.images.shape == rep.mitsuba.images.shape == (2, 16, 16, 3)
    assert len(rep.glasspt.seconds) == len(rep.mitsuba.seconds) == 2
    for runs in (rep.glasspt, rep.mitsuba):
        assert runs.samples_per_s() == pytest.approx([256 * 2 / s for s in runs.seconds])
    g_sps, m_sps = rep.glasspt.samples_per_s(), rep.mitsuba.samples_per_s()
    assert rep.speed_ratio == pytest.approx(statistics.median(g_sps) / statistics.median(m_sps))
    assert rep.glass_mask.shape == (16, 16) and rep.glass_mask.any()  # the spheres fill the middle
    g = efficiency(rep.glasspt.images, rep.glasspt.seconds, rep.glass_mask)
    assert rep.glasspt_eff.value == pytest.approx(g.value)
    assert rep.efficiency_ratio == pytest.approx(rep.glasspt_eff.value / rep.mitsuba_eff.value)
    d = rep.as_dict()
    assert d["max_depth_glasspt"] == 3 and d["max_depth_mitsuba"] == 4
    assert "beckmann/exact in both" in d["models"]
    text = rep.table()
    assert f"{rep.speed_ratio:.3f}" in text and f"{rep.efficiency_ratio:.3f}" in text
