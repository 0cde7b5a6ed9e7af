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
from graphs import cycles as graph_cycles


def cycles(package: str) -> list[list[str]]:
    """The import cycles of ``package``: its strongly connected components of two or more
    modules, each sorted, in sorted order."""
    graph = grimp.build_graph(package, include_external_packages=False,
                              exclude_type_checking_imports=True)
    return graph_cycles({m: graph.find_modules_directly_imported_by(m) for m in graph.modules})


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
