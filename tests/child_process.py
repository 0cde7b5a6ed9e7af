"""What the tests that start a child Python process share: its environment, its signal
dispositions, and the check that a compiled kernel comes from numba's on-disk cache."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

#: The repository root: the child imports robq_sim from here.
ROOT = Path(__file__).resolve().parents[1]


def child_env() -> dict[str, str]:
    """This process's environment with robq_sim importable from ROOT, no display, no
    ROBQ_DEBUG (the child prints its one-line errors)."""
    env = dict(os.environ)
    env.update({"PYTHONPATH": str(ROOT), "MUJOCO_GL": "disable", "MPLBACKEND": "Agg"})
    env.pop("ROBQ_DEBUG", None)
    return env


def default_signals() -> None:
    """In the child: SIGINT as a terminal's foreground job has it (the default). A test run
    started in the background by a non-interactive shell inherits SIGINT ignored (POSIX),
    and a process that starts with SIGINT ignored rightly keeps ignoring it."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def assert_loaded_from_cache(code: str, cache_dir: Path) -> None:
    """Run ``code`` in two fresh processes sharing the empty numba cache ``cache_dir``; the
    code prints its kernels' cache misses and hits. The first must compile (misses), the
    second load what the first wrote (hits, no misses)."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir))
    out = []
    for _ in range(2):
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                           timeout=600, check=False)
        assert r.returncode == 0, r.stderr
        out.append(r.stdout.split())
    assert out[0][0] != "0", out  # the first process compiled (the cache was empty)
    assert out[1][1] != "0" and out[1][0] == "0", out  # the second: hits, no misses
