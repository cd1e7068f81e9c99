"""The package's layout: folder floors, no import circles, short module docs.

The floors, bottom first (docs/development.md, "Layout"): a module may
import its own floor and those below it, never one above, and no import
may close a circle, counting the imports inside functions too. The face
``kdiff`` (``kdiff/__init__.py``) is the top floor: nothing in the package
imports it.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1] / "kdiff"

FLOORS = (
    ("kdiff._version", "kdiff.pytree", "kdiff.xla_flags", "kdiff.paper"),
    ("kdiff.model",),
    ("kdiff.validate",),
    ("kdiff.config",),
    ("kdiff.world",),
    ("kdiff.sim",),
    ("kdiff.io",),
    ("kdiff.analysis",),
    ("kdiff.optim",),
    ("kdiff.studies",),
    ("kdiff.viz",),
    ("kdiff.sweep",),
    ("kdiff.hardware",),
    ("kdiff.cli",),
    ("kdiff", "kdiff.__main__"),
)


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _is_module(name: str) -> bool:
    path = ROOT.parent.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def _imports(path: pathlib.Path) -> set[str]:
    """Every kdiff module ``path`` imports, at any depth of its code."""
    module = _module_name(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.split(".")[0] == "kdiff")
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            if source.split(".")[0] != "kdiff":
                continue
            for alias in node.names:
                full = f"{source}.{alias.name}"
                found.add(full if _is_module(full) else source)
    found.discard(module)
    return found


def _graph() -> dict[str, set[str]]:
    return {_module_name(p): _imports(p) for p in sorted(ROOT.rglob("*.py"))}


def _floor(module: str) -> int:
    best, floor = -1, None
    for i, names in enumerate(FLOORS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and len(name) > best:
                best, floor = len(name), i
    assert floor is not None, f"{module} is on no floor: add it to FLOORS"
    return floor


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_package_has_no_import_circle():
    assert _cycles(_graph()) == []


def test_the_circle_finder_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [
        ["a", "b", "c"]
    ]


def test_no_module_imports_a_higher_floor():
    wrong = [
        f"{a} (floor {_floor(a)}) imports {b} (floor {_floor(b)})"
        for a, targets in _graph().items()
        for b in sorted(targets)
        if _floor(b) > _floor(a)
    ]
    assert wrong == []


def test_the_import_reader_sees_imports_inside_functions(tmp_path, monkeypatch):
    pkg = tmp_path / "kdiff"
    (pkg / "sim").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sim" / "__init__.py").write_text("")
    (pkg / "sim" / "types.py").write_text("")
    (pkg / "config.py").write_text(
        "def f():\n    from kdiff.sim import types\n    import kdiff.sim\n"
    )
    monkeypatch.setattr(f"{__name__}.ROOT", pkg)
    assert _imports(pkg / "config.py") == {"kdiff.sim.types", "kdiff.sim"}
    assert _floor("kdiff.config") < _floor("kdiff.sim.types")


def test_at_most_ten_modules_sit_directly_under_kdiff():
    flat = sorted(p.name for p in ROOT.glob("*.py"))
    assert len(flat) <= 10, flat


@pytest.mark.parametrize(
    "folder", sorted(p.parent.name for p in ROOT.glob("*/__init__.py"))
)
def test_every_folder_has_a_face_with_a_docstring_and_its_public_names(folder):
    face = ROOT / folder / "__init__.py"
    tree = ast.parse(face.read_text())
    assert ast.get_docstring(tree), f"kdiff/{folder}/__init__.py has no docstring"
    names = [
        t.id
        for node in tree.body
        if isinstance(node, ast.Assign)
        for t in node.targets
        if isinstance(t, ast.Name)
    ]
    assert "__all__" in names, f"kdiff/{folder}/__init__.py has no __all__"


@pytest.mark.parametrize(
    "path", sorted(str(p.relative_to(ROOT.parent)) for p in ROOT.rglob("*.py"))
)
def test_module_docstrings_state_the_contract_in_at_most_40_lines(path):
    doc = ast.get_docstring(ast.parse((ROOT.parent / path).read_text())) or ""
    lines = len(doc.splitlines())
    assert lines <= 40, f"{path}: {lines} lines"


def test_test_files_have_unique_basenames():
    # pytest imports test files by basename (rootdir mode, no __init__.py).
    names = [p.name for p in (ROOT.parent / "tests").rglob("test_*.py")]
    assert sorted({n for n in names if names.count(n) > 1}) == []
