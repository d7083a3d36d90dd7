"""The README's examples stay true: its minimal scene renders, its Python example calls only
names and keywords that exist, and its links point at files that exist."""

from __future__ import annotations

import ast
import inspect
import re
from pathlib import Path

import numpy as np

import glasspt

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", README, flags=re.S)


def test_minimal_scene_loads_and_shows_red_glass(tmp_path):
    """The minimal scene's sphere has Kt = (0.9, 0.3, 0.3) over a chord of about 0.8 units, so
    what is seen through it keeps about 0.92 of its red and 0.38 of its green: the film's
    centre, averaged over 16 pixels of 32 paths each, has red / green 1.83 to 1.91 over seeds 0
    to 3 (a spread of about 0.03), where clear glass would show at most about 1 (the sky's
    0.5 / 0.6, the grey floor's 1). The bound 1.5 lies far outside that noise on both sides."""
    (toml,) = _blocks("toml")
    path = tmp_path / "minimal.toml"
    path.write_text(toml)
    scene = glasspt.load_scene(path)
    img = np.asarray(glasspt.render(scene, spp=32, seed=0, width=16, height=16))
    assert img.shape == (16, 16, 3) and np.all(np.isfinite(img))
    centre = img[6:10, 6:10].mean(axis=(0, 1))
    assert centre[0] > 1.5 * centre[1], centre


def test_python_example_calls_what_exists():
    """Every ``glasspt.NAME(...)`` call in the README's Python block names a public function
    and passes only keywords it takes."""
    (code,) = _blocks("python")
    calls = [n for n in ast.walk(ast.parse(code)) if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)
             and isinstance(n.func.value, ast.Name) and n.func.value.id == "glasspt"]
    assert {c.func.attr for c in calls} >= {"load_scene", "render", "write_exr", "fit"}
    for call in calls:
        fn = getattr(glasspt, call.func.attr)
        params = inspect.signature(fn).parameters
        takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
        for kw in call.keywords:
            assert takes_any or kw.arg in params, f"glasspt.{call.func.attr} takes no {kw.arg!r}"


def test_links_point_at_files():
    """Every relative link of the README (and of the docs it links) names a file of the repo."""
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        text = page.read_text()
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
            if "://" in target:
                continue
            assert (page.parent / target).exists(), f"{page.relative_to(ROOT)}: broken link {target}"
