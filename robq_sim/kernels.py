"""The compiled (numba) kernel modules, imported on first use with a notice if that is slow.

The kernels are ``@njit(cache=True)``, the entry points with an explicit signature: the
first process after an install or a change of the code compiles them (about a minute of
CPU for all of them) and writes the machine code beside the module (or under
``NUMBA_CACHE_DIR``); later processes load it in well under a second. The kernel modules
take :func:`njit` from here, not from numba: an entry point with a signature is compiled
(or loaded from the cache) on its first call, not at import, so a process loads the
machine code of the kernels it calls and no other (a ``paper-example2`` run: two of the
six declared; the background compile, :mod:`robq_sim.warmup`, declares them all), and it
loads cached machine code without numba's registry refresh (which would import and
install every implementation numba has, ~0.25 s and ~27 MiB a process). So that
a first run does not look hung, an import still going after :data:`NOTICE_AFTER_S` prints
one line on stderr, on its own line (a progress bar being drawn is cleared first), wherever
progress is shown: a terminal, or the command line's progress lines off one; never under
``--quiet``.

Which path runs, the compiled kernels or the numpy path they are tested against, is
decided once per process by :func:`kernel_path` from ``ROBQ_KERNELS`` (:data:`ENV`):
``compiled``, ``numpy``, or ``auto`` (the default): compiled when a background compile
(``python -m robq_sim.warmup``) has left its marker for these sources in the cache;
otherwise the process takes the numpy path, says so on stderr, and starts that compile
detached, so a first run after an install does not wait for it. The two paths agree to
the last bits of the rounding, not bit for bit: a run's summary records ``kernels``, and
the same seed with the same ``ROBQ_KERNELS`` reproduces its table bit for bit.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib
import importlib.util
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

from robq_sim.errors import ConfigError
from robq_sim.progress import notice, progress_enabled, progress_lines

__all__ = [
    "ENV",
    "KERNEL_MODULES",
    "KERNEL_SOURCES",
    "NOTICE_AFTER_S",
    "declare_all",
    "first_call_notice",
    "kernel_path",
    "kernels_compiled",
    "load_kernels",
    "marker_path",
    "njit",
    "set_kernel_path",
]

#: The environment variable that picks the path: "auto", "compiled" or "numpy".
ENV = "ROBQ_KERNELS"
#: The kernel modules a run's solver and filter use, and the arm plants' (the background
#: compile imports them; their sources make the marker's key).
KERNEL_MODULES = ("robq_sim.control._fast_kernels", "robq_sim.sets.filter_kernels",
                  "robq_sim.plants._arm_kernel", "robq_sim.plants._servo_kernel",
                  "robq_sim.plants._ik_kernel", "robq_sim.lane_kernel")
#: The modules whose values the kernels' machine code holds without defining a kernel
#: (constants, intrinsics, the slots of a kernel's output): with KERNEL_MODULES they make
#: the marker's key, so that a change to one of them recompiles the kernels.
KERNEL_SOURCES = (*KERNEL_MODULES, "robq_sim.plants._mjc", "robq_sim.sets.kernel_layout",
                  "robq_sim.linalg", "robq_sim.cblas")
#: A lock of a background compile older than this (s) is taken as left by a dead one.
STALE_LOCK_S = 900.0

_path: str | None = None


def njit(signature: Any = None, *, cache: bool = False) -> Any:
    """``numba.njit``, with an explicit signature compiled on the first call, not at once.

    ``@njit(sig, cache=True)`` declares the one signature the kernel takes: on its first
    call (from Python, or when a kernel that calls it is compiled) that signature is
    compiled, or its machine code loaded from numba's cache, and compiling is then switched
    off, so that an argument of another type is a TypeError as with ``numba.njit(sig)``,
    never a new compilation. Without a signature it compiles per argument types as
    ``numba.njit(cache=...)`` does. Either way the dispatcher is built as ``numba.njit``
    builds it (nopython, the default bounds check, no locals): the same cache entries, the
    same machine code, loaded from the cache without numba's registry refresh
    (:func:`_cache_loading_class`).

    Parameters
    ----------
    signature : str, numba signature, or callable, optional
        The signature, or the function (``@njit`` without arguments).
    cache : bool, optional
        Cache the machine code on disk (numba's ``cache``).

    Returns
    -------
    callable
        The decorator, or the dispatcher when given the function.
    """
    import numba
    from numba.core import sigutils

    if getattr(numba.config, "DISABLE_JIT", False):
        return numba.njit(cache=cache) if signature is None else numba.njit(signature, cache=cache)
    if signature is not None and not sigutils.is_signature(signature):  # @njit on the function
        return njit(cache=cache)(signature)
    cls = _on_first_call_class() if signature is not None else _cache_loading_class()

    def wrap(func: Any) -> Any:
        disp = cls(py_func=func, locals={}, targetoptions={"nopython": True, "boundscheck": None})
        if cache:
            disp.enable_caching()
        if signature is not None:
            disp._declared = (signature,)
        return disp

    return wrap


def declare_all(module: ModuleType) -> list[str]:
    """Compile (or load from the cache) every declared signature of ``module``'s kernels
    now, as their first calls would (what a background compile does for later runs).

    Parameters
    ----------
    module : module
        A kernel module.

    Returns
    -------
    list of str
        The names of its kernels declared with a signature.
    """
    cls = _on_first_call_class()
    names = sorted(n for n, v in vars(module).items() if isinstance(v, cls))
    for n in names:
        getattr(module, n)._declare()
    return names


def _kernel_named(module: str, name: str) -> Any:
    """The kernel ``name`` of ``module`` (how a declared kernel is unpickled)."""
    return getattr(importlib.import_module(module), name)


@functools.cache
def _cache_loading_class() -> type:
    """numba's CPU dispatcher, loading machine code from numba's cache without first
    loading numba's typing and lowering registries.

    numba's own cache load refreshes the target context before it reads the cache: it
    imports and installs every implementation numba has (its numpy, linalg, random, typed
    containers, which import scipy.linalg), ~0.25 s of CPU and ~25 MiB, none of which
    cached machine code needs. Here a cached signature is loaded from the same cache entry
    with the runtime numba's compiled code calls (NRT) initialised, and registered as numba
    registers it; on a miss, numba's own compile runs (its refresh included), so what is
    compiled, and what is cached, is numba's.
    """
    from numba.core.compiler_lock import global_compiler_lock
    from numba.core.registry import CPUDispatcher
    from numba.core.runtime import nrt
    from numba.core.sigutils import normalize_signature

    class CacheLoadingDispatcher(CPUDispatcher):  # type: ignore[misc,valid-type]
        def compile(self, sig: Any) -> Any:
            entry = self._load_cached(sig)
            return entry if entry is not None else super().compile(sig)

        def _load_cached(self, sig: Any) -> Any:
            """The entry point of ``sig`` loaded from the cache, or None (not cached)."""
            disp: Any = self  # numba's attributes, untyped
            cache = disp._cache
            load = getattr(cache, "_load_overload", None)
            guard = getattr(cache, "_guard_against_spurious_io_errors", None)
            if load is None or guard is None or not disp._can_compile:
                return None  # no cache, or a numba without these internals: numba's own path
            with global_compiler_lock:
                args, _ = normalize_signature(sig)
                existing = disp.overloads.get(tuple(args))
                if existing is not None:
                    return existing.entry_point
                nrt.rtsys.initialize(disp.targetctx)
                cres = None
                with guard():
                    cres = load(sig, disp.targetctx)
                if cres is None:
                    return None
                disp._cache_hits[sig] += 1
                if not cres.objectmode:
                    disp.targetctx.insert_user_function(cres.entry_point, cres.fndesc,
                                                        [cres.library])
                disp.add_overload(cres)
                return cres.entry_point

        def __reduce__(self) -> tuple[Any, ...]:
            # by reference: a kernel is a name of its module
            return (_kernel_named, (self.py_func.__module__, self.py_func.__qualname__))

    return CacheLoadingDispatcher


@functools.cache
def _on_first_call_class() -> type:
    """numba's CPU dispatcher, compiling its declared signatures on the first use (loading
    them from the cache as :func:`_cache_loading_class` does)."""
    from numba.core import typeinfer

    class OnFirstCallDispatcher(_cache_loading_class()):  # type: ignore[misc]
        _declared: tuple[Any, ...] = ()
        _ready = False
        _declaring = False
        #: one for all (re-entrant: compiling a kernel may need a callee's signature)
        _ready_lock = threading.RLock()

        def _declare(self) -> None:
            if self._ready:
                return
            with self._ready_lock:  # another thread waits here; this one may re-enter
                if self._ready or self._declaring:
                    return
                self._declaring = True
                try:
                    with _notice_if_slow(f"{self.py_func.__module__.rsplit('.', 1)[-1]}."
                                         f"{self.py_func.__name__}"), \
                            typeinfer.register_dispatcher(self):
                        for sig in self._declared:
                            self.compile(sig)
                    self.disable_compile()
                    self._ready = True
                finally:
                    self._declaring = False

        def _compile_for_args(self, *args: Any, **kws: Any) -> Any:
            # numba calls what this returns with the arguments: once declared, the
            # dispatcher itself (which takes them or raises TypeError)
            if not self._ready:
                self._declare()
                return self
            return super()._compile_for_args(*args, **kws)

        def get_call_template(self, args: Any, kws: Any) -> Any:
            self._declare()
            return super().get_call_template(args, kws)

        @property
        def signatures(self) -> list[Any]:
            self._declare()
            return list(super().signatures)

        @property
        def nopython_signatures(self) -> list[Any]:
            self._declare()
            return list(super().nopython_signatures)

    return OnFirstCallDispatcher


def _cache_dir() -> Path:
    """Where numba writes the machine code of these modules, and the marker beside it."""
    env = os.environ.get("NUMBA_CACHE_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parent / "__pycache__"


def _key() -> str:
    """The sources' identity as numba's cache checks it (path, mtime, size of the file of
    each module of :data:`KERNEL_SOURCES`), with numba's and Python's versions."""
    from importlib import metadata

    h = hashlib.sha256()
    try:
        h.update(metadata.version("numba").encode())
    except metadata.PackageNotFoundError:
        h.update(b"no numba")
    h.update(sys.version.encode() + sys.executable.encode())
    for name in KERNEL_SOURCES:
        spec = importlib.util.find_spec(name)
        origin = spec.origin if spec is not None else None
        if origin is None:
            h.update(name.encode())
            continue
        st = os.stat(origin)
        h.update(f"{origin}|{st.st_mtime_ns}|{st.st_size}".encode())
    return h.hexdigest()[:16]


def marker_path() -> Path:
    """The marker a finished background compile leaves for these sources (in the cache).

    Returns
    -------
    pathlib.Path
        Its path (it may not exist).
    """
    return _cache_dir() / f"robq-kernels-{_key()}.ok"


def kernels_compiled() -> bool:
    """True when the kernels' machine code is known to be cached (or already loaded).

    Returns
    -------
    bool
        Whether importing the kernel modules loads them rather than compiling them.
    """
    if all(name in sys.modules for name in KERNEL_MODULES):
        return True
    try:
        return marker_path().exists()
    except OSError:
        return False


def _start_compile() -> bool:
    """Start ``python -m robq_sim.warmup`` detached, unless one is running (its lock is
    younger than :data:`STALE_LOCK_S`); False when it cannot be started."""
    lock = marker_path().with_suffix(".lock")
    try:
        lock.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            if time.time() - lock.stat().st_mtime < STALE_LOCK_S:
                return True  # another process is compiling them
            lock.unlink(missing_ok=True)
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        os.close(fd)
        subprocess.Popen([sys.executable, "-m", "robq_sim.warmup", str(lock)],
                         stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, start_new_session=True, close_fds=True)
    except OSError:
        return False
    return True


def kernel_path() -> str:
    """The path this process runs: "compiled" or "numpy" (decided on the first call).

    Returns
    -------
    str
        "compiled" or "numpy".

    Raises
    ------
    ConfigError
        When ``ROBQ_KERNELS`` is not auto, compiled or numpy.
    """
    global _path
    if _path is None:
        want = os.environ.get(ENV, "auto").strip().lower() or "auto"
        if want not in ("auto", "compiled", "numpy"):
            raise ConfigError(f"{ENV}: expected auto, compiled or numpy, found {want!r}")
        if want == "auto":
            if kernels_compiled():
                want = "compiled"
            elif _start_compile():
                print("robq-sim: the numba kernels are not compiled yet: this process runs the "
                      f"numpy path ({ENV}=numpy reproduces it; summary.json says which ran) "
                      "while they compile in the background for later runs",
                      file=sys.stderr, flush=True)
                want = "numpy"
            else:
                want = "compiled"
        _path = want
    return _path


def set_kernel_path(path: str | None) -> None:
    """Fix the path of this process ("compiled", "numpy"; None: decide again).

    Parameters
    ----------
    path : str or None
        The path.

    Raises
    ------
    ConfigError
        For another value.
    """
    global _path
    if path not in (None, "compiled", "numpy"):
        raise ConfigError(f"path: expected 'compiled', 'numpy' or None, found {path!r}")
    _path = path

#: Seconds an import of a kernel module may take before the notice is shown (loading
#: from the cache takes 0.3-0.7 s on this project's 2-core machine).
NOTICE_AFTER_S = 3.0

_lock = threading.Lock()
#: What starts the notice's timer: ``_timer(seconds, function, args)`` with ``start()`` and
#: ``cancel()`` (threading.Timer; a fake one in tests).
_timer = threading.Timer


def _notice(name: str) -> None:
    notice(f"robq-sim: compiling the numba kernels of {name} (once after an install or a "
           f"change of the code; cached for later runs) ...")


def load_kernels(name: str) -> ModuleType:
    """The kernel module ``name`` (e.g. ``"robq_sim.control._fast_kernels"``), imported."""
    mod = sys.modules.get(name)
    if mod is not None:
        return mod
    with _lock:  # one import (and one compile) at a time in a process
        mod = sys.modules.get(name)
        if mod is not None:
            return mod
        with _notice_if_slow(name.rsplit(".", 1)[-1]):
            return importlib.import_module(name)


_first_calls: set[str] = set()


@contextlib.contextmanager
def first_call_notice(what: str) -> Iterator[None]:
    """The compiling notice (:data:`NOTICE_AFTER_S`) around the first block of ``what`` in
    this process, where a kernel numba compiles on its first call is called first (on a cold
    cache it compiles there; later processes load it); later blocks run bare.

    Parameters
    ----------
    what : str
        What is compiled, as the notice names it ("the arm plant").

    Yields
    ------
    None
        The block runs inside.
    """
    if what in _first_calls:
        yield
        return
    _first_calls.add(what)
    with _notice_if_slow(what):
        yield


@contextlib.contextmanager
def _notice_if_slow(what: str) -> Iterator[None]:
    """Show :func:`_notice` for ``what`` if the block outlasts :data:`NOTICE_AFTER_S`
    (where progress is shown)."""
    timer = None
    if progress_enabled() or progress_lines():
        timer = _timer(NOTICE_AFTER_S, _notice, args=(what,))
        timer.daemon = True
        timer.start()
    try:
        yield
    finally:
        if timer is not None:
            timer.cancel()

