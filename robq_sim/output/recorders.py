"""Recorders: listeners that the runner hands each finished step to, as a
:class:`StepRecord` (nothing else is shared). :class:`TableRecorder` writes the Parquet
rows, the summary and the figures; :class:`ProgressRecorder` drives a progress bar. A
live stream subscribes here by being one more Recorder."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol

import numpy as np
import pyarrow as pa

from robq_sim import lane_layout
from robq_sim.arrays import Array
from robq_sim.control.base import ControlResult
from robq_sim.loops import LoopModel, LoopState
from robq_sim.output.table import TrajectoryRecorder, package_versions, write_summary
from robq_sim.progress import LineProgress, NoBar, progress_bar
from robq_sim.sets.ellipsoid import Ellipsoid, closed_form_2x2
from robq_sim.sets.kernel_layout import OUT_BETA as _OUT_BETA
from robq_sim.sets.kernel_layout import OUT_P as _OUT_P
from robq_sim.sets.kernel_layout import OUT_Q as _OUT_Q
from robq_sim.sets.kernel_layout import OUT_SIZE as _OUT_SIZE

if TYPE_CHECKING:
    from robq_sim.loops import Loop

__all__ = ["LoopRecord", "ProgressRecorder", "Recorder", "RunEnd", "StepRecord", "StepWriter",
           "TableRecorder", "skip_step", "table_row"]


class LoopRecord(NamedTuple):
    """One loop at step k, as a recorder receives it.

    Attributes
    ----------
    name : str
        The loop's name.
    state : LoopState
        Its state at k.
    control : ControlResult or None
        The control decided at k (None after the last step, or when the run failed before it).
    stage_cost : float
        x(k+1)' Q x(k+1) + u' R u (NaN without a completed step).
    m : int
        The width of u.
    """

    name: str
    state: LoopState
    control: ControlResult | None
    stage_cost: float
    m: int


class StepRecord(NamedTuple):
    """Step k of a run.

    Attributes
    ----------
    k : int
        The step.
    t : float
        t = k dt, s.
    loops : tuple of LoopRecord
        Every loop's record.
    extras : dict
        The plant's extra values at k.
    """

    k: int
    t: float
    loops: tuple[LoopRecord, ...]
    extras: dict[str, Any]


class RunEnd(NamedTuple):
    """How a run ended.

    Attributes
    ----------
    error : BaseException or None
        None when it finished; else what stopped it.
    wall_s : float
        Wall time of the run, s.
    compute_s : float
        Its compute time, s.
    interrupted : bool
        True when an exception other than a run failure (e.g. Ctrl-C) stopped it.
    plant_s : float
        The part of ``compute_s`` spent in the environment's steps (the plant, its sensor
        and the task), s: the rest of the loop is the loops' own work and the recording.
    """

    error: BaseException | None
    wall_s: float
    compute_s: float
    interrupted: bool = False
    plant_s: float = 0.0


class StepWriter(Protocol):
    """What records a finished step straight from the loop's values, without the
    :class:`StepRecord` objects (:meth:`Recorder.step_writer`).

    Called as ``writer(k, t, states, controls, stages, extras)``: ``states`` holds each
    loop's state at k as the fields of a :class:`~robq_sim.loops.LoopState`, in order;
    ``controls`` the controls decided at k (fewer than the loops when the run failed
    before all were); ``stages`` each loop's stage cost (NaN without a completed step);
    ``extras`` the plant's extra values at k. The same values a :class:`StepRecord` of the
    step holds.
    """

    def __call__(self, k: int, t: float, states: Sequence[tuple[Any, ...]],
                 controls: Sequence[ControlResult], stages: Sequence[float],
                 extras: Mapping[str, Any]) -> None: ...


class Recorder(ABC):
    """A listener of a run.

    ``start`` once before step 0, ``on_step`` for every finished step, ``close`` once at the
    end (also after a failure, with the error). Subclass it and pass instances to
    :func:`robq_sim.run` (``recorders=``) or :func:`robq_sim.run_loops`.

    A recorder that does not read the records may offer a :class:`StepWriter`
    (:meth:`step_writer`): the runner then calls it in place of ``on_step`` and builds no
    :class:`StepRecord` unless another recorder reads them.
    """

    def step_writer(self, loops: Sequence[Loop]) -> StepWriter | None:
        """The writer the runner calls for every finished step instead of :meth:`on_step`.

        Parameters
        ----------
        loops : sequence of Loop
            The run's loops, in the order of the records.

        Returns
        -------
        StepWriter or None
            None (the default): the recorder takes :class:`StepRecord` objects through
            :meth:`on_step`.
        """
        return None

    def start(self, summary: dict[str, Any]) -> None:  # noqa: B027 - optional
        """Take the run's header before step 0.

        Parameters
        ----------
        summary : dict
            Scenario, plant, the loops' models, the plant's facts.
        """

    @abstractmethod
    def on_step(self, record: StepRecord) -> None:
        """Take one finished step.

        Parameters
        ----------
        record : StepRecord
            The step's loops and the plant's extras.
        """

    def close(self, end: RunEnd) -> None:  # noqa: B027 - a listener may keep nothing
        """The run ended.

        Parameters
        ----------
        end : RunEnd
            How it ended (the error, if any, and its times).
        """


class ProgressRecorder(Recorder):
    """A progress bar over the steps.

    Through :func:`robq_sim.progress.progress_bar`: by default only on a terminal, and never
    after ``--quiet``.

    Parameters
    ----------
    total : int
        The number of steps.
    desc : str
        The bar's label.
    enabled : bool, optional
        True or False to force the bar on or off; None decides by the terminal.
    """

    def __init__(self, total: int, desc: str, enabled: bool | None = None) -> None:
        self.total = total
        self.bar = progress_bar(total, desc, "step", enabled=enabled)
        self._held = 0  # steps counted by the writer, not yet shown

    def on_step(self, record: StepRecord) -> None:
        if record.k < self.total:
            self.bar.update(1)

    def step_writer(self, loops: Sequence[Loop]) -> StepWriter:
        """The bar moved by :data:`PROGRESS_EVERY` steps at a time (the rest at ``close``;
        progress lines step by step), counting the steps before the last (no records read).

        Parameters
        ----------
        loops : sequence of Loop
            The run's loops (not read).

        Returns
        -------
        StepWriter
            A no-op when no bar is shown.
        """
        if isinstance(self.bar, NoBar):
            return skip_step
        # a drawn bar redraws on its own clock: moved in steps of PROGRESS_EVERY; progress
        # lines print at each tenth of the total: moved step by step
        every = 1 if isinstance(self.bar, LineProgress) else PROGRESS_EVERY
        total, update = self.total, self.bar.update

        def advance(k: int, t: float, states: Sequence[tuple[Any, ...]],
                    controls: Sequence[ControlResult], stages: Sequence[float],
                    extras: Mapping[str, Any]) -> None:
            if k < total:
                self._held += 1
                if self._held >= every:
                    update(self._held)
                    self._held = 0

        advance.steps_only = True  # type: ignore[attr-defined]  # reads k alone (the runner's lane)
        return advance

    def close(self, end: RunEnd) -> None:
        if self._held:
            self.bar.update(self._held)
            self._held = 0
        self.bar.close()


#: Steps a shown progress bar is moved by at once from a run's writer (a bar redraws at
#: most every 0.1 s; 16 steps of an arm loop are a few ms).
PROGRESS_EVERY = 16


def skip_step(k: int, t: float, states: Sequence[tuple[Any, ...]], controls: Sequence[ControlResult],
          stages: Sequence[float], extras: Mapping[str, Any]) -> None:
    """A :class:`StepWriter` that records nothing (the runner does not call it).

    Parameters
    ----------
    k : int
        The step.
    t : float
        Its time, s.
    states : sequence of tuple
        The loops' states at k.
    controls : sequence of ControlResult
        The loops' controls decided at k.
    stages : sequence of float
        The loops' stage costs.
    extras : mapping
        The plant's extra values.
    """


_NAN = math.nan
#: The columns of a loop's row before the plant's extras, in order (this order fixes them).
#: The relative slack of every row's ``contained`` (Ellipsoid.contains' default): an
#: arm's realised x(0) may leave its prior by round-off of the plant's state.
CONTAINS_RTOL = 1e-9
ROW_KEYS = ("axis", "k", "t", "x", "y", "xhat", "P", "W", "V", "p", "q", "beta", "contained",
            "filter_ms", "u", "lambda", "cost_bound", "stage_cost", "solve_ms")


def _row_values(rec: LoopRecord, k: int, t: float) -> tuple[Any, ...]:
    """One loop's row values, in the order of :data:`ROW_KEYS`: state part, control part."""
    s = rec.state
    fs = s.filter
    V = s.V if s.V is not None else np.full((s.y.shape[0], s.y.shape[0]), _NAN)
    est = s.estimate
    r = rec.control
    if fs is None:
        p = q = beta = _NAN
    else:
        p, q, beta = fs.p, fs.q, fs.beta
    if r is None:
        u, lam, bound, stage, solve = np.full(rec.m, _NAN), _NAN, _NAN, _NAN, _NAN
    else:
        u, lam, bound, stage, solve = r.u, r.lam, r.bound, rec.stage_cost, r.solve_ms
    contained = bool(est.contains(s.x, CONTAINS_RTOL))
    if k == 0:  # the prior, however ill-conditioned: its (1 + rtol) test decided exactly
        from robq_sim.noise import exactly_inside

        exact = exactly_inside(est.center, est.shape, s.x, CONTAINS_RTOL)
        contained = contained if exact is None else exact
    return (rec.name, k, t, s.x, s.y, est.center, est.shape, s.W, V, p, q, beta,
            contained, s.filter_ms, u, lam, bound, stage, solve)


def table_row(rec: LoopRecord, k: int, t: float, extras: dict[str, Any] | None) -> dict[str, Any]:
    """One table row: state part, control part, plant extras (this order fixes the columns).

    Parameters
    ----------
    rec : LoopRecord
        The loop at step k.
    k : int
        The step.
    t : float
        The time of step k, in s.
    extras : dict or None
        The plant's extra columns (None: without them).

    Returns
    -------
    dict
        Column name -> value, in the table's column order.
    """
    row = dict(zip(ROW_KEYS, _row_values(rec, k, t), strict=True))
    if extras:
        row.update(extras)
    return row


class TableRecorder(Recorder):
    """The trajectory table (one row per loop and step), the summary and the figures.

    Filter events and fallbacks are counted from the records; ``close`` adds the status,
    timing, metrics and versions, and writes ``trajectory.parquet``, ``summary.json`` and
    (with ``figures``) the PNGs.

    Parameters
    ----------
    summary : dict
        The run's header (scenario, seed, loops' models, ...); completed in place.
    models : sequence of LoopModel
        The loops' models (for the metrics).
    out_dir : pathlib.Path, optional
        Where to write; None keeps the table and summary in memory only.
    figures : bool, optional
        Write the PNG figures (default True).
    capacity : int, optional
        The rows expected ((steps + 1) per loop), preallocated (default 64; grown by doubling).
    """

    def __init__(self, summary: dict[str, Any], models: Sequence[LoopModel],
                 out_dir: Path | None = None, figures: bool = True, capacity: int = 64) -> None:
        self.summary = summary
        self.summary.setdefault("filter_events", [])
        self.summary.setdefault("fallbacks", 0)
        self.models = tuple(models)
        self.out_dir = out_dir
        self.figures = figures
        self.rows = TrajectoryRecorder(capacity)  # converted to Arrow every CHUNK_ROWS rows
        if out_dir is not None:  # past ROW_GROUP_ROWS rows, row groups go to the file
            self.rows.stream_to(out_dir / "trajectory.parquet")
        self.table: pa.Table | None = None
        #: The table's file when the rows were streamed there (``table`` is then None).
        self.table_path: Path | None = None
        self._writers: list[_RowWriter] = []

    def on_step(self, record: StepRecord) -> None:
        k, t = record.k, record.t
        rows = []
        for rec in record.loops:
            fs = rec.state.filter
            if fs is not None and fs.event:
                self.summary["filter_events"].append({"k": k, "axis": rec.name, "event": fs.event})
            if rec.control is not None and rec.control.fallback:
                self.summary["fallbacks"] += 1
            rows.append(_row_values(rec, k, t))
        self.rows.append_layout(ROW_KEYS, rows, record.extras)  # the extras once for the step

    def step_writer(self, loops: Sequence[Loop]) -> StepWriter:
        """The rows of every step written straight into the table's columns: the same
        table, to the bit, as :meth:`on_step` of the step's record builds.

        Parameters
        ----------
        loops : sequence of Loop
            The run's loops, in the order of the rows.

        Returns
        -------
        StepWriter
            The writer.
        """
        writer = _RowWriter(self, [lp.name for lp in loops], [lp.m for lp in loops])
        self._writers.append(writer)
        return writer

    def close(self, end: RunEnd) -> None:
        for writer in self._writers:  # the steps a writer holds go to the rows first
            writer.drain()
        summary = self.summary
        if end.interrupted:  # Ctrl-C / SIGTERM: the whole steps so far, no figures
            self._whole_steps()
            summary["status"] = "interrupted"
            summary["interrupted_by"] = getattr(end.error, "signame", "SIGINT")
            k = getattr(end.error, "k", None)
            summary["interrupted_at_step"] = (k if k is not None
                                              else self.rows.total_rows // max(len(self.models), 1))
        elif end.error is not None:
            summary["status"] = f"error: {type(end.error).__name__}: {end.error}"
            summary["failed_at_step"] = self.rows.total_rows // max(len(self.models), 1)
        summary.setdefault("status", "ok")
        summary["wall_s"] = end.wall_s
        summary["compute_s"] = end.compute_s
        summary["plant_s"] = end.plant_s
        summary["versions"] = package_versions()
        if self.rows.streaming:  # the rows are in the file: the metrics read their columns
            path = self.out_dir / "trajectory.parquet"  # type: ignore[operator]
            self.rows.write(path)
            self.table_path = path
            import pyarrow.parquet as pq

            with pq.ParquetFile(path, pre_buffer=False) as pf:
                batches = pf.iter_batches(batch_size=65536, columns=metric_columns(self.models),
                                          use_threads=False)
                summary.update(metrics(batches, self.models))
            pa.default_memory_pool().release_unused()
            write_summary(path.with_name("summary.json"), summary)
            if self.figures and not end.interrupted:
                from robq_sim.output.figures import write_figures

                summary["figures"] = write_figures(pq.read_table(path), summary, path.parent)
                write_summary(path.with_name("summary.json"), summary)
            return
        table = self.table = self.rows.table()
        summary.update(metrics(table, self.models))
        if self.out_dir is None:
            return
        self.rows.write(self.out_dir / "trajectory.parquet")
        write_summary(self.out_dir / "summary.json", summary)
        if self.figures and table.num_rows and not end.interrupted:
            from robq_sim.output.figures import write_figures

            try:
                summary["figures"] = write_figures(table, summary, self.out_dir)
            except OSError as exc:  # a full disk: the table is written, the summary says so
                summary["figures_error"] = f"{exc.filename}: {exc.strerror or exc}"
                write_summary(self.out_dir / "summary.json", summary)
                raise
            write_summary(self.out_dir / "summary.json", summary)


    def _whole_steps(self) -> None:
        """Drop a step that a second signal cut short while its rows were being added."""
        rows = self.rows
        rows.truncate(rows.rows - rows.total_rows % max(len(self.models), 1))


#: The array columns of a loop's row, in the order of their entries in a :class:`_RowWriter` step.
_ARRAY_KEYS = ("x", "y", "xhat", "P", "W", "V", "u")
#: Its scalar columns, in the order :data:`ROW_KEYS` has them.
_SCALAR_KEYS = tuple(key for key in ROW_KEYS if key not in _ARRAY_KEYS)
_ROW_KEY_SET = frozenset(ROW_KEYS)
_F64 = np.dtype(np.float64)
#: Whole steps a :class:`_RowWriter` holds before it moves them into the table's columns.
WRITER_STEPS = 128


def _size(shape: tuple[int, ...]) -> int:
    return math.prod(shape)


class _RowWriter:
    """:class:`TableRecorder`'s :class:`StepWriter`.

    A step whose values have the kinds and shapes of the last step's (every array float64,
    the same plant extras) is held as Python floats and raw scalars, one list per loop, and
    every :data:`WRITER_STEPS` steps (and before anything reads the rows) moved into the
    table's columns in a few block copies: the values each row's ``block[row] = value`` and
    list append would store, in the rows and at the conversions :meth:`TableRecorder.on_step`
    gives them. Any other step (k = 0, a missing control or state, a new shape or kind, a
    plant extra named as a row column) goes through :meth:`TableRecorder.on_step` with its
    record, after the held steps.
    """

    __slots__ = ("bkey", "fl", "hb", "hold", "inline", "lane_n", "lane_scalars", "layout", "lks", "m",
                 "moving", "names", "pending", "rec", "sc", "tr", "widths", "xf", "xkeys", "xs",
                 "xshapes", "xwidth")

    def __init__(self, rec: TableRecorder, names: Sequence[str], m: Sequence[int]) -> None:
        self.rec = rec
        self.tr = rec.rows
        self.names = list(names)
        self.m = list(m)
        #: per loop, the shapes of its _ARRAY_KEYS values (None: the next step is recorded)
        self.layout: list[tuple[tuple[int, ...], ...]] | None = None
        self.widths: list[int] = []  # per loop, its float entries per step
        self.inline: list[bool] = []  # per loop, n = 2: the containment by the closed form
        #: the shapes of a loop bank's stacked x, y, V, u that fit the layout (every loop's
        #: the same, n = 2), or None: :meth:`banked` steps go through :meth:`__call__`
        self.bkey: tuple[tuple[int, ...], ...] | None = None
        #: with ``bkey``: the first ``hb`` held steps' array entries, (WRITER_STEPS, loops,
        #: width), when every held step came from the bank (``fl`` then empty)
        self.hold: Array | None = None
        self.hb = 0
        #: the held steps the lane's compiled call wrote (all of them, or none): their
        #: scalars (WRITER_STEPS, loops, lane_kernel.ROW_SIZE), (k, t) per step
        self.lane_n = 0
        self.lane_scalars: Array | None = None
        self.lks: list[tuple[int, float]] = []
        self.xkeys: tuple[str, ...] = ()  # the plant extras' keys
        self.xshapes: tuple[tuple[int, ...] | None, ...] = ()  # their shapes (None: a scalar)
        self.xwidth = 0
        self.fl: list[list[float]] = []  # per loop, the held steps' array entries
        self.sc: list[tuple[Any, ...]] = []  # per held row, its _SCALAR_KEYS values
        self.xf: list[float] = []  # the held steps' extras' array entries
        self.xs: list[tuple[Any, ...]] = []  # per held step, its scalar extras
        self.pending = 0  # whole steps held
        #: a drain under way: (steps, the table's rows before it, their arrays and columns)
        self.moving: tuple[Any, ...] | None = None

    def _record(self, k: int, t: float, states: Sequence[tuple[Any, ...]],
                controls: Sequence[ControlResult], stages: Sequence[float],
                extras: Mapping[str, Any]) -> None:
        """The step through :meth:`TableRecorder.on_step`; then the layout of its values."""
        self.drain()
        loops = tuple(
            LoopRecord(name, LoopState(*st), controls[j] if j < len(controls) else None, stages[j], m)
            for j, (name, st, m) in enumerate(zip(self.names, states, self.m, strict=True)))
        self.rec.on_step(StepRecord(k, t, loops, extras))
        self.layout = None
        if len(controls) != len(states) or k == 0 or (extras and not _ROW_KEY_SET.isdisjoint(extras)):
            return
        layout = []
        for (x, y, V, est, W, fs, _), r in zip(states, controls, strict=True):
            vals = (x, y, est.center, est.shape, W, V, r.u)
            if fs is None or not all(type(v) is np.ndarray and v.dtype is _F64 for v in vals):
                return
            shapes = tuple(v.shape for v in vals)
            if [len(sh) for sh in shapes] != [1, 1, 1, 2, 2, 2, 1]:  # x, y, xhat, P, W, V, u
                return
            layout.append(shapes)
        xshapes = []
        for v in (extras or {}).values():
            if isinstance(v, np.ndarray):
                if type(v) is not np.ndarray or v.dtype is not _F64 or v.ndim not in (1, 2):
                    return
                xshapes.append(v.shape)
            else:
                xshapes.append(None)
        self.layout = layout
        self.widths = [sum(_size(sh) for sh in shapes) for shapes in layout]
        self.inline = [shapes[0] == (2,) and shapes[2] == (2,) and shapes[3] == (2, 2)
                       for shapes in layout]
        L, sh = len(layout), layout[0]
        self.bkey = (((L, *sh[0]), (L, *sh[1]), (L, *sh[5]), (L, *sh[6]))
                     if all(shapes == sh for shapes in layout)
                     and sh[0] == sh[2] == (2,) and sh[3] == sh[4] == (2, 2) else None)
        self.hold = np.empty((WRITER_STEPS, L, self.widths[0])) if self.bkey is not None else None
        if self.hold is not None and self.lane_scalars is None:
            self.lane_scalars = np.empty((WRITER_STEPS, L, lane_layout.ROW_SIZE))
        self.hb = 0
        self.fl = [[] for _ in layout]
        self.xkeys = tuple(extras) if extras else ()
        self.xshapes = tuple(xshapes)
        self.xwidth = sum(_size(sh) for sh in xshapes if sh is not None)

    def __call__(self, k: int, t: float, states: Sequence[tuple[Any, ...]],
                 controls: Sequence[ControlResult], stages: Sequence[float],
                 extras: Mapping[str, Any]) -> None:
        if self.lane_n:  # the lane's held steps first (a batch holds one kind)
            self.drain()
        layout = self.layout
        if (layout is None or k == 0 or len(controls) != len(layout) or len(states) != len(layout)
                or (tuple(extras) if extras else ()) != self.xkeys):
            self._record(k, t, states, controls, stages, extras)
            return
        nd, f64 = np.ndarray, _F64
        sc = self.sc
        rtol = CONTAINS_RTOL
        limit = 1.0 + rtol
        held = len(sc)
        if self.hb:
            self._unhold()
        # each value is checked as it is held; a step that does not fit is taken back whole
        for (x, y, V, est, W, fs, fms), r, stage, name, f, inline, shapes in zip(
                states, controls, stages, self.names, self.fl, self.inline, layout, strict=True):
            c, S, u = est.center, est.shape, r.u
            if not (type(x) is type(y) is type(c) is type(S) is type(W) is type(V) is type(u) is nd
                    and x.dtype is y.dtype is c.dtype is S.dtype is W.dtype is V.dtype is u.dtype is f64
                    and (x.shape, y.shape, c.shape, S.shape, W.shape, V.shape, u.shape) == shapes
                    and fs is not None):
                self._take_back(held)
                self._record(k, t, states, controls, stages, extras)
                return
            xl = x.tolist()
            cl = c.tolist()
            Sl = S.tolist()
            f += xl
            f += y.tolist()
            f += cl
            for row in Sl:
                f += row
            for row in W.tolist():
                f += row
            for row in V.tolist():
                f += row
            f += u.tolist()
            if inline:  # Ellipsoid.contains' closed form for n = 2, on the same floats
                (p0, p1), (c0, c1), ((s00, s01), (_, s11)) = xl, cl, Sl
                val = closed_form_2x2(s00, s01, s11, p0 - c0, p1 - c1, limit)
                inside = val <= limit if val is not None else bool(est.contains(x, rtol))
            else:
                inside = bool(est.contains(x, rtol))
            sc.append((name, k, t, fs.p, fs.q, fs.beta, inside, fms, r.lam, r.bound, stage,
                       r.solve_ms, fs.event, r.fallback))
        if extras and not self._hold_extras(extras):
            self._take_back(held)
            self._record(k, t, states, controls, stages, extras)
            return
        summary = self.rec.summary
        for row_values in sc[held:]:  # the summary's counts, as on_step keeps them
            if row_values[12]:
                summary["filter_events"].append({"k": k, "axis": row_values[0], "event": row_values[12]})
            if row_values[13]:
                summary["fallbacks"] += 1
        self.pending += 1
        if self.pending >= WRITER_STEPS:
            self.drain()

    def banked(self, k: int, t: float, states: Sequence[tuple[Any, ...]],
               controls: Sequence[ControlResult], stages: Sequence[float],
               extras: Mapping[str, Any], updated: tuple[Any, ...],
               controlled: tuple[Any, ...]) -> None:
        """The step as :meth:`__call__` takes it, read from the loop bank's stacked arrays
        (:attr:`robq_sim.loops.LoopBank.updated` of the update into k, ``controlled`` of
        the controls at k): the same values the step's objects hold (the bank's own, of
        float64 and its shapes), copied in one block; the containment is the verdict the
        bank decided with the new set (the one :meth:`Ellipsoid.contains` reads), the
        closed form or general path only where it left it open."""
        if self.lane_n:  # the lane's held steps first (a batch holds one kind)
            self.drain()
        layout = self.layout
        _, X, Y, V, xo, Po, fvals, fms = updated
        _, cvals, cms, U, Wst = controlled
        f64 = _F64
        if (layout is None or k == 0 or len(controls) != len(layout)
                or (X.shape, Y.shape, V.shape, U.shape) != self.bkey
                or not (X.dtype is Y.dtype is V.dtype is U.dtype is f64)
                or (tuple(extras) if extras else ()) != self.xkeys):
            self(k, t, states, controls, stages, extras)
            return
        L = len(layout)
        parts = (X, Y, xo, Po.reshape(L, 4), Wst.reshape(L, 4), V.reshape(L, -1), U)
        hold, s = self.hold, self.pending
        if hold is not None and self.hb == s and s < hold.shape[0]:
            np.concatenate(parts, axis=1, out=hold[s])  # the entries in the lists' order
            self.hb = s + 1
        else:
            if self.hb:
                self._unhold()
            for f, row in zip(self.fl, np.concatenate(parts, axis=1).tolist(), strict=True):
                f += row
        sc = self.sc
        held = len(sc)
        rtol = CONTAINS_RTOL
        for j, (fv, cv, name, stage) in enumerate(zip(fvals, cvals, self.names, stages, strict=True)):
            inside = fv[_OUT_SIZE + 1]
            verdict = inside == 1.0 if inside >= 0.0 else bool(states[j][3].contains(states[j][0], rtol))
            sc.append((name, k, t, fv[_OUT_P], fv[_OUT_Q], fv[_OUT_BETA], verdict, fms, cv[2], cv[8],
                       stage, cms, "", False))
        if extras and not self._hold_extras(extras):
            self._take_back(held)
            self._record(k, t, states, controls, stages, extras)
            return
        self.pending += 1
        if self.pending >= WRITER_STEPS:
            self.drain()

    def lane_fits(self, shapes: tuple[tuple[int, ...], ...],
                  extras: tuple[tuple[str, tuple[int, ...] | None], ...]) -> bool:
        """Whether :meth:`lane_row` takes the steps of a loop bank whose stacked x, y, V, u
        have ``shapes`` with plant extras of layout ``extras`` ((key, shape or None for
        a scalar) in order): the layout of the steps recorded so far fits them."""
        return (self.layout is not None and self.bkey == shapes and self.hold is not None
                and tuple(key for key, _ in extras) == self.xkeys
                and tuple(shape for _, shape in extras) == self.xshapes)

    def lane_index(self) -> int:
        """The held step a :func:`robq_sim.lane_kernel.step` call writes next: its array
        entries go to ``hold[i]`` and its scalars to ``lane_scalars[i]`` (the steps held
        before, if not the lane's, are moved into the columns first)."""
        if self.pending and (self.lane_n != self.pending or self.hb != self.pending):
            self.drain()
        return self.pending

    def lane_row(self, k: int, t: float, xflat: list[float], xscalars: tuple[Any, ...]) -> None:
        """Count the step whose numbers the lane's compiled call wrote at :meth:`lane_index`,
        with its step and time and the plant extras' array entries in order and scalars."""
        s = self.pending + 1
        self.hb = self.lane_n = self.pending = s
        self.lks.append((k, t))
        if xflat:
            self.xf += xflat
        if xscalars:
            self.xs.append(xscalars)
        if s >= WRITER_STEPS:
            self.drain()

    def _lane_columns(self, s: int) -> list[Any]:
        """The scalar columns (:data:`_SCALAR_KEYS`) of ``s`` held lane steps."""
        lk = lane_layout
        n = len(self.names)
        assert self.lane_scalars is not None
        cols = self.lane_scalars[:s].reshape(s * n, lk.ROW_SIZE).T.tolist()  # per slot
        contained = [v == 1.0 for v in cols[lk.ROW_INSIDE]]
        for i, v in enumerate(cols[lk.ROW_INSIDE]):
            if v < 0.0:  # the general path, on x(k) and the estimate at k as held
                assert self.bkey is not None and self.hold is not None
                p = self.bkey[1][1]
                r = self.hold[i // n, i % n]
                est = Ellipsoid.trusted(r[2 + p:4 + p].copy(), r[4 + p:8 + p].reshape(2, 2).copy())
                contained[i] = bool(est.contains(r[0:2].copy(), CONTAINS_RTOL))
        steps = self.lks[:s]
        ks = _each_times([k for k, _ in steps], n)
        ts = _each_times([t for _, t in steps], n)
        return [self.names * s, ks, ts, cols[lk.ROW_P], cols[lk.ROW_Q], cols[lk.ROW_BETA],
                contained, cols[lk.ROW_FMS], cols[lk.ROW_LAMBDA], cols[lk.ROW_BOUND],
                cols[lk.ROW_STAGE], cols[lk.ROW_CMS]]

    def _unhold(self) -> None:
        """The steps held in ``hold`` moved to the lists (a step for the lists follows)."""
        hold = self.hold
        assert hold is not None
        for j, f in enumerate(self.fl):
            f += hold[:self.hb, j].ravel().tolist()
        self.hb = 0

    def _hold_extras(self, extras: Mapping[str, Any]) -> bool:
        """Hold a step's plant extras (True), or False when one does not fit the layout."""
        nd, f64 = np.ndarray, _F64
        scalars = []
        arrays = []
        for v, shape in zip(extras.values(), self.xshapes, strict=True):
            if shape is None:
                if isinstance(v, nd):
                    return False
                scalars.append(v)
            elif type(v) is not nd or v.dtype is not f64 or v.shape != shape:
                return False
            else:
                arrays.append(v if len(shape) == 1 else v.ravel())
        if arrays:  # their entries in order, in one copy
            self.xf += (np.concatenate(arrays) if len(arrays) > 1 else arrays[0]).tolist()
        if scalars:
            self.xs.append(tuple(scalars))
        return True

    def _take_back(self, held: int) -> None:
        """Drop what a step that did not fit held (the lists cut to the whole steps held;
        ``held``: the scalar rows before it)."""
        s = self.pending
        self.hb = min(self.hb, s)
        for f, w in zip(self.fl, self.widths, strict=True):
            del f[s * w:]
        del self.sc[held:]
        del self.xf[s * self.xwidth:]
        del self.xs[s if self.xs and len(self.xs) > s else len(self.xs):]

    def drain(self) -> None:
        """Move the held steps into the table's columns (as their rows' appends would).

        Resumable: a drain that a signal cut short goes on from the first step it had not
        counted (:meth:`TrajectoryRecorder.commit`) at the next call."""
        moving = self.moving
        if moving is None:
            s = self.pending
            if not s:
                return
            n = len(self.fl)
            if self.hb:  # every held step in the block (copied: it is reused at once; a step
                # cut short after its entries is not counted, as in the lists)
                assert self.hold is not None and self.hb >= s
                F = [self.hold[:s, j].copy() for j in range(n)]
            else:
                F = [np.array(f[:s * w] if len(f) != s * w else f, dtype=np.float64).reshape(s, w)
                     for f, w in zip(self.fl, self.widths, strict=True)]
            cols = (self._lane_columns(s) if self.lane_n
                    else list(zip(*self.sc[:s * n], strict=True))[:len(_SCALAR_KEYS)])
            X = np.array(self.xf[:s * self.xwidth], dtype=np.float64).reshape(s, self.xwidth)
            xcols = list(zip(*self.xs[:s], strict=True))
            moving = self.moving = (s, self.tr.total_rows, F, cols, X, xcols)
        for f in self.fl:
            f.clear()
        self.sc.clear()
        self.xf.clear()
        self.xs.clear()
        self.lks.clear()
        self.pending = self.hb = self.lane_n = 0
        self._move(*moving)
        self.moving = None

    def _move(self, s: int, start: int, F: list[Array], cols: list[tuple[Any, ...]], X: Array,
              xcols: list[tuple[Any, ...]]) -> None:
        """The held steps' values into the columns, from the first not yet counted."""
        layout = self.layout
        assert layout is not None
        n = len(layout)
        tr = self.tr
        i = (tr.total_rows - start) // n
        while i < s:
            r0 = tr.reserve(n)  # the conversion a step's rows would start with
            m = tr.steps_that_fit(n, s - i)
            end = r0 + m * n
            tr.grow_to(end)
            for j, (shapes, Fj) in enumerate(zip(layout, F, strict=True)):
                off = 0
                for key, shape in zip(_ARRAY_KEYS, shapes, strict=True):
                    size = _size(shape)
                    block = tr.block_of(key, shape)
                    assert block is not None
                    block[r0 + j:end:n] = Fj[i:i + m, off:off + size].reshape((m, *shape))
                    off += size
            for key, col in zip(_SCALAR_KEYS, cols, strict=True):
                vals = tr.column_of(key)
                assert vals is not None
                _pad(vals, r0)
                vals.extend(col[i * n:(i + m) * n])
            off = c = 0
            for key, xshape in zip(self.xkeys, self.xshapes, strict=True):
                if xshape is None:
                    vals = tr.column_of(key)
                    assert vals is not None
                    _pad(vals, r0)
                    vals.extend(_each_times(xcols[c][i:i + m], n))
                    c += 1
                    continue
                size = _size(xshape)
                block = tr.block_of(key, xshape)
                assert block is not None
                block[r0:end].reshape((m, n, *xshape))[...] = (
                    X[i:i + m, off:off + size].reshape((m, 1, *xshape)))
                off += size
            tr.commit(m * n)  # the steps counted: a resumed drain starts after them
            i += m


def _each_times(vals: Sequence[Any], n: int) -> list[Any]:
    """Each of ``vals`` n times in a row (the same objects): [a, a, b, b] for n = 2."""
    out: list[Any] = [None] * (len(vals) * n)
    for j in range(n):
        out[j::n] = vals
    return out


def _pad(vals: list[Any], r0: int) -> None:
    """A scalar column's list cut or padded (missing values) to ``r0`` entries, as an
    append at row r0 leaves it first."""
    if len(vals) != r0:
        if len(vals) < r0:
            vals.extend([None] * (r0 - len(vals)))
        else:
            del vals[r0:]


def metric_columns(models: Sequence[LoopModel]) -> list[str]:
    """The table's columns that :func:`metrics` reads."""
    n = max(mod.system.n for mod in models)
    cols = ["axis", "k", "stage_cost", "contained", "lambda", "solve_ms", "filter_ms"]
    return cols + [f"{p}_{i}" for p in ("x", "xhat") for i in range(n)]


def _whole(pieces: list[Any]) -> Any:
    """The pieces of a column as one array; the list is emptied (its pieces freed)."""
    out = pieces[0] if len(pieces) == 1 else np.concatenate(pieces)
    pieces.clear()
    return out


def metrics(table: pa.Table | Iterable[pa.RecordBatch | pa.Table],
            models: Sequence[LoopModel]) -> dict[str, Any]:
    """J_o, containment rate, estimation errors, solve time, from the table.

    Parameters
    ----------
    table : pyarrow.Table or iterable of record batches
        The table, or its rows in order as batches (of at least :func:`metric_columns`):
        the same numbers either way (each reduction runs once over the whole column).
    models : sequence of LoopModel
        The loops' models.

    Returns
    -------
    dict
        The summary's metrics.
    """
    parts = [table] if isinstance(table, pa.Table) else table
    one = len(models) == 1  # every row is the one loop's: no selection
    # order-free reductions run per part (counts of contained rows, maxima); sums and
    # medians keep their column whole, so that they round as over the one table
    times: dict[str, list[Any]] = {"solve_ms": [], "filter_ms": []}
    lam_max, lam_any = -math.inf, False
    rows = inside = 0
    per: dict[str, dict[str, Any]] = {mod.name: {"stage": [], "err": [], "x0": None,
                                                 "rows": 0, "inside": 0} for mod in models}
    for part in parts:
        if part.num_rows == 0:
            continue
        col = part.column
        k = col("k").to_numpy()
        stage = col("stage_cost").to_numpy()
        contained = col("contained").to_numpy(zero_copy_only=False)
        for c in times:
            times[c].append(col(c).to_numpy().copy())  # not a view keeping the batch
        lam = col("lambda").to_numpy()
        if not np.all(np.isnan(lam)):  # the largest of every value not NaN (inf too)
            lam_max = max(lam_max, float(np.nanmax(lam)))
            lam_any = lam_any or bool(np.any(np.isfinite(lam)))
        rows += part.num_rows
        inside += int(np.count_nonzero(contained))
        axis = None if one else np.asarray(col("axis").to_pylist())
        for mod in models:
            sel = slice(None) if axis is None else axis == mod.name
            n = mod.system.n
            x = np.stack([col(f"x_{i}").to_numpy()[sel] for i in range(n)], axis=1)
            xh = np.stack([col(f"xhat_{i}").to_numpy()[sel] for i in range(n)], axis=1)
            acc = per[mod.name]
            if acc["x0"] is None and np.any(k[sel] == 0):
                acc["x0"] = x[k[sel] == 0][0]
            acc["stage"].append(np.array(stage[sel]))  # a copy, not a view of the batch
            acc["rows"] += x.shape[0]
            acc["inside"] += int(np.count_nonzero(contained[sel]))
            acc["err"].append(np.linalg.norm(x - xh, axis=1))
    if rows == 0:
        return {"J_o": math.nan, "containment_rate": math.nan, "median_solve_ms": math.nan}
    out: dict[str, Any] = {}
    J = 0.0
    per_axis: dict[str, Any] = {}
    for mod in models:  # each whole column built, reduced and dropped in turn
        acc = per[mod.name]
        x0 = acc["x0"]
        stage_sum = float(np.nansum(_whole(acc["stage"])))
        err = _whole(acc["err"])
        Jx = float(x0 @ mod.Q @ x0) + stage_sum
        J += Jx
        per_axis[mod.name] = {  # a mean of bools is the count over the rows, exactly
            "J_o": Jx,
            "containment_rate": float(np.float64(acc["inside"]) / acc["rows"]),
            "mean_estimation_error": float(np.mean(err)),
            "max_estimation_error": float(np.max(err)),
        }
    out["J_o"] = J
    out["containment_rate"] = float(np.float64(inside) / rows)
    out["max_lambda"] = lam_max if lam_any else math.nan
    solve = _whole(times["solve_ms"])
    out["median_solve_ms"] = float(np.nanmedian(solve)) if np.any(np.isfinite(solve)) else math.nan
    del solve
    fm = _whole(times["filter_ms"])
    out["median_filter_ms"] = float(np.nanmedian(fm)) if np.any(np.isfinite(fm)) else math.nan
    del fm
    out["mean_estimation_error"] = float(np.mean([a["mean_estimation_error"] for a in per_axis.values()]))
    out["max_estimation_error"] = float(np.max([a["max_estimation_error"] for a in per_axis.values()]))
    out["per_axis"] = per_axis
    return out
