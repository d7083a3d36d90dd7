"""The public namespace: every name the package exports exists."""

from __future__ import annotations

import glasspt


def test_every_name_in_all_resolves():
    missing = [name for name in glasspt.__all__ if not hasattr(glasspt, name)]
    assert missing == []


def test_star_import_gives_the_errors():
    ns: dict = {}
    exec("from glasspt import *", ns)
    assert set(glasspt.__all__) <= set(ns)
    assert issubclass(ns["SceneError"], ns["GlassptError"])
    assert issubclass(ns["ImageError"], ns["GlassptError"])
    assert issubclass(ns["UsageError"], ns["GlassptError"])
