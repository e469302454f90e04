"""The project's layout rules, read from the source (docs/architecture.md, "Layout rules").

* A ``_name`` stays in its module: no module imports (or reads as ``module._name``) a private
  name of another first-party module. Helpers shared inside a package live in a ``_module`` of
  their own, whose names are free for the modules of that package (and below it); a
  ``_module`` is not imported from outside its package.
  The same holds for a private attribute or method of another module's class
  (``store._manifest(seg)`` in a module that does not define ``_manifest``).
* No import cycle among first-party modules, counting imports inside functions (what a
  function-level import hides is still a cycle); ``if TYPE_CHECKING:`` imports do not count.
* No module of runner/ over :data:`MAX_LINES` lines.

Every rule is checked over nhstab/, runner/, reports/ and hydra_plugins/. A breach that is
still open is listed in :data:`KNOWN` with the issue that owns it: :func:`test_rules` lets it
be, and fails once it is fixed until the entry is removed. Never widen a rule to let code pass.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("nhstab", "runner", "reports", "hydra_plugins")
MAX_LINES = 600
#: the directories whose modules have the line limit
LIMITED = ("runner",)

#: breaches still open: rule id -> the issue that owns them (remove an entry when it passes)
KNOWN: dict[str, str] = {}


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _modules() -> dict[str, Path]:
    """Dotted module name -> file, for every first-party module."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if "__pycache__" in path.parts:
                continue
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _is_package(name: str) -> bool:
    return MODULES.get(name, Path()).name == "__init__.py"


def _package_of(module: str) -> str:
    """The package a module belongs to (itself, for a package)."""
    return module if _is_package(module) else module.rpartition(".")[0]


def _owner_package(private_module: str) -> str:
    """The package whose modules may use a private module: the one that holds its first
    private component (``nhstab._provenance`` -> ``nhstab``)."""
    parts = private_module.split(".")
    i = next(i for i, p in enumerate(parts) if _private(p))
    return ".".join(parts[:i])


def _inside(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


class _Imports(ast.NodeVisitor):
    """Every first-party import of one module: (imported module, name or None, line), and the
    local names bound to first-party modules (for ``module._name`` reads)."""

    def __init__(self, module: str) -> None:
        self.module = module
        self.found: list[tuple[str, str | None, int]] = []
        self.bound: dict[str, str] = {}
        self.reads: list[tuple[str, str, int]] = []

    def visit_If(self, node: ast.If) -> None:
        if _type_checking(node):
            for n in node.orelse:
                self.visit(n)
            return
        self.generic_visit(node)

    def visit_Import(self, node: ast.Import) -> None:
        for a in node.names:
            if a.name.split(".")[0] in PACKAGES:
                self.found.append((a.name, None, node.lineno))
                if a.asname:
                    self.bound[a.asname] = a.name

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        if node.level:
            base = _package_of(self.module).split(".")
            base = base[:len(base) - node.level + 1]
            src = ".".join(base + ([node.module] if node.module else []))
        else:
            src = node.module or ""
        if src.split(".")[0] not in PACKAGES:
            return
        for a in node.names:
            sub = f"{src}.{a.name}"
            if sub in MODULES:
                self.found.append((sub, None, node.lineno))
                self.bound[a.asname or a.name] = sub
            else:
                self.found.append((src, a.name, node.lineno))

    def visit_Attribute(self, node: ast.Attribute) -> None:
        if isinstance(node.value, ast.Name) and node.value.id in self.bound and _private(
                node.attr):
            self.reads.append((self.bound[node.value.id], node.attr, node.lineno))
        self.generic_visit(node)


def _defined(tree: ast.Module) -> set[str]:
    """The private names a module defines: its functions, classes, methods, attributes
    (``self._x = ...``, class-level ``_x = ...``) and module-level names."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            out.add(node.name)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
            out.add(node.attr)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            out.add(node.id)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            out.add(node.target.id)
    return {n for n in out if _private(n)}


def _attributes(tree: ast.Module) -> list[tuple[str, int]]:
    """``obj._name`` reads of another object than ``self``/``cls``."""
    return [(n.attr, n.lineno) for n in ast.walk(tree)
            if isinstance(n, ast.Attribute) and _private(n.attr)
            and not (isinstance(n.value, ast.Name) and n.value.id in ("self", "cls"))]


def _scan() -> tuple[dict[str, str], dict[str, set[str]]]:
    """(rule id -> what breaks it, import graph module -> modules)."""
    breaches: dict[str, str] = {}
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    trees = {m: ast.parse(p.read_text(), str(p)) for m, p in MODULES.items()}
    defined = {m: _defined(t) for m, t in trees.items()}
    definers: dict[str, set[str]] = {}
    for m, names in defined.items():
        for n in names:
            definers.setdefault(n, set()).add(m)
    for module, path in MODULES.items():
        v = _Imports(module)
        v.visit(trees[module])
        bound_reads = {(n, line) for _, n, line in v.reads}
        for name, line in _attributes(trees[module]):
            if name in defined[module] or (name, line) in bound_reads:
                continue
            owners = sorted(o for o in definers.get(name, ()) if not _shared(o, module))
            if owners:
                breaches[f"private-attr {module} -> {owners[0]}.{name}"] = (
                    f"{path.relative_to(ROOT)}:{line} uses {name}, defined in {owners[0]}")
        for target, name, line in v.found:
            if target in MODULES and target != module:
                graph[module].add(target)
            where = f"{path.relative_to(ROOT)}:{line}"
            if any(_private(p) for p in target.split(".")) and not _inside(
                    module, _owner_package(target)):
                breaches[f"private-module {module} -> {target}"] = (
                    f"{where} imports the private module {target} from outside its package")
            if name is not None and _private(name) and not _shared(target, module):
                breaches[f"private-name {module} -> {target}.{name}"] = (
                    f"{where} imports {name} from {target}")
        for target, name, line in v.reads:
            if target != module and not _shared(target, module):
                breaches[f"private-name {module} -> {target}.{name}"] = (
                    f"{path.relative_to(ROOT)}:{line} reads {target}.{name}")
    return breaches, graph


def _shared(target: str, importer: str) -> bool:
    """Whether ``importer`` may use ``target``'s private names: ``target`` is a private module
    of a package that holds ``importer``."""
    return any(_private(p) for p in target.split(".")) and _inside(
        importer, _owner_package(target))


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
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


def _breaches() -> dict[str, str]:
    breaches, graph = _scan()
    for comp in _cycles(graph):
        # a package imports its own submodules to re-export them: the cycle is through it
        comp = [m for m in comp if not _is_package(m) or not all(
            _inside(o, m) for o in comp)]
        if len(comp) > 1:
            breaches["cycle " + " <-> ".join(comp)] = "import cycle: " + ", ".join(comp)
    for module, path in MODULES.items():
        if module.split(".")[0] in LIMITED:
            n = len(path.read_text().splitlines())
            if n > MAX_LINES:
                breaches[f"lines {module}"] = f"{path.relative_to(ROOT)}: {n} lines > {MAX_LINES}"
    return breaches


BREACHES = _breaches()


def test_rules():
    """No breach outside :data:`KNOWN`, and every entry of it still a breach (a fixed one is
    removed: the list says what is still open)."""
    new = sorted(set(BREACHES) - set(KNOWN))
    fixed = sorted(set(KNOWN) - set(BREACHES))
    assert not new, "; ".join(BREACHES[r] for r in new)
    assert not fixed, "fixed, remove from KNOWN: " + ", ".join(fixed)


def test_the_rules_see_the_code():
    """The scan reads every package and finds the imports it must judge (a rule that reads
    nothing cannot fail)."""
    breaches, graph = _scan()
    assert {"nhstab.store.store", "runner.app", "reports",
            "hydra_plugins.nhstab_batched_sweeper.batched_sweeper"} <= set(graph)
    assert "runner.schema" in graph["runner.experiment"]  # a relative import, resolved
    assert "nhstab.store" in graph["runner.sweep"]
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": set()}) == [["a", "b"]]

    # a planted breach of each kind is seen (the project itself may have none left)
    pkg = ROOT / "tests" / "data" / "layout_rules" / "pkg"
    planted = {"pkg": pkg / "__init__.py", "pkg.a": pkg / "a.py", "pkg.b": pkg / "b.py"}
    mp = pytest.MonkeyPatch()
    mp.setattr(sys.modules[__name__], "MODULES", planted)
    mp.setattr(sys.modules[__name__], "PACKAGES", ("pkg",))
    try:
        seen, planted_graph = _scan()
    finally:
        mp.undo()
    assert "private-name pkg.b -> pkg.a._helper" in seen, seen
    assert "private-attr pkg.b -> pkg.a._method" in seen, seen
    assert _cycles(planted_graph) == [["pkg.a", "pkg.b"]], planted_graph
