"""The import graph of robq_sim has no cycle at all, function-level (lazy) imports included,
as read by grimp, a tool independent of tests/test_imports.py's ``ast`` reader.

grimp builds the graph of every import statement in a package (module level or inside a
function; ``if TYPE_CHECKING:`` imports left out: they never run). A cycle is a strongly
connected component of more than one module. The checker is shown to find a planted
lazy cycle in a temporary package, and not to flag the same package without it.
"""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import grimp
import pytest


def cycles(package: str) -> list[list[str]]:
    """The import cycles of ``package``: its strongly connected components of two or more
    modules, each sorted, in sorted order (Tarjan's algorithm, iterative)."""
    graph = grimp.build_graph(package, include_external_packages=False,
                              exclude_type_checking_imports=True)
    adj = {m: sorted(graph.find_modules_directly_imported_by(m)) for m in sorted(graph.modules)}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for root in adj:
        if root in index:
            continue
        work = [(root, 0)]
        while work:
            v, i = work.pop()
            if i == 0:
                index[v] = low[v] = len(index)
                stack.append(v)
                on_stack.add(v)
            succ = adj[v]
            if i < len(succ):
                work.append((v, i + 1))
                w = succ[i]
                if w not in index:
                    work.append((w, 0))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    found.append(sorted(comp))
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[v])
    return sorted(found)


def test_robq_sim_has_no_import_cycle() -> None:
    assert cycles("robq_sim") == []


def _plant(root: Path, name: str, lazy_back: bool) -> None:
    pkg = root / name
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text(f"from {name} import b\n")
    back = f"def f():\n    from {name} import a\n    return a\n" if lazy_back else "X = 1\n"
    (pkg / "b.py").write_text(textwrap.dedent(back))
    (pkg / "c.py").write_text(textwrap.dedent(f"""\
        from typing import TYPE_CHECKING
        if TYPE_CHECKING:
            from {name} import a
        """))


@pytest.mark.parametrize("lazy_back", [True, False])
def test_checker_finds_a_planted_lazy_cycle(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                            lazy_back: bool) -> None:
    name = f"robq_cycle_probe_{int(lazy_back)}"
    _plant(tmp_path, name, lazy_back)
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        found = cycles(name)
    finally:
        for mod in [m for m in sys.modules if m.startswith(name)]:
            del sys.modules[mod]
    # a -> b at module level, b -> a inside a function: a cycle; c's TYPE_CHECKING import
    # never runs and makes none.
    assert found == ([[f"{name}.a", f"{name}.b"]] if lazy_back else [])
