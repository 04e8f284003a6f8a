"""The layering of the code, read from its import statements (issue 12, item 6).

The packages ``apit_drjit`` (the core), ``apit_ref`` (references and the stability cases) and
``apit_mitsuba`` (``plugin/``, the Mitsuba side) import each other without a circle, module
by module and package by package, and nothing under ``tests/`` imports ``experiments/``.
Every ``import`` / ``from ... import`` counts, at module level or inside a function (a lazy
import is still a dependency); the files are parsed with :mod:`ast`, nothing is imported.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Package name -> folder (``apit_mitsuba`` lives in ``plugin/``, see pyproject.toml).
PACKAGES = {"apit_drjit": ROOT / "apit_drjit", "apit_ref": ROOT / "apit_ref",
            "apit_mitsuba": ROOT / "plugin"}
#: The one circle this branch still has; the move of ``make_integrator`` /
#: ``render_to_files`` to ``plugin/integrator/render.py`` (branch issue11) removes it.
CLI_MAIN_JOB = frozenset({"apit_mitsuba.cli", "apit_mitsuba.comparison.main_job"})


def _module_name(package: str, folder: Path, path: Path) -> str:
    parts = list(path.relative_to(folder).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join([package, *parts])


def modules() -> dict[str, Path]:
    """Every module of the three packages: dotted name -> file."""
    out = {}
    for package, folder in PACKAGES.items():
        for path in sorted(folder.rglob("*.py")):
            out[_module_name(package, folder, path)] = path
    return out


def imported_names(path: Path, module: str, known=None) -> set[str]:
    """Dotted names ``path`` imports (relative imports resolved against ``module``). For
    ``from X import y``: ``X.y`` where that is a module of ``known`` (``from . import walk``
    imports the submodule; the package itself only as Python always loads a parent first),
    else ``X``."""
    is_pkg = path.name == "__init__.py"
    base = module.split(".") if is_pkg else module.split(".")[:-1]
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                stem = base[:len(base) - (node.level - 1)] if node.level > 1 else base
                target = ".".join(stem + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            subs = {f"{target}.{a.name}" for a in node.names}
            found = subs & set(known or ())
            names.update(found)
            if found != subs:
                names.add(target)
    return names


def import_graph() -> dict[str, set[str]]:
    """Module -> the modules of the three packages it imports."""
    mods = modules()
    graph = {}
    for name, path in mods.items():
        graph[name] = {m for m in imported_names(path, name, mods) if m in mods and m != name}
    return graph


def circles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(frozenset(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_circle_finder_sees_a_circle():
    """The checker itself: a -> b -> c -> a is one circle, d -> a none; a relative import in
    a package's ``__init__`` resolves inside that package."""
    found = circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}})
    assert found == [frozenset("abc")]
    assert circles({"a": {"b"}, "b": set()}) == []
    init = PACKAGES["apit_ref"] / "__init__.py"
    assert "apit_ref.meshes" in imported_names(init, "apit_ref")
    accel = PACKAGES["apit_drjit"] / "accel.py"
    names = imported_names(accel, "apit_drjit.accel", modules())
    assert "apit_drjit.fragments" in names and "apit_drjit" not in names


def test_graph_is_read_from_the_sources():
    """Known edges are in the graph (so an empty graph cannot pass the circle test)."""
    g = import_graph()
    assert "apit_drjit.walk" in g["apit_drjit.accel"]
    assert "apit_mitsuba.intersection.backends" in g["apit_mitsuba.comparison.agreement"]
    assert "apit_ref.brute" in g["apit_ref.hit_compare"]


def test_no_import_circle_between_modules():
    """No circle among the modules of apit_drjit, apit_ref and apit_mitsuba."""
    found = circles(import_graph())
    assert not found, "import circles: " + "; ".join(" <-> ".join(sorted(c)) for c in found)


def test_cli_and_main_job_import_no_circle():
    """``apit_mitsuba.cli`` (the command line) and ``apit_mitsuba.comparison.main_job`` (a command it
    runs) are not on a circle: the main job imports library modules, not the CLI."""
    assert CLI_MAIN_JOB not in circles(import_graph())


def _layer(module: str) -> str:
    """The layer of a module: its package, with ``apit_ref.cases`` (the stability cases of
    both sides, judged against the references) a layer of its own above the Mitsuba side."""
    if module == "apit_ref.cases" or module.startswith("apit_ref.cases."):
        return "apit_ref.cases"
    return module.split(".")[0]


def test_no_import_circle_between_packages():
    """Layer level: the core imports no other layer; the references (``apit_ref`` but its
    cases) do not import the Mitsuba side; the stability cases (``apit_ref.cases``, the
    Mitsuba side's shading cases among them) sit above both; any edge between two layers runs
    one way only."""
    g = import_graph()
    edges = {(_layer(a), _layer(b)) for a, bs in g.items() for b in bs}
    layers = {a for a, _ in edges} | {b for _, b in edges}
    pkg = {p: {b for a, b in edges if a == p and b != p} for p in layers}
    assert not circles(pkg), f"layer-level circle: {sorted(edges)}"
    assert pkg["apit_drjit"] == set(), f"the core imports {pkg['apit_drjit']}"
    assert "apit_mitsuba" not in pkg["apit_ref"], "the references import the Mitsuba side"
    assert "apit_ref.cases" not in pkg["apit_mitsuba"], "the Mitsuba side imports the cases"


def test_plugin_is_grouped_by_kind():
    """``plugin/`` holds sub-packages by kind (issue 17), not a flat folder of modules: at its
    top level only the package itself and the command line."""
    top = sorted(p.name for p in PACKAGES["apit_mitsuba"].glob("*.py"))
    assert top == ["__init__.py", "cli.py"], top
    subs = sorted(p.parent.name for p in PACKAGES["apit_mitsuba"].glob("*/__init__.py"))
    assert subs == ["comparison", "integrator", "intersection", "scenes"], subs


def test_tests_import_nothing_from_experiments():
    """The test suite stands on the packages alone: no test module imports ``experiments``
    (a study script may change or go; what a test needs lives in a package)."""
    bad = []
    for path in sorted(Path(__file__).parent.glob("*.py")):
        for name in imported_names(path, "tests." + path.stem):
            if name == "experiments" or name.startswith("experiments.") or name in (
                    "_study", "stability_cases", "stability_shading"):
                bad.append(f"{path.name}: {name}")
    assert not bad, "tests import from experiments/: " + ", ".join(bad)


def test_no_test_skips_when_the_core_is_missing():
    """A missing core must fail, not skip (issue 12, 6e): no test module guards itself on
    whether ``apit_drjit.build`` exists (the old ``needs_core`` / ``CORE`` markers). Read
    from the sources: any ``hasattr(apit_drjit, ...)`` or a name ``needs_core``."""
    bad = []
    for path in sorted(Path(__file__).parent.glob("*.py")):
        if path.name == Path(__file__).name:
            continue
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Name) and node.id == "needs_core":
                bad.append(f"{path.name}:{node.lineno} needs_core")
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
                    and node.func.id == "hasattr" and node.args
                    and isinstance(node.args[0], ast.Name) and node.args[0].id == "apit_drjit"):
                bad.append(f"{path.name}:{node.lineno} hasattr(apit_drjit, ...)")
    assert not bad, "tests that skip on a missing core: " + ", ".join(bad)
