"""The kernel-module loader: a slow first import (numba compiling) says so on stderr, once,
on a line of its own, wherever progress is shown (a terminal, or the command line's lines
off one); a fast or quiet one prints nothing. The notice's timer is a fake that fires
inside the import when the import is "slow", so nothing here waits."""

from __future__ import annotations

import sys
import types
from collections.abc import Callable
from typing import Any, ClassVar

import pytest

from robq_sim import kernels
from robq_sim.progress import progress_bar, set_progress

NOTICE = "compiling the numba kernels of _fake_kernels_for_test"


class FakeTimer:
    """threading.Timer's face; :func:`fire_pending` runs the started, uncancelled ones."""

    pending: ClassVar[list[FakeTimer]] = []

    def __init__(self, seconds: float, fn: Callable[..., Any], args: tuple[Any, ...] = ()) -> None:
        self.seconds, self.fn, self.args = seconds, fn, args
        self.cancelled = False
        self.daemon = False

    def start(self) -> None:
        FakeTimer.pending.append(self)

    def cancel(self) -> None:
        self.cancelled = True


def fire_pending() -> None:
    for t in FakeTimer.pending:
        if not t.cancelled:
            t.fn(*t.args)
    FakeTimer.pending.clear()


@pytest.fixture
def fake_module(monkeypatch):
    """A fake kernel module; ``slow[0]`` says whether its import outlasts the threshold
    (then the timer fires inside it)."""
    name = "robq_sim._fake_kernels_for_test"
    slow = [True]
    monkeypatch.setattr(kernels, "_timer", FakeTimer)

    def fake_import(mod_name):
        assert mod_name == name
        if slow[0]:
            fire_pending()
        mod = types.ModuleType(name)
        sys.modules[name] = mod
        return mod

    monkeypatch.setattr(kernels.importlib, "import_module", fake_import)
    yield name, slow
    sys.modules.pop(name, None)
    FakeTimer.pending.clear()
    set_progress(None)


def test_slow_import_prints_one_notice(fake_module, capsys):
    name, _ = fake_module
    set_progress(True)
    mod = kernels.load_kernels(name)
    assert kernels.load_kernels(name) is mod  # the second call is the cached module
    err = capsys.readouterr().err
    assert err.count(NOTICE) == 1 and err.endswith("...\n")


def test_fast_import_prints_nothing(fake_module, capsys):
    name, slow = fake_module
    slow[0] = False
    set_progress(True)
    kernels.load_kernels(name)
    assert FakeTimer.pending[0].cancelled  # started, then cancelled when the import returned
    assert capsys.readouterr().err == ""


def test_quiet_import_prints_nothing(fake_module, capsys):
    name, _ = fake_module
    set_progress(False, lines=True)
    kernels.load_kernels(name)
    assert capsys.readouterr().err == ""


def test_notice_off_a_terminal_with_progress_lines(fake_module, capsys):
    name, _ = fake_module
    set_progress(None, lines=True)  # pytest's stderr is not a terminal: the CLI's lines
    kernels.load_kernels(name)
    assert capsys.readouterr().err.count(NOTICE) == 1


def test_notice_is_on_its_own_line_below_a_bar(fake_module, capsys):
    """The first step of a run loads the kernels while the run's bar is drawn."""
    name, _ = fake_module
    with progress_bar(30, "arm/robust", "step", enabled=True, leave=True) as bar:
        bar.update(1)
        set_progress(True)
        kernels.load_kernels(name)
        bar.update(29)
    err = capsys.readouterr().err
    before, after = err.split("robq-sim: " + NOTICE, 1)
    assert "/30 [" in before and before.endswith(("\r", "\n")), repr(before[-60:])
    assert after.startswith(" (once") and "30/30" in after


def test_real_kernel_modules_load():
    for name in ("robq_sim.control._fast_kernels", "robq_sim.sets.filter_kernels"):
        assert kernels.load_kernels(name).__name__ == name


def _declared_kernel() -> Any:
    """A fresh kernel with one declared signature, not cached (a new dispatcher per test)."""

    def twice(x):  # pragma: no cover - compiled
        return 2.0 * x[0]

    return kernels.njit("float64(float64[::1])")(twice)


def test_declared_signature_is_compiled_on_the_first_call_only():
    np = pytest.importorskip("numpy")
    k = _declared_kernel()
    assert len(k.overloads) == 0  # nothing compiled by the decoration
    assert k(np.array([1.5, 0.0])) == 3.0
    assert [str(s) for s in k.overloads] == ["(Array(float64, 1, 'C', False, aligned=True),)"]
    # another type is refused, as with numba.njit(sig): no new compilation
    with pytest.raises(TypeError):
        k(np.array([1, 2]))
    with pytest.raises(TypeError):
        k(np.arange(4.0)[::2])  # not contiguous
    assert len(k.overloads) == 1


def test_eager_numba_njit_compiles_at_decoration():
    """Tamper: numba's own njit(sig) has its overload before any call (what the probe of
    the test above would see if the kernels took njit from numba again)."""
    import numba

    def twice(x):  # pragma: no cover - compiled
        return 2.0 * x[0]

    assert len(numba.njit("float64(float64[::1])")(twice).overloads) == 1


def test_declared_signature_reads_as_declared_before_a_call():
    k = _declared_kernel()
    assert len(k.signatures) == 1 and len(k.nopython_signatures) == 1


def test_declared_kernel_called_from_a_kernel_keeps_its_one_signature():
    """A kernel compiled against a declared one types the call by the declared signature
    (the caller's C-contiguous argument is taken as it is, not compiled for anew)."""
    np = pytest.importorskip("numpy")
    import numba

    inner = _declared_kernel()

    def outer(x):  # pragma: no cover - compiled
        return inner(x) + 1.0

    assert numba.njit(outer)(np.array([2.0])) == 5.0
    assert len(inner.overloads) == 1
    with pytest.raises(TypeError):
        inner(np.array([1, 2]))


def test_njit_without_a_signature_is_numbas():
    """Without a signature it is numba's dispatcher (a subclass that only loads cached code
    differently): it compiles a signature per argument type, as numba.njit does."""
    import numba

    def ident(x):  # pragma: no cover - compiled
        return x

    for disp in (kernels.njit(ident), kernels.njit(cache=False)(ident)):
        assert isinstance(disp, type(numba.njit(ident)))
        assert disp(1) == 1 and disp(2.5) == 2.5 and len(disp.overloads) == 2


_CACHED_SOURCE = """
import numpy as np
from robq_sim.kernels import njit
import numba

@njit("float64(float64[::1])", cache=True)
def declared(x):
    return np.sum(x * x)

@njit(cache=True)
def plain(x):
    return declared(x) + 1.0

@numba.njit(cache=True)
def numbas(x):
    return np.sum(x) + 2.0
"""

#: Modules of numba's implementation registries that only their installation imports (a
#: cached kernel's pickled data may name others, e.g. numba.np.arraymath for np.sum).
REGISTRY_MODULES = ("numba.np.random.generator_methods", "numba.np.polynomial.polynomial_functions")

_CACHED_PROBE = """
import json, sys
REGISTRY_MODULES = {registries!r}
import numpy as np
import cached_kernels_for_test as m
x = np.array([1.0, 2.0])
out = {{"values": [m.{first}(x)]}}
out["registries"] = any(r in sys.modules for r in REGISTRY_MODULES)
out["values"] += [m.declared(x), m.plain(x), m.numbas(x)]
out["hits"] = sum(len(k.stats.cache_hits) for k in (m.declared, m.plain, m.numbas))
out["misses"] = sum(len(k.stats.cache_misses) for k in (m.declared, m.plain, m.numbas))
print(json.dumps(out))
"""


def _cached_probe(tmp_path, first: str) -> dict[str, Any]:
    import json
    import os
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"),
           "PYTHONPATH": os.pathsep.join((str(tmp_path), str(root)))}
    proc = subprocess.run([sys.executable, "-c", _CACHED_PROBE.format(first=first, registries=REGISTRY_MODULES)],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300,
                          check=False)
    assert proc.returncode == 0, proc.stderr
    return dict(json.loads(proc.stdout.strip().splitlines()[-1]))


def test_cached_kernels_load_without_numbas_registries(tmp_path):
    """A process that finds the kernels cached loads their machine code without installing
    numba's implementation registries (the modules only that imports), and computes what
    the process that compiled them computed; numba's own dispatcher, on a cache hit,
    imports them (the probe sees the difference)."""
    (tmp_path / "cached_kernels_for_test.py").write_text(_CACHED_SOURCE)
    cold = _cached_probe(tmp_path, "plain")
    assert cold["misses"] == 3 and cold["hits"] == 0 and cold["registries"]
    warm = _cached_probe(tmp_path, "plain")
    assert warm["hits"] == 3 and warm["misses"] == 0
    assert warm["values"] == cold["values"] == [6.0, 5.0, 6.0, 5.0]
    assert not warm["registries"]  # plain and declared loaded; numbas not yet called
    tamper = _cached_probe(tmp_path, "numbas")
    assert tamper["hits"] == 3 and tamper["registries"]


def test_declare_all_compiles_every_declared_kernel(monkeypatch, tmp_path):
    """declare_all, and so the background compile (warmup.compile_kernels), compiles each
    kernel declared with a signature, which a run would compile only on its first call
    (tamper: without it the module's kernels have no overload)."""
    import robq_sim.warmup as warmup

    mod = types.ModuleType("robq_sim._declared_for_test")
    mod.a, mod.b = _declared_kernel(), _declared_kernel()
    mod.plain = len
    assert len(mod.a.overloads) == 0 and len(mod.b.overloads) == 0
    assert kernels.declare_all(mod) == ["a", "b"]
    assert len(mod.a.overloads) == 1 and len(mod.b.overloads) == 1

    fresh = types.ModuleType("robq_sim._declared_for_test")
    fresh.k = _declared_kernel()
    monkeypatch.setitem(sys.modules, fresh.__name__, fresh)
    monkeypatch.setattr(warmup, "KERNEL_MODULES", (fresh.__name__,))
    monkeypatch.setattr(warmup, "marker_path", lambda: tmp_path / "marker.ok")
    import robq_sim.runner

    monkeypatch.setattr(robq_sim.runner, "run", lambda *a, **k: None)  # no real run here
    assert warmup.compile_kernels() == tmp_path / "marker.ok"
    assert len(fresh.k.overloads) == 1


def test_a_declared_kernel_pickles_by_its_name():
    import pickle

    from robq_sim.sets import filter_kernels

    assert pickle.loads(pickle.dumps(filter_kernels.step2)) is filter_kernels.step2


def test_first_calls_from_several_threads_compile_the_declared_signature_once():
    import threading

    np = pytest.importorskip("numpy")
    k = _declared_kernel()
    out: list[float] = []
    threads = [threading.Thread(target=lambda: out.append(k(np.array([4.0])))) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert out == [8.0] * 4 and len(k.overloads) == 1


class FiringTimer(FakeTimer):
    """A timer whose block is "slow": it fires as it starts (unless the block is done)."""

    def start(self) -> None:
        self.fn(*self.args)


def test_a_slow_first_call_of_a_declared_kernel_prints_the_notice(monkeypatch, capsys):
    """The declared signature compiles on the first call, not in the import: that call
    says so where the import would have (a cold cache with ROBQ_KERNELS=compiled)."""
    np = pytest.importorskip("numpy")
    monkeypatch.setattr(kernels, "_timer", FiringTimer)
    k = _declared_kernel()
    try:
        set_progress(True)
        assert k(np.array([1.0])) == 2.0
        k(np.array([1.0]))
        err = capsys.readouterr().err
        assert err.count("compiling the numba kernels of test_kernels.twice") == 1
        set_progress(False)  # --quiet: nothing
        _declared_kernel()(np.array([1.0]))
        assert capsys.readouterr().err == ""
    finally:
        set_progress(None)


_CALLEE_SOURCE = """
from robq_sim.kernels import njit

@njit(cache=True)
def callee(x):
    return x + {add}
"""

_CALLER_SOURCE = """
from robq_sim.kernels import njit
from callee_for_test import callee

@njit(cache=True)
def caller(x):
    return 2.0 * callee(x)
"""

_CALLER_PROBE = """
import json, sys
import robq_sim.warmup as warmup
flush = sys.argv[1:2] == ["flush"]
if flush:
    warmup.KERNEL_MODULES = ("caller_for_test", "callee_for_test")
    warmup.marker_path = lambda: __import__("pathlib").Path(sys.argv[2]) / "robq-kernels-new.ok"
    print(json.dumps({"flushed": warmup.flush_stale_caches()}))
else:
    import caller_for_test as m
    print(json.dumps({"value": m.caller(1.0)}))
"""


def _caller_probe(tmp_path, *args: str) -> dict[str, Any]:
    import json
    import os
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"),
           "PYTHONPATH": os.pathsep.join((str(tmp_path), str(root)))}
    proc = subprocess.run([sys.executable, "-c", _CALLER_PROBE, *args], capture_output=True,
                          text=True, env=env, cwd=tmp_path, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    return dict(json.loads(proc.stdout.strip().splitlines()[-1]))


def test_a_change_to_a_callees_module_alone_recompiles_its_callers(tmp_path):
    """numba's cache checks a kernel's own file only: after a change to the module of a
    kernel it calls, its old machine code is loaded (the probe sees the old value). The
    background compile's flush (the marker of these sources missing, an earlier one there)
    empties every kernel's cache, so the next process computes from the new source; with
    the current marker there, or none at all, it flushes nothing."""
    import os
    import time

    (tmp_path / "caller_for_test.py").write_text(_CALLER_SOURCE)
    (tmp_path / "callee_for_test.py").write_text(_CALLEE_SOURCE.format(add="1.0"))
    assert _caller_probe(tmp_path)["value"] == 4.0  # 2 (1 + 1)
    markers = tmp_path / "markers"
    markers.mkdir()
    assert _caller_probe(tmp_path, "flush", str(markers))["flushed"] == 0  # no marker at all
    callee = tmp_path / "callee_for_test.py"
    callee.write_text(_CALLEE_SOURCE.format(add="2.0"))
    later = time.time() + 5
    os.utime(callee, (later, later))  # a later mtime, whatever the file system's resolution
    assert _caller_probe(tmp_path)["value"] == 4.0  # the stale machine code numba keeps
    (markers / "robq-kernels-old.ok").write_text("")
    assert _caller_probe(tmp_path, "flush", str(markers))["flushed"] == 2
    assert _caller_probe(tmp_path)["value"] == 6.0  # 2 (1 + 2): compiled from the new source
    (markers / "robq-kernels-new.ok").write_text("")
    assert _caller_probe(tmp_path, "flush", str(markers))["flushed"] == 0  # up to date
