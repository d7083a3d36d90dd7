"""The package's layers: glasspt's first-level parts (its subpackages and top-level modules)
import one another without a cycle, so that each layer imports only the layers below it.

Imports are read from the source with ``ast``, nothing is imported: imports inside functions
(the lazy ones) count as much as module-level ones, since they are dependencies all the same.
"""

from __future__ import annotations

import ast
import itertools
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent / "glasspt"
FACADE = "glasspt"  # the package's own __init__.py: it imports every layer, nothing may import it


def _parts() -> set[str]:
    """The names of glasspt's first-level parts: subpackages and top-level modules."""
    names = {p.name for p in ROOT.iterdir() if p.is_dir() and any(p.rglob("*.py"))}
    names |= {p.stem for p in ROOT.glob("*.py") if p.stem != "__init__"}
    return names


def _module_path(path: Path) -> list[str]:
    """``glasspt/integrator/path.py`` -> ["glasspt", "integrator", "path"]; a package's
    ``__init__.py`` is the package itself."""
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    return parts[:-1] if parts[-1] == "__init__" else parts


def _imported_modules(path: Path) -> list[str]:
    """Every absolute module name ``path`` imports. ``from glasspt import b`` gives ``glasspt.b``
    (``b`` may be a part or a name of the facade); parent packages, whose ``__init__`` Python runs
    on the way to any submodule, are not counted."""
    module = _module_path(path)
    package = module if path.name == "__init__.py" else module[:-1]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                stem = ".".join(base + ([node.module] if node.module else []))
            else:
                stem = node.module or ""
            if stem == "glasspt":
                found += [f"{stem}.{alias.name}" for alias in node.names]
            else:
                found.append(stem)
    return found


def import_graph() -> dict[str, dict[str, list[str]]]:
    """part -> {imported part: [files that import it]}, between glasspt's first-level parts and
    the facade (``glasspt/__init__.py``)."""
    parts = _parts()
    graph: dict[str, dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
    for path in sorted(ROOT.rglob("*.py")):
        module = _module_path(path)
        source = module[1] if len(module) > 1 else FACADE
        for name in _imported_modules(path):
            pieces = name.split(".")
            if pieces[0] != "glasspt":
                continue
            if len(pieces) == 1:
                target = FACADE
            elif pieces[1] in parts:
                target = pieces[1]
            else:  # ``from glasspt import Renderer``: a name of the facade
                target = FACADE
            if target != source:
                graph[source][target].append(str(path.relative_to(ROOT.parent)))
    return graph


def find_cycle(edges: dict[str, set[str]] | dict[str, dict[str, list[str]]]) -> list[str] | None:
    """One cycle ``[a, b, ..., a]`` of the directed graph, or None if it has none."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(edges):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_find_cycle_finds_one():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"lights": {"integrator"}, "integrator": {"bsdf", "lights"}, "bsdf": set()}) == [
        "integrator", "lights", "integrator"]


def test_the_graph_sees_the_known_imports():
    # a parser that found nothing would pass the cycle test vacuously
    graph = import_graph()
    assert "core" in graph["lights"] and "lights" in graph["integrator"] and "integrator" in graph[FACADE]


def test_no_import_cycle_between_parts():
    graph = import_graph()
    cycle = find_cycle(graph)
    if cycle:
        why = [f"{a} -> {b} ({', '.join(sorted(set(graph[a][b])))})" for a, b in itertools.pairwise(cycle)]
        raise AssertionError("import cycle between glasspt's parts:\n  " + "\n  ".join(why))


def test_no_part_imports_another_parts_private_names():
    # a leading underscore means "this part's own": another part that needs it needs a public name
    found = []
    for path in sorted(ROOT.rglob("*.py")):
        module = _module_path(path)
        package = module if path.name == "__init__.py" else module[:-1]
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if not isinstance(node, ast.ImportFrom):
                continue
            base = package[: len(package) - node.level + 1] if node.level else []
            target = base + (node.module.split(".") if node.module else [])
            same_part = len(module) > 1 and len(target) > 1 and target[1] == module[1]
            private = [a.name for a in node.names if a.name.startswith("_") and not a.name.startswith("__")]
            if target[:1] == ["glasspt"] and private and not same_part:
                found.append(f"{path.relative_to(ROOT.parent)}: {'.'.join(target)}.{', '.join(private)}")
    assert found == []


def test_core_imports_no_other_layer():
    assert dict(import_graph().get("core", {})) == {}


def test_every_folder_is_a_regular_package():
    # setuptools' find_packages (pyproject.toml) ships only folders with an __init__.py: a
    # namespace folder works in an editable install and is missing from a wheel
    missing = [str(d.relative_to(ROOT.parent)) for d in [ROOT, *ROOT.rglob("*")]
               if d.is_dir() and d.name != "__pycache__" and any(d.glob("*.py")) and not (d / "__init__.py").exists()]
    assert missing == []
