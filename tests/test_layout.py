"""Package layout checks that import-linter cannot express, on the source (`ast`, nothing imported):

  - no cross-module use of a private name (`from x import _y`, `x._y` on an imported ttsjax module, or a
    private attribute of another module's object), in `ttsjax/` and in `experiments/`, `benchmarks/`, `tests/`;
  - no import cycle between ttsjax modules (imports inside functions count: they run too);
  - no import against the layer order, read from the `layers` contract in pyproject.toml (one source).

The checker is tested first on small synthetic trees with known answers, so a broken checker fails.
"""

from __future__ import annotations

import ast
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "ttsjax"


@dataclass(frozen=True)
class Import:
    source: str   # importing module
    target: str   # imported module (the deepest module the statement names)
    line: int


@dataclass(frozen=True)
class Module:
    name: str
    path: Path
    tree: ast.Module
    is_package: bool


def load_package(root: Path, package: str) -> dict[str, Module]:
    """Every module of `root/package`, by dotted name."""
    out = {}
    for path in sorted((root / package).rglob("*.py")):
        rel = path.relative_to(root).with_suffix("")
        parts = list(rel.parts)
        is_package = parts[-1] == "__init__"
        if is_package:
            parts = parts[:-1]
        name = ".".join(parts)
        out[name] = Module(name, path, ast.parse(path.read_text(), str(path)), is_package)
    return out


def _resolve_from(module: Module | None, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = module.name.split(".") if module is not None else []
    if module is not None and not module.is_package:
        base = base[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def module_imports(tree: ast.Module, known: set[str], module: Module | None = None):
    """(target module, line, bound alias or None, imported name or None) for every import statement anywhere
    in `tree` (function bodies included) whose target is in `known`. `from p import m` names module p.m when
    that is a module, else p (with the imported name)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                parts = a.name.split(".")
                target = next((".".join(parts[:n]) for n in range(len(parts), 0, -1)
                               if ".".join(parts[:n]) in known), None)
                if target is not None:
                    # `import a.b` binds `a` (alias None); `import a.b as m` binds m to a.b
                    yield target, node.lineno, a.asname, None
        elif isinstance(node, ast.ImportFrom):
            base = _resolve_from(module, node)
            for a in node.names:
                sub = f"{base}.{a.name}" if base else a.name
                if sub in known:
                    yield sub, node.lineno, a.asname or a.name, None
                elif base in known:
                    yield base, node.lineno, None, a.name


def import_graph(modules: dict[str, Module]) -> list[Import]:
    known = set(modules)
    edges = []
    for m in modules.values():
        for target, line, _, _ in module_imports(m.tree, known, m):
            if target in known and target != m.name:
                edges.append(Import(m.name, target, line))
    return edges


def find_cycles(edges: list[Import]) -> list[list[str]]:
    """One cycle path [a, b, ..., a] per strongly connected component with more than one module (Tarjan)."""
    graph: dict[str, list[str]] = {}
    for e in edges:
        graph.setdefault(e.source, []).append(e.target)
        graph.setdefault(e.target, [])
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components = []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(set(graph[v])):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                components.append(set(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    cycles = []
    for comp in components:  # a shortest way back to the start, inside the component (breadth-first)
        start = min(comp)
        prev = {start: None}
        frontier = [start]
        found = None
        while frontier and found is None:
            nxt = []
            for v in frontier:
                for w in sorted(set(graph[v])):
                    if w == start:
                        found = v
                        break
                    if w in comp and w not in prev:
                        prev[w] = v
                        nxt.append(w)
                if found is not None:
                    break
            frontier = nxt
        path = [start]
        v = found
        while v is not None and v != start:
            path.append(v)
            v = prev[v]
        cycles.append([start] + path[1:][::-1] + [start])
    return cycles


def read_layers(pyproject: Path) -> list[list[str]]:
    """The layers contract of pyproject.toml, highest layer first; each layer a list of sibling packages."""
    config = tomllib.loads(pyproject.read_text())["tool"]["importlinter"]
    for contract in config["contracts"]:
        if contract["type"] == "layers":
            return [[p.strip() for p in layer.replace(":", "|").split("|")] for layer in contract["layers"]]
    raise AssertionError("no layers contract in pyproject.toml")


def layer_violations(edges: list[Import], layers: list[list[str]]) -> list[str]:
    """An import from a lower layer to a higher one, or between two different packages of the same layer."""

    def where(module):
        for i, layer in enumerate(layers):
            for p in layer:
                if module == p or module.startswith(p + "."):
                    return i, p
        return None

    out = []
    for e in edges:
        a, b = where(e.source), where(e.target)
        if a is None or b is None or a[1] == b[1]:
            continue
        if b[0] < a[0] or b[0] == a[0]:
            out.append(f"{e.source}:{e.line} imports {e.target} ({a[1]} may not import {b[1]})")
    return out


def _defined_names(tree: ast.Module) -> set[str]:
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            names.add(node.id)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
            names.add(node.attr)
        elif isinstance(node, ast.arg):
            names.add(node.arg)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
    return names


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_uses(path: Path, tree: ast.Module, known: set[str], module: Module | None = None,
                 foreign_attributes: bool = True) -> list[str]:
    """Uses in one file of a private name that belongs to another ttsjax module:
    `from ttsjax.x import _y`; `m._y` where m is bound to a ttsjax module by an import; and (when
    `foreign_attributes`) `obj._y` on anything but self/cls where `_y` is defined nowhere in this file."""
    out = []
    aliases: dict[str, str] = {}
    other_modules = set()   # names bound to modules outside the package (argparse._SubParsersAction is theirs)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            other_modules |= {a.asname or a.name.split(".")[0] for a in node.names}
    for target, line, alias, name in module_imports(tree, known, module):
        if name is not None and _private(name):
            out.append(f"{path}:{line}: from {target} import {name}")
        elif name is None:
            aliases[alias or target.split(".")[0]] = target if alias else target.split(".")[0]
    own = _defined_names(tree)
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Attribute) and _private(node.attr)):
            continue
        base = node.value
        dotted = []
        while isinstance(base, ast.Attribute):
            dotted.append(base.attr)
            base = base.value
        if isinstance(base, ast.Name) and base.id in aliases:
            mod = ".".join([aliases[base.id]] + dotted[::-1])
            if mod in known or not dotted:
                out.append(f"{path}:{node.lineno}: {mod}.{node.attr}")
                continue
        if isinstance(base, ast.Name) and base.id in other_modules and base.id not in aliases:
            continue
        if foreign_attributes and not (isinstance(node.value, ast.Name) and node.value.id in ("self", "cls")) \
                and node.attr not in own:
            out.append(f"{path}:{node.lineno}: .{node.attr} (a private attribute defined in another module)")
    return out


def package_report(root: Path, package: str, pyproject: Path | None = None, extra_dirs=()) -> dict[str, list]:
    modules = load_package(root, package)
    known = set(modules)
    edges = import_graph(modules)
    privates = []
    for m in modules.values():
        privates += private_uses(m.path.relative_to(root), m.tree, known, m)
    for d in extra_dirs:
        for path in sorted((root / d).rglob("*.py")):
            tree = ast.parse(path.read_text(), str(path))
            # tests poke their own fakes' privates: there only ttsjax modules are followed
            privates += private_uses(path.relative_to(root), tree, known, foreign_attributes=d != "tests")
    layers = read_layers(pyproject) if pyproject is not None else []
    return {"private": privates, "cycles": find_cycles(edges), "layers": layer_violations(edges, layers)}


# ---- the checker on synthetic trees with known answers ------------------------------------------------------
def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        p = tmp_path / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return tmp_path


LAYERS_TOML = """
[tool.importlinter]
root_package = "pkg"
[[tool.importlinter.contracts]]
name = "layers"
type = "layers"
layers = ["pkg.top", "pkg.left | pkg.right", "pkg.low"]
"""


def test_checker_finds_a_cycle_through_a_function_level_import(tmp_path):
    root = _tree(tmp_path, {
        "pkg/__init__.py": "", "pkg/low/__init__.py": "", "pkg/low/a.py": "from pkg.low import b\n",
        "pkg/low/b.py": "def f():\n    from pkg.low.c import g\n    return g\n",
        "pkg/low/c.py": "import pkg.low.a as a\n", "pkg/low/d.py": "from pkg.low import a\n"})
    edges = import_graph(load_package(root, "pkg"))
    assert find_cycles(edges) == [["pkg.low.a", "pkg.low.b", "pkg.low.c", "pkg.low.a"]]
    assert find_cycles([e for e in edges if e.source != "pkg.low.b"]) == []


def test_checker_finds_private_reach_ins_and_allows_own_privates(tmp_path):
    root = _tree(tmp_path, {
        "pkg/__init__.py": "", "pkg/low/__init__.py": "",
        "pkg/low/a.py": "def _helper():\n    return 1\n\n\nclass A:\n    def _step(self):\n        return _helper()\n",
        "pkg/low/b.py": "from pkg.low.a import _helper\n", "pkg/low/c.py": "from pkg.low import a\nx = a._helper()\n",
        "pkg/low/d.py": "from .a import A\n\n\ndef f(obj: A):\n    return obj._step() + A.__name__\n",
        "pkg/low/e.py": "class E:\n    def _own(self):\n        return 1\n\n\ndef f(e):\n    return e._own()\n"})
    report = package_report(root, "pkg")
    found = sorted(r.split(": ", 1)[1] for r in report["private"])
    assert found == ["._step (a private attribute defined in another module)", "from pkg.low.a import _helper",
                     "pkg.low.a._helper"]
    assert report["cycles"] == []


def test_checker_finds_imports_against_the_layers(tmp_path):
    root = _tree(tmp_path, {
        "pyproject.toml": LAYERS_TOML, "pkg/__init__.py": "", "pkg/top/__init__.py": "from pkg.left import x\n",
        "pkg/left/__init__.py": "", "pkg/left/x.py": "from pkg.low import y\n\n\ndef f():\n    import pkg.top\n",
        "pkg/right/__init__.py": "from pkg.left import x\n", "pkg/low/__init__.py": "", "pkg/low/y.py": ""})
    assert read_layers(root / "pyproject.toml") == [["pkg.top"], ["pkg.left", "pkg.right"], ["pkg.low"]]
    report = package_report(root, "pkg", root / "pyproject.toml")
    assert sorted(v.split(" (")[0] for v in report["layers"]) == [
        "pkg.left.x:5 imports pkg.top", "pkg.right:1 imports pkg.left.x"]


# ---- the real package ---------------------------------------------------------------------------------------
# Known findings outside this change, without line numbers; a new finding fails, a fixed one may be dropped here.
KNOWN = {
    "private": {
        # unit tests of a module's own private helper (the GL context choice): testing it directly is the point
        "tests/test_render.py: ttsjax.sim.render._context_class",
    },
    "cycles": set(),
    "layers": set(),
}


def _unlisted(found, known):
    """New findings; an allowed entry that is no longer found is stale and fails too, so the list only shrinks."""
    stale = sorted(known - set(found))
    assert not stale, f"allowed findings no longer found, remove them from KNOWN: {stale}"
    return sorted(set(found) - known)


@pytest.fixture(scope="module")
def report():
    return package_report(ROOT, PACKAGE, ROOT / "pyproject.toml", extra_dirs=("experiments", "benchmarks", "tests"))


def test_no_private_names_used_across_modules(report):
    found = [re.sub(r":\d+:", ":", r) for r in report["private"]]
    assert _unlisted(found, KNOWN["private"]) == []


def test_no_import_cycles(report):
    assert _unlisted([" -> ".join(c) for c in report["cycles"]], KNOWN["cycles"]) == []


def test_imports_follow_the_layers(report):
    assert _unlisted([re.sub(r":\d+ imports (\S+) .*", r" imports \1", v) for v in report["layers"]],
                     KNOWN["layers"]) == []


def test_every_package_is_in_a_layer():
    layers = {p for layer in read_layers(ROOT / "pyproject.toml") for p in layer}
    packages = {f"{PACKAGE}.{p.name}" for p in (ROOT / PACKAGE).iterdir() if (p / "__init__.py").exists()}
    assert packages == layers


def test_old_public_module_names_still_resolve():
    """`from ttsjax import scoring` (the scorer as a library) and the other names public before the layers."""
    import importlib

    import ttsjax
    from ttsjax import scoring

    assert scoring is importlib.import_module("ttsjax.policy.scoring")
    for name, target in ttsjax.MOVED_MODULES.items():
        assert getattr(ttsjax, name) is importlib.import_module(target), name
    with pytest.raises(AttributeError):
        ttsjax.no_such_module  # noqa: B018
