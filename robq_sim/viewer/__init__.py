"""Rerun recordings of runs: post hoc from the saved table (:func:`record_run`,
:func:`view_run`), or live while a run steps (:class:`~robq_sim.viewer.live.LiveRecorder`).
Both log through one :class:`~robq_sim.viewer.writer.RecordingWriter`.

Importing this package imports rerun; the runner never does, so a run without a recording
pays nothing. The entity tree, units and layout are described in ``docs/rerun.md``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from robq_sim.errors import InputError
from robq_sim.viewer.arm import auto_feasible_set_scale
from robq_sim.viewer.blueprint import build_blueprint
from robq_sim.viewer.writer import (
    APPLICATION_ID,
    DEFAULT_TRAIL_STEPS,
    RecordingWriter,
    check_options,
    flush,
    open_stream,
)

__all__ = [
    "APPLICATION_ID",
    "DEFAULT_TRAIL_STEPS",
    "RECORDING_FILE",
    "RecordingWriter",
    "auto_feasible_set_scale",
    "build_blueprint",
    "record_run",
    "view_run",
]

#: File name :func:`view_run` writes into the run directory.
RECORDING_FILE = "recording.rrd"


def _where(spawn: bool, connect: str | None) -> str:
    return connect if connect is not None else "the spawned viewer"


def record_run(
    table: pa.Table,
    summary: dict[str, Any],
    *,
    path: Path | None = None,
    spawn: bool = False,
    connect: str | None = None,
    feasible_set_scale: float | None = None,
    trail_steps: int = DEFAULT_TRAIL_STEPS,
    ellipse_points: int = 64,
) -> Path | None:
    """Build the Rerun recording of a finished run from its table and summary.

    Any combination of the sinks ``path``, ``spawn`` and ``connect``, at least one; with a
    file and a viewer, the file is written first, on its own stream.

    Parameters
    ----------
    table : pyarrow.Table
        The run's trajectory table.
    summary : dict
        The run's summary.
    path : pathlib.Path, optional
        An .rrd file to write (headless).
    spawn : bool, optional
        Start a viewer and send it the recording (default False).
    connect : str, optional
        A running viewer's gRPC address, ``rerun+http://HOST:PORT/proxy`` or ``HOST:PORT``.
    feasible_set_scale : float, optional
        Magnification of the arm's 3-D feasible set in the main view (None: automatic, see
        :func:`auto_feasible_set_scale`).
    trail_steps : int, optional
        Length of the tool trails, steps (default 100).
    ellipse_points : int, optional
        Points on each phase-plane ellipse (default 64).

    Returns
    -------
    pathlib.Path or None
        ``path``, or None without a file.

    Raises
    ------
    InputError
        For a table or summary of the wrong type, no sink, or a bad option.
    ViewerError
        When a viewer cannot be spawned or reached.
    """
    if not isinstance(table, pa.Table):
        raise InputError(f"table: expected a pyarrow.Table, found {type(table).__name__}")
    if not isinstance(summary, dict):
        raise InputError(f"summary: expected a dict, found {type(summary).__name__}")
    if path is None and not spawn and connect is None:
        raise InputError("record_run: expected a sink (path=..., spawn=True or connect=ADDR), "
                         "found none")
    check_options(trail_steps, ellipse_points, feasible_set_scale)
    opts: dict[str, Any] = {"feasible_set_scale": feasible_set_scale, "trail_steps": trail_steps,
                            "ellipse_points": ellipse_points}
    if path is not None and (spawn or connect is not None):
        # the file first, on its own stream: an unreachable viewer must not cost it
        record_run(table, summary, path=path, **opts)
        record_run(table, summary, spawn=spawn, connect=connect, **opts)
        return Path(path)
    rec = open_stream(path=path, spawn=spawn, connect=connect)
    try:
        writer = RecordingWriter(rec, summary, blueprint_at_close=True, **opts)
        writer.write(table)
        writer.close()
        flush(rec, _where(spawn, connect))
    finally:
        rec.disconnect()
    return Path(path) if path is not None else None


def view_run(run_dir: Path, path: Path | None = None) -> Path:
    """Record a saved run to an .rrd file, without simulating again.

    Parameters
    ----------
    run_dir : pathlib.Path
        The run's directory (``trajectory.parquet`` + ``summary.json``).
    path : pathlib.Path, optional
        The file to write (default ``run_dir/recording.rrd``).

    Returns
    -------
    pathlib.Path
        The file written.

    Raises
    ------
    InputError
        When the directory lacks the table or the summary.
    """
    run_dir = Path(run_dir)
    traj, summ = run_dir / "trajectory.parquet", run_dir / "summary.json"
    for f in (traj, summ):
        if not f.is_file():
            found = sorted(p.name for p in run_dir.iterdir()) if run_dir.is_dir() else "no directory"
            raise InputError(f"run directory {run_dir}: expected {f.name}, found {found}")
    out = Path(path) if path is not None else run_dir / RECORDING_FILE
    result = record_run(pq.read_table(traj), json.loads(summ.read_text()), path=out)
    assert result is not None
    return result
