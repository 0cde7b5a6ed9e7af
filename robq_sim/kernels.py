"""The compiled (numba) kernel modules, imported on first use with a notice if that is slow.

The kernels are ``@njit(cache=True)`` with explicit signatures: importing their module
compiles them the first time after an install or a change of the code (about a minute of
CPU for all of them) and writes the machine code beside the module (or under
``NUMBA_CACHE_DIR``); later processes load it in well under a second. So that a first
run does not look hung, an import still going after :data:`NOTICE_AFTER_S` prints one line
on stderr, shown where a progress bar would be (a terminal, not ``--quiet``).
"""

from __future__ import annotations

import importlib
import sys
import threading
from types import ModuleType

from robq_sim.progress import progress_enabled

__all__ = ["NOTICE_AFTER_S", "load_kernels"]

#: Seconds an import of a kernel module may take before the notice is shown (loading
#: from the cache takes 0.3-0.7 s on this project's 2-core machine).
NOTICE_AFTER_S = 3.0

_lock = threading.Lock()


def _notice(name: str) -> None:
    print(f"robq-sim: compiling the numba kernels of {name} (once after an install or a "
          f"change of the code; cached for later runs) ...", file=sys.stderr, flush=True)


def load_kernels(name: str) -> ModuleType:
    """The kernel module ``name`` (e.g. ``"robq_sim.control._fast_kernels"``), imported."""
    mod = sys.modules.get(name)
    if mod is not None:
        return mod
    with _lock:  # one import (and one compile) at a time in a process
        mod = sys.modules.get(name)
        if mod is not None:
            return mod
        timer = None
        if progress_enabled():
            timer = threading.Timer(NOTICE_AFTER_S, _notice, args=(name.rsplit(".", 1)[-1],))
            timer.daemon = True
            timer.start()
        try:
            return importlib.import_module(name)
        finally:
            if timer is not None:
                timer.cancel()
