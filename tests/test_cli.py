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
                   '[materials.g]\nior = -1\n[[shapes]]\ntype = "sphere"\ncenter = [0, 0, 0]\nradius = 1\nmaterial = "g"\n')
    assert main(["render", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"glasspt: error: {bad}: materials.g.ior: must be > 0 (got -1)"]


def test_missing_scene_and_bad_output_name(tmp_path, capsys):
    assert main(["render", str(tmp_path / "none.toml")]) == 2
    assert "scene file not found" in capsys.readouterr().err
    assert main(["render", str(SCENES / "furnace.toml"), "-o", str(tmp_path / "x.png")]) == 2
    assert "expected a path ending in .exr" in capsys.readouterr().err
