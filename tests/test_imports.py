"""The import graph of robq_sim, read from the source with ``ast``: no import circle at
module level, and no module reaching a private name or module of another package, by an
import statement or by a string (``importlib.import_module``, ``__import__``,
``load_kernels`` with a literal).

Edges. ``import a.b`` and ``from a import b`` (b a module) point at the module a.b;
``from a import name`` points at a (the module or the package ``__init__`` that holds the
name). Relative imports are resolved against the importing module. An import inside a
function (or a class body's method) is function-level: it runs on first use, so it is
listed apart and not part of the circle check; an import under ``if TYPE_CHECKING:``
never runs and is left out of the circle check too. The privacy rule holds for every
import, wherever it sits.

Private. A name ``_x`` (not a dunder), or a module path with a segment ``_x``. The owner
of a module's names is the package the module sits in (a package's ``__init__`` owns
its own names); a private name may be imported only from a module of the same package.

A circle through a function-level import may stay inside one package (a deliberate lazy
import); between packages it may not.

The checker is shown to fail on a planted circle, a planted private import and a planted
string import (a temporary package), and to pass on a clean one.
"""

from __future__ import annotations

import ast
import textwrap
from pathlib import Path
from typing import NamedTuple

from graphs import cycles as graph_cycles

import robq_sim

#: Calls whose first argument, a string literal, names a module that gets imported.
STRING_IMPORTERS = frozenset({"import_module", "__import__", "load_kernels"})


class Edge(NamedTuple):
    """One import: ``source`` imports ``target`` (a module), taking ``name`` from it (None:
    the module itself), at ``line``; ``where`` is "module", "function" or "typing"; ``by``
    is "statement" or "string"."""

    source: str
    target: str
    name: str | None
    line: int
    where: str
    by: str


def module_names(root: Path, package: str) -> dict[str, Path]:
    """Every module of the package at ``root``: dotted name -> file."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).with_suffix("")
        parts = [package, *rel.parts]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _is_private(segment: str) -> bool:
    return segment.startswith("_") and not (segment.startswith("__") and segment.endswith("__"))


def _package_of(module: str, modules: dict[str, Path]) -> str:
    """The package that owns ``module``'s names: itself for a package, else its parent."""
    if modules[module].name == "__init__.py":
        return module
    return module.rsplit(".", 1)[0]


def _resolve(dotted: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of ``dotted`` that is a module of the package, or None."""
    parts = dotted.split(".")
    for k in range(len(parts), 0, -1):
        cand = ".".join(parts[:k])
        if cand in modules:
            return cand
    return None


class _Visitor(ast.NodeVisitor):
    def __init__(self, source: str, modules: dict[str, Path]) -> None:
        self.source = source
        self.modules = modules
        self.is_package = modules[source].name == "__init__.py"
        self.depth = 0
        self.typing = 0
        self.edges: list[Edge] = []

    def _where(self) -> str:
        if self.typing:
            return "typing"
        return "function" if self.depth else "module"

    def _add(self, target: str, name: str | None, line: int, by: str) -> None:
        self.edges.append(Edge(self.source, target, name, line, self._where(), by))

    def _scope(self, node: ast.AST) -> None:
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _scope

    def visit_If(self, node: ast.If) -> None:
        test = node.test
        name = test.id if isinstance(test, ast.Name) else test.attr if isinstance(test, ast.Attribute) else ""
        if name == "TYPE_CHECKING":
            self.typing += 1
            for child in node.body:
                self.visit(child)
            self.typing -= 1
            for child in node.orelse:
                self.visit(child)
        else:
            self.generic_visit(node)

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            target = _resolve(alias.name, self.modules)
            if target is not None:
                self._add(target, None, node.lineno, "statement")

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        if node.level:
            base = self.source if self.is_package else self.source.rsplit(".", 1)[0]
            for _ in range(node.level - 1):
                base = base.rsplit(".", 1)[0]
            mod = f"{base}.{node.module}" if node.module else base
        else:
            mod = node.module or ""
        if _resolve(mod, self.modules) != mod:
            return  # outside the package
        for alias in node.names:
            sub = f"{mod}.{alias.name}"
            if sub in self.modules:
                self._add(sub, None, node.lineno, "statement")
            else:
                self._add(mod, alias.name, node.lineno, "statement")

    def visit_Call(self, node: ast.Call) -> None:
        func = node.func
        fname = func.id if isinstance(func, ast.Name) else func.attr if isinstance(func, ast.Attribute) else ""
        if (fname in STRING_IMPORTERS and node.args and isinstance(node.args[0], ast.Constant)
                and isinstance(node.args[0].value, str)):
            dotted = node.args[0].value
            if dotted.split(".")[0] == self.source.split(".")[0]:
                # a literal naming no module of the package is kept as is and reported
                self._add(dotted, None, node.lineno, "string")
        self.generic_visit(node)


def import_edges(root: Path, package: str) -> tuple[dict[str, Path], list[Edge]]:
    """The modules of the package at ``root`` and every import among them."""
    modules = module_names(root, package)
    edges: list[Edge] = []
    for name, path in modules.items():
        visitor = _Visitor(name, modules)
        visitor.visit(ast.parse(path.read_text(encoding="utf-8"), filename=str(path)))
        edges += visitor.edges
    return modules, edges


def cycles(edges: list[Edge], where: tuple[str, ...] = ("module",)) -> list[list[str]]:
    """The import circles (strongly connected components of more than one module) over the
    edges of kind ``where``, each sorted (Tarjan)."""
    graph: dict[str, set[str]] = {}
    for e in edges:
        if e.where in where and e.source != e.target:  # a package naming its own names: no edge
            graph.setdefault(e.source, set()).add(e.target)
            graph.setdefault(e.target, set())
    return graph_cycles(graph)


def private_reaches(modules: dict[str, Path], edges: list[Edge]) -> list[str]:
    """Each import of a private module or name from outside the package that owns it, and
    each string import naming no module, one line each."""
    out = []
    for e in edges:
        if e.target not in modules:
            out.append(f"{e.source}:{e.line} imports {e.target!r} by string: no such module")
            continue
        mine = _package_of(e.source, modules)
        owner = e.target if modules[e.target].name == "__init__.py" else e.target.rsplit(".", 1)[0]
        private_module = any(_is_private(s) for s in e.target.split("."))
        if private_module and mine != owner:
            out.append(f"{e.source}:{e.line} imports the private module {e.target} ({e.by})")
        if e.name is not None and _is_private(e.name) and mine != _package_of(e.target, modules):
            out.append(f"{e.source}:{e.line} imports the private name {e.name} from {e.target}")
    return out


ROOT = Path(robq_sim.__file__).parent


def test_robq_sim_has_no_import_circle_at_module_level():
    _, edges = import_edges(ROOT, "robq_sim")
    assert len(edges) > 100  # the walk saw the package's imports
    assert cycles(edges) == []


def rooms_crossed(found: list[list[str]], modules: dict[str, Path]) -> list[list[str]]:
    """The circles of ``found`` whose modules lie in more than one package."""
    return [c for c in found if len({_package_of(m, modules) for m in c}) > 1]


def test_no_lazy_import_circle_crosses_a_package():
    # a function-level import runs on first use, so a circle through one cannot fail at
    # import time; between two packages it still ties two rooms together
    modules, edges = import_edges(ROOT, "robq_sim")
    assert rooms_crossed(cycles(edges, where=("module", "function")), modules) == []


def test_no_module_reaches_a_private_name_of_another_package():
    modules, edges = import_edges(ROOT, "robq_sim")
    assert any(e.by == "string" for e in edges)  # the string imports are seen
    assert private_reaches(modules, edges) == []


def _plant(tmp_path: Path, files: dict[str, str]) -> Path:
    root = tmp_path / "pkg"
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text), encoding="utf-8")
    return root


_CLEAN = {
    "__init__.py": "",
    "a.py": "from pkg import b\nfrom pkg.sub.c import thing\n",
    "b.py": "import math\n\ndef later():\n    from pkg import a\n    return a\n",
    "sub/__init__.py": "from pkg.sub.c import thing\n",
    "sub/c.py": "from pkg.sub._hidden import _x\nfrom typing import TYPE_CHECKING\n"
                "if TYPE_CHECKING:\n    from pkg.a import b\nthing = _x\n",
    "sub/_hidden.py": "_x = 1\n",
    "sub/d.py": "import importlib\nK = importlib.import_module('pkg.sub._hidden')\n",
}


def test_the_checker_passes_a_clean_package(tmp_path):
    # a function-level import back (b -> a), a TYPE_CHECKING import back (c -> a) and a
    # package's own private module (by import and by string) are all allowed
    modules, edges = import_edges(_plant(tmp_path, _CLEAN), "pkg")
    assert cycles(edges) == []
    assert private_reaches(modules, edges) == []
    assert cycles(edges, where=("module", "function")) == [["pkg.a", "pkg.b"]]
    assert cycles(edges, where=("module", "typing")) == [["pkg.a", "pkg.sub.c"]]


def test_the_checker_finds_a_planted_circle(tmp_path):
    files = dict(_CLEAN, **{"b.py": "from pkg.sub import c\n",
                            "sub/c.py": "import pkg.a as a_mod\nthing = 1\n"})
    _, edges = import_edges(_plant(tmp_path, files), "pkg")
    assert cycles(edges) == [["pkg.a", "pkg.b", "pkg.sub.c"]]


def test_the_checker_finds_a_lazy_circle_between_packages(tmp_path):
    files = dict(_CLEAN, **{"sub/c.py": "thing = 1\ndef later():\n    from pkg import a\n"})
    modules, edges = import_edges(_plant(tmp_path, files), "pkg")
    assert cycles(edges) == []
    found = cycles(edges, where=("module", "function"))
    # b -> a (function-level) and a -> b join the circle a -> c -> a into one component
    assert rooms_crossed(found, modules) == [["pkg.a", "pkg.b", "pkg.sub.c"]]
    clean_modules, clean_edges = import_edges(_plant(tmp_path / "clean", _CLEAN), "pkg")
    assert rooms_crossed(cycles(clean_edges, where=("module", "function")), clean_modules) == []


def test_the_checker_finds_a_relative_self_circle(tmp_path):
    files = dict(_CLEAN, **{"b.py": "from . import a\n"})
    _, edges = import_edges(_plant(tmp_path, files), "pkg")
    assert cycles(edges) == [["pkg.a", "pkg.b"]]


def test_the_checker_finds_planted_private_imports(tmp_path):
    files = dict(_CLEAN, **{
        "b.py": "from pkg.sub.c import _private_name\n",
        "e.py": "from pkg.sub import _hidden\n",
        "f.py": "def g():\n    import pkg.sub._hidden\n",
        "g.py": "from importlib import import_module\nM = import_module('pkg.sub._hidden')\n",
        "h.py": "def k(load_kernels):\n    return load_kernels('pkg.sub._gone')\n",
    })
    modules, edges = import_edges(_plant(tmp_path, files), "pkg")
    found = private_reaches(modules, edges)
    assert found == [
        "pkg.b:1 imports the private name _private_name from pkg.sub.c",
        "pkg.e:1 imports the private module pkg.sub._hidden (statement)",
        "pkg.f:2 imports the private module pkg.sub._hidden (statement)",
        "pkg.g:2 imports the private module pkg.sub._hidden (string)",
        "pkg.h:2 imports 'pkg.sub._gone' by string: no such module",
    ]
