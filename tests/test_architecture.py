"""The package layout as a contract, checked over the source's AST (nothing is imported).

- ``companion`` (the product) imports nothing from ``sitl`` (its test stand-in) or ``harness``;
- ``sitl`` imports nothing from ``companion`` or ``harness``, so it does not share the product's
  bugs by importing it;
- ``mavcommon`` (what both ends speak) imports none of the three;
- no import cycle among the modules of these packages.

Every import counts for the rooms: module level, inside functions or ``if TYPE_CHECKING``, and
relative ones (resolved to absolute names). The cycle check leaves out the ``if TYPE_CHECKING``
ones: they name a type for annotations and never run (a mixin naming the class it is mixed into). ``from pkg import name`` counts as an import of ``pkg.name`` when that
is a module, else of ``pkg``.

Cycle check: modules are the nodes, every import above an edge. A package's ``__init__`` is a node
too, with edges to the submodules it imports: ``from pkg import name`` runs ``pkg/__init__.py``, so a
module that takes a re-exported name from a package facade depends on everything the facade
imports. No edge is left out.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator, Mapping
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("companion", "sitl", "mavcommon", "harness")
#: package -> top-level packages it must not import
FORBIDDEN: dict[str, tuple[str, ...]] = {
    "companion": ("sitl", "harness"),
    "sitl": ("companion", "harness"),
    "mavcommon": ("companion", "sitl", "harness"),
}


def module_files(root: Path = ROOT) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` under the packages present in ``root``."""
    out: dict[str, Path] = {}
    for pkg in PACKAGES:
        base = root / pkg
        if not base.is_dir():
            continue
        for path in sorted(base.rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def _type_checking_only(tree: ast.AST) -> set[int]:
    """ids of the import nodes under an ``if TYPE_CHECKING:`` (or ``typing.TYPE_CHECKING``) body."""
    out: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and (
                (isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING")
                or (isinstance(node.test, ast.Attribute) and node.test.attr == "TYPE_CHECKING")):
            for stmt in node.body:
                out.update(id(n) for n in ast.walk(stmt) if isinstance(n, (ast.Import, ast.ImportFrom)))
    return out


def imported_names(module: str, path: Path, known: Mapping[str, Path],
                   runtime_only: bool = False) -> Iterator[tuple[str, int]]:
    """``(absolute module name, line)`` of every import in the file, at any nesting depth
    (``runtime_only``: without those under ``if TYPE_CHECKING``)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    skip = _type_checking_only(tree) if runtime_only else set()
    # the package a relative import is relative to
    package = module if _is_package(path) else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = package.split(".") if package else []
                if node.level > 1:
                    base_parts = base_parts[:len(base_parts) - (node.level - 1)]
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                yield (sub if sub in known else base), node.lineno


def import_graph(root: Path = ROOT, runtime_only: bool = False
                 ) -> tuple[dict[str, set[str]], list[tuple[str, str, int]]]:
    """Edges between the modules found and every import as ``(importer, imported, line)``,
    including imports of outside modules (``runtime_only``: not the ``if TYPE_CHECKING`` ones)."""
    known = module_files(root)
    graph: dict[str, set[str]] = {m: set() for m in known}
    imports: list[tuple[str, str, int]] = []
    for mod, path in known.items():
        for name, line in imported_names(mod, path, known, runtime_only):
            imports.append((mod, name, line))
            target = name
            while target and target not in known:   # a name inside a module: the module itself
                target = target.rpartition(".")[0]
            if not target or target == mod:
                continue
            graph[mod].add(target)
    return graph, imports


def find_cycle(graph: Mapping[str, set[str]]) -> list[str] | None:
    """One import cycle as ``[a, b, ..., a]``, or None. Iterative DFS (deterministic order)."""
    state: dict[str, int] = {}        # 1 = on the stack, 2 = done
    for start in sorted(graph):
        if state.get(start):
            continue
        stack: list[tuple[str, Iterator[str]]] = [(start, iter(sorted(graph[start])))]
        path = [start]
        state[start] = 1
        while stack:
            node, children = stack[-1]
            child = next(children, None)
            if child is None:
                state[node] = 2
                stack.pop()
                path.pop()
                continue
            if state.get(child) == 1:
                return path[path.index(child):] + [child]
            if not state.get(child):
                state[child] = 1
                path.append(child)
                stack.append((child, iter(sorted(graph.get(child, ())))))
    return None


def strongly_connected(graph: Mapping[str, set[str]]) -> list[set[str]]:
    """The groups of two or more modules that import each other, directly or through others."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    groups: list[set[str]] = []
    for root in sorted(graph):
        if root in index:
            continue
        work: list[tuple[str, Iterator[str]]] = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                group = set()
                while True:
                    m = stack.pop()
                    on_stack.discard(m)
                    group.add(m)
                    if m == node:
                        break
                if len(group) > 1:
                    groups.append(group)
    return groups


def all_cycles(graph: Mapping[str, set[str]]) -> list[list[str]]:
    """One cycle per group of :func:`strongly_connected`, so a report names every circle once."""
    out = []
    for group in strongly_connected(graph):
        sub = {m: graph[m] & group for m in group}
        cycle = find_cycle(sub)
        assert cycle is not None
        out.append(cycle)
    return sorted(out)


def test_the_packages_are_found():
    found = {m.partition(".")[0] for m in module_files()}
    assert {"companion", "sitl", "mavcommon"} <= found


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_imports_stay_in_their_rooms(package: str):
    _, imports = import_graph()
    files = module_files()
    bad = sorted({f"{files[mod].relative_to(ROOT)}:{line}: {mod} imports {name}"
                  for mod, name, line in imports
                  if mod.partition(".")[0] == package and name.partition(".")[0] in FORBIDDEN[package]})
    assert not bad, f"{package} must not import {', '.join(FORBIDDEN[package])}:\n" + "\n".join(bad)


def test_no_import_cycle():
    graph, _ = import_graph(runtime_only=True)
    cycles = all_cycles(graph)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_checker_sees_function_level_relative_and_cyclic_imports(tmp_path: Path):
    """The checker itself on a small tree: a function-level relative import and a two-module cycle."""
    pkg = tmp_path / "companion"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def f():\n    from .sub import b\n    import sitl.sim\n")
    (pkg / "sub" / "__init__.py").write_text("from .c import g\n")
    (pkg / "sub" / "b.py").write_text("from ..a import f\n")
    (pkg / "sub" / "c.py").write_text("from companion.sub import b\n")
    (pkg / "d.py").write_text("from companion.sub import g\n")
    graph, imports = import_graph(tmp_path)
    assert ("companion.a", "companion.sub.b", 2) in imports
    assert ("companion.a", "sitl.sim", 3) in imports
    assert ("companion.sub.b", "companion.a", 1) in imports
    assert graph["companion.d"] == {"companion.sub"}       # a re-exported name: the facade
    assert graph["companion.sub"] == {"companion.sub.c"}
    assert find_cycle(graph) == ["companion.a", "companion.sub.b", "companion.a"]
    assert all_cycles(graph) == [["companion.a", "companion.sub.b", "companion.a"]]
    (pkg / "sub" / "b.py").write_text("import companion.d\n")   # b -> d -> sub -> c -> b
    assert all_cycles(import_graph(tmp_path)[0]) == [
        ["companion.d", "companion.sub", "companion.sub.c", "companion.sub.b", "companion.d"]]
    # a back edge only for annotations: a room violation still, but no runtime cycle
    (pkg / "sub" / "b.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                                      "    import companion.d\n    import sitl.plant\n")
    assert all_cycles(import_graph(tmp_path, runtime_only=True)[0]) == []
    assert ("companion.sub.b", "sitl.plant", 4) in import_graph(tmp_path)[1]
