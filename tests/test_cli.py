"""The command line: outputs written, bad input reported as one line with exit code 2."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from glasspt.cli import main
from glasspt.io import read_exr_rgb

SCENES = Path(__file__).resolve().parent.parent / "scenes"


def test_render_writes_exr_and_png(tmp_path, capsys):
    out = tmp_path / "furnace.exr"
    rc = main(["render", str(SCENES / "furnace.toml"), "-o", str(out), "--spp", "2", "--width", "8", "--height", "8"])
    assert rc == 0
    img = read_exr_rgb(out)
    assert img.shape == (8, 8, 3) and np.all(np.isfinite(img))
    assert out.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "samples/s" in capsys.readouterr().out


def test_bad_scene_is_one_line_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[film]\nwidth = 8\nheight = 8\n[camera]\neye = [0, 0, 1]\ntarget = [0, 0, 0]\nfov = 40\n'
                   '[materials.g]\nior = -1\n[[shapes]]\ntype = "sphere"\ncenter = [0, 0, 0]\nradius = 1\n'
                   'material = "g"\n')
    assert main(["render", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"glasspt: error: {bad}: materials.g.ior: must be > 0 (got -1)"]


def test_missing_scene_and_bad_output_name(tmp_path, capsys):
    assert main(["render", str(tmp_path / "none.toml")]) == 2
    assert "scene file not found" in capsys.readouterr().err
    assert main(["render", str(SCENES / "furnace.toml"), "-o", str(tmp_path / "x.png")]) == 2
    assert "expected a path ending in .exr" in capsys.readouterr().err


def _no_sampling(monkeypatch) -> list:
    """Make every render and fit record that it started, then stop with a one-line error."""
    import glasspt.inverse
    from glasspt.errors import GlassptError
    from glasspt.integrator.render import Renderer

    started: list = []

    def start(what):
        def run(*a, **k):
            started.append(what)
            raise GlassptError(f"{what} started")
        return run

    monkeypatch.setattr(Renderer, "render_progressive", start("render"))
    monkeypatch.setattr(glasspt.inverse, "fit", start("fit"))
    return started


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_unwritable_render_outputs_fail_before_the_first_sample(tmp_path, capsys, monkeypatch):
    """Every output of a render (EXR, its PNG, the checkpoint) is checked before any sample:
    a folder that is a file, an output name that is a folder, and a folder where no file can be
    created (a refused temporary file, which a read-only folder gives an ordinary user)."""
    import tempfile

    started = _no_sampling(monkeypatch)
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    (tmp_path / "taken.png").mkdir()
    (tmp_path / "taken2.exr").mkdir()
    scene = str(SCENES / "furnace.toml")
    cases = [
        (["-o", str(blocker / "sub" / "x.exr")], f"-o/--output: cannot write {blocker / 'sub' / 'x.exr'}:"),
        (["-o", str(tmp_path / "taken.exr")], f"-o/--output: cannot write {tmp_path / 'taken.png'}: Is a directory"),
        (["-o", str(tmp_path / "taken2.exr")], f"-o/--output: cannot write {tmp_path / 'taken2.exr'}: Is a directory"),
        (["-o", str(tmp_path / "ok.exr"), "--checkpoint", str(blocker / "c.npz")],
         f"--checkpoint: cannot write {blocker / 'c.npz'}:"),
    ]
    for args, words in cases:
        assert main(["render", scene, *args]) == 2
        line = _one_error_line(capsys)
        assert line.startswith("glasspt: error: " + words), line

    def refuse(*a, **k):
        raise PermissionError(13, "Permission denied", str(k.get("dir")))

    with monkeypatch.context() as m:
        m.setattr(tempfile, "mkstemp", refuse)
        assert main(["render", scene, "-o", str(tmp_path / "ro" / "x.exr")]) == 2
    line = _one_error_line(capsys)
    assert line == f"glasspt: error: -o/--output: cannot write {tmp_path / 'ro' / 'x.exr'}: Permission denied", line
    assert started == []
    assert main(["render", scene, "-o", str(tmp_path / "new" / "x.exr")]) == 2  # writable: renders
    assert capsys.readouterr().err.strip().splitlines()[-1] == "glasspt: error: render started"
    assert started == ["render"]


def test_unwritable_fit_out_fails_before_the_fit(tmp_path, capsys, monkeypatch):
    started = _no_sampling(monkeypatch)
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    args = ["fit", str(SCENES / "furnace.toml"), "--target", str(tmp_path / "t.exr"), "--fit", "white.Kd"]
    assert main(args + ["--out", str(blocker / "fit")]) == 2
    line = _one_error_line(capsys)
    assert line.startswith(f"glasspt: error: --out: cannot write {blocker / 'fit'}:"), line
    assert main(args + ["--out", str(blocker)]) == 2
    line = _one_error_line(capsys)
    assert line.startswith(f"glasspt: error: --out: cannot write {blocker}:"), line
    assert started == []
    assert main(args + ["--out", str(tmp_path / "new" / "fit")]) == 2  # a writable folder goes on
    assert _one_error_line(capsys) == "glasspt: error: fit started"
    assert started == ["fit"]
