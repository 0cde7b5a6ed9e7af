"""Compile the numba kernels ahead of time: ``python -m robq_sim.warmup``.

A run on a cold cache takes the numpy path and starts this module detached
(:func:`robq_sim.kernels.kernel_path`); run it yourself after an install to have the
compiled path from the first run on. It imports every kernel module and compiles every
kernel declared with a signature (which a run compiles only on its first call), runs two
steps of ``paper-example2``, ``arm`` and ``arm-servo`` on the compiled path (so the kernels
numba compiles on their first call, the arm plants' among them, are cached too), and leaves
the marker that :func:`robq_sim.kernels.kernels_compiled` reads. When the sources changed
since the last compile it first empties numba's cache of every kernel
(:func:`flush_stale_caches`).
"""

from __future__ import annotations

import importlib
import sys
import time
from pathlib import Path

from robq_sim.kernels import KERNEL_MODULES, declare_all, marker_path, set_kernel_path

__all__ = ["compile_kernels", "flush_stale_caches"]


def flush_stale_caches() -> int:
    """Empty numba's cache of every kernel of :data:`KERNEL_MODULES` when the sources
    changed since the last compile (the marker of these sources is missing and one of
    earlier sources is there).

    numba keys a kernel's cache entry by its own file only: a kernel that calls a kernel of
    another module (the servo step calls the IK's) would load its old machine code after a
    change to that module alone. The marker's key covers every kernel source, so a compile
    after any change recompiles every kernel from its source.

    Returns
    -------
    int
        The number of kernels whose cache was emptied (0 when nothing changed, or on a
        first compile).
    """
    marker = marker_path()
    if marker.exists() or not any(p != marker for p in marker.parent.glob("robq-kernels-*.ok")):
        return 0
    seen: set[int] = set()  # a kernel imported by another module is flushed once
    for name in KERNEL_MODULES:
        for obj in list(vars(importlib.import_module(name)).values()):
            flush = getattr(getattr(obj, "_cache", None), "flush", None)
            if callable(flush) and id(obj) not in seen:
                flush()
                seen.add(id(obj))
    return len(seen)


def compile_kernels() -> Path:
    """Compile (or load) every kernel module and leave the marker that says so.

    Returns
    -------
    pathlib.Path
        The marker file.
    """
    for name in KERNEL_MODULES:
        declare_all(importlib.import_module(name))
    from robq_sim.runner import run

    set_kernel_path("compiled")
    try:
        # two steps of each loop kind: the kernels numba compiles on their first call (the
        # solver's helpers, the arm plants' periods, the servo IK) are cached too
        for scenario in ("paper-example2", "arm", "arm-servo"):
            run(scenario, seed=0, steps=2, figures=False, progress=False)
    finally:
        set_kernel_path(None)
    marker = marker_path()
    marker.parent.mkdir(parents=True, exist_ok=True)
    tmp = marker.with_suffix(f".{int(time.time() * 1e6)}.tmp")
    tmp.write_text(f"{time.time()}\n")
    tmp.replace(marker)
    return marker


def main(argv: list[str]) -> int:
    """``python -m robq_sim.warmup [LOCK]``: compile the kernels, then remove LOCK.

    Parameters
    ----------
    argv : list of str
        The optional lock file a run that started this one holds.

    Returns
    -------
    int
        0.
    """
    try:
        flush_stale_caches()
        compile_kernels()
    finally:
        if argv:
            Path(argv[0]).unlink(missing_ok=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
