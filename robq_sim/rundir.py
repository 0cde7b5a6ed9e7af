"""The output directory of one run: created, refused, or (with ``overwrite``) emptied of
the previous run's files, and checked writable, all before the simulation starts.

A directory *holds a run* when it has a ``summary.json`` or a ``trajectory.parquet``.
The rules (nothing is lost or overwritten silently):

- a new path, or an empty directory: used;
- a directory holding a run: refused, unless ``overwrite``; then only the files a run
  writes (:data:`RUN_FILES`, the figures its summary lists, leftover ``*.tmp`` of those)
  are removed and anything else in it is kept;
- a non-empty directory holding no run: refused, with or without ``overwrite`` (its files
  are not a run's, so they are never removed);
- a path naming a file, or under one: refused.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path

from robq_sim.errors import ConfigError

__all__ = ["RUN_FILES", "holds_run", "prepare_run_dir"]

#: Every file a run (``robq-sim run``, ``robq-sim view``) writes into its directory.
RUN_FILES = (
    "trajectory.parquet", "summary.json", "recording.rrd",
    "states.png", "errors.png", "feasible_sets.png", "control.png", "cost_bound.png",
)


def holds_run(path: Path) -> bool:
    """Whether ``path`` is a directory with a run's summary or table."""
    return (path / "summary.json").is_file() or (path / "trajectory.parquet").is_file()


def _run_files(path: Path) -> list[Path]:
    """The files of the run in ``path``: the known names, the figures its summary lists
    and the temporary files of either."""
    names = set(RUN_FILES)
    with contextlib.suppress(OSError, ValueError, TypeError, AttributeError):
        figs = json.loads((path / "summary.json").read_text()).get("figures", [])
        names.update(str(f) for f in figs if isinstance(f, str) and "/" not in f and f.endswith(".png"))
    names.update([f"{n}.tmp" for n in names])
    return [path / n for n in sorted(names) if (path / n).is_file()]


def _describe(path: Path) -> str:
    with contextlib.suppress(OSError, ValueError, AttributeError):
        s = json.loads((path / "summary.json").read_text())
        return (f"{s.get('scenario')} seed {s.get('seed')} controller {s.get('controller')}, "
                f"status {s.get('status')!r}")
    return "a trajectory.parquet"


def prepare_run_dir(out: str | Path, *, overwrite: bool = False) -> Path:
    """Make ``out`` ready for a run's files (see the module docstring); raises ConfigError
    for a refused directory and OSError (with the path) when it cannot be written."""
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"out {path}: expected a directory, found a file")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(f"out {path}: expected a directory, but {parent} is a file")
            break
    if path.is_dir():
        if holds_run(path):
            if not overwrite:
                raise ConfigError(f"out {path}: holds a run ({_describe(path)}); pass --overwrite "
                                  f"(overwrite=True) to replace it, or choose another directory")
            for f in _run_files(path):
                f.unlink()
        elif any(path.iterdir()):
            found = sorted(p.name for p in path.iterdir())
            shown = ", ".join(found[:3]) + (", ..." if len(found) > 3 else "")
            raise ConfigError(f"out {path}: expected a new or empty directory or a run's, found "
                              f"{len(found)} other entries ({shown}); nothing there is removed")
    path.mkdir(parents=True, exist_ok=True)
    # writable? (os.access misjudges root and network file systems: try it)
    try:
        fd, probe = tempfile.mkstemp(prefix=".robq-write-test-", dir=path)
    except OSError as exc:  # name the directory, not the probe
        raise OSError(exc.errno, f"{exc.strerror} (the output directory is not writable)",
                      str(path)) from exc
    os.close(fd)
    os.unlink(probe)
    return path
