"""``verify_run``: every row of a saved run rechecked against its own settings.

Checks (tolerances with their reasons in ``TOLERANCES``):

- ``table``: rows in the order the runner writes them (k = 0, 1, ... and, within k, the
  axes in the summary's order), t = k dt.
- ``filter``: each update recomputed (:mod:`robq_sim.verify.filter_model`) with the
  summary's criterion and the recorded skip / inflate events; centre error in ellipsoid
  units, shape error relative in every direction (eigenvalues of L^-1 (P_rec - P) L^-T).
- ``events``: each event (and its absence) matches the measurement's consistency, and the
  policy allows it.
- ``lambda`` (robust): the recorded lambda against the SDP (17) solved afresh.
- ``control`` (robust): the worst-case bound at the APPLIED u minus the optimal one,
  relative to the optimal lambda: u is judged by what it guarantees, not by its digits.
- ``bound`` (robust, ofrmpc, ofrmpc-qb): the recorded cost_bound against the worst-case
  bound at the applied u.
- ``stage``: the recorded stage cost against x(k+1)'Q x(k+1) + u'R u from the table, in
  row k's frame (across a waypoint switch: x(k+1) + shift, the frame its bound covers).
- ``stage<=bound``: the realised stage cost below the recorded bound (for laws without
  one, below the worst-case bound of their applied u), on every row where its premises
  hold (x(k) in the set, w(k) = x(k+1) - A x(k) - B u(k) in E(0, W(k)) to round-off).
- ``contained``: the recorded flag against a Cholesky test of (x - xhat)'P^-1 (x - xhat) <= 1.
- ``summary``: J_o and the containment rate recomputed from the table.

Size (over 500 lines, on purpose): the checks share one pass over the rows and its
indexing helpers; split per check, each would reload and re-index the table.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from robq_sim.arrays import Array
from robq_sim.errors import InputError
from robq_sim.progress import progress_bar
from robq_sim.verify.geometry import CONTAINED_SLACK

__all__ = ["TOLERANCES", "Check", "VerifyReport", "format_report", "verify_run"]

_EPS = float(np.finfo(float).eps)

#: Tolerance of each check and why.
TOLERANCES: dict[str, tuple[float, str]] = {
    "table": (0.0, "exact: row order, k and axis; t = k dt to 1e-12 relative"),
    "events": (0.0, "exact: an event where and only where the measurement is inconsistent "
               "(min beta <= 0), as the policy allows; |min beta| <= 1e-9 accepts either"),
    "filter": (1e-5, "relative in every direction (P) and in ellipsoid units (xhat): the "
               "recomputation agrees to ~1e-8 (p by a root to 1e-15, q by Brent to 1e-12 in "
               "log q); 1e-5 admits an outward inflation of P up to 1e-6 relative with 9e-6 "
               "to spare; a floor of 1e-9 lambda_max(P) covers round-off in flat directions"),
    "lambda": (1e-6, "relative: both solvers reach ~1e-10 (Clarabel gap 1e-10; the fast "
               "backend is exact to round-off)"),
    "control": (1e-6, "relative to the optimal lambda: the bound is well determined even "
                "where u is not (Clarabel's z is good to ~sqrt(gap), its bound to ~gap)"),
    "bound": (1e-6, "relative to the recorded bound: same accuracy as lambda"),
    "stage": (1e-12, "relative to x'|Q|x + u'|R|u: the same sum in floating point, a few ulps"),
    "stage<=bound": (1e-8, "relative to the bound, plus 1e3 eps (a'Qa + stage): the bound is "
                     "lambda (to ~1e-10) plus a'Qa - b'Bt^-1 b, whose cancellation costs "
                     "~eps a'Qa"),
    "contained": (math.nan, "a flag, judged where round-off decides it: the interval of "
                  "(x-xhat)'P^-1(x-xhat) that eigenvalues known to 16 n eps lambda_max (P "
                  "scaled to unit diagonal) allow lies wholly below 1 - 1e-9 or above "
                  "1 + 1e-9 (the run's own slack); elsewhere either answer is accepted"),
    "summary": (1e-12, "relative: the same sums"),
}
_P_FLOOR = 1e-9
#: The outward allowance of the filter check, in units of the update's own rounding
#: (FilterRecompute.rounding, first order): the run's cover scales P by up to twice its
#: first-order bound, and the centre moves by as much as the innovation's rounding.
_ROUNDING_MARGIN = 4.0
_AXIS_INDEX = {"X": 0, "Y": 1, "Z": 2}
_BOUNDED = {"robust", "ofrmpc", "ofrmpc-qb"}


@dataclass
class Check:
    """One check over the run: rows checked, worst value and where, failures."""

    name: str
    tol: float
    checked: int = 0
    worst: float = 0.0
    worst_at: str = "-"
    failed: int = 0
    messages: list[str] = field(default_factory=list)
    note: str = ""

    def add(self, value: float, where: str, fail: bool, message: str = "") -> None:
        self.checked += 1
        v = value if math.isfinite(value) else math.inf
        if v > self.worst or self.worst_at == "-":
            self.worst, self.worst_at = v, where
        if fail:
            self.failed += 1
            if len(self.messages) < 5:
                self.messages.append(f"{where}: {message}" if message else where)

    @property
    def ok(self) -> bool:
        return self.failed == 0


@dataclass
class VerifyReport:
    """Every check's outcome; ``ok`` when none failed.

    Attributes
    ----------
    run_dir : str
        The run checked.
    rows : int
        Its table's rows.
    controller : str
        Its control law.
    settings : dict
        The run's settings the checks used (criterion, on_inconsistent, events, ...).
    checks : dict
        Check name -> its outcome (rows checked, worst disagreement and where, tolerance,
        failures).
    notes : list of str
        What was not checked, and why.
    info : dict
        Counts beside the checks (e.g. rows whose w left W).
    elapsed_s : float
        The wall time of the check, s.
    """

    run_dir: str = ""
    rows: int = 0
    controller: str = ""
    settings: dict[str, Any] = field(default_factory=dict)
    checks: dict[str, Check] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)
    elapsed_s: float = 0.0

    def check(self, name: str) -> Check:
        """The named check's outcome, created on first use with its tolerance.

        Parameters
        ----------
        name : str
            A check name of ``TOLERANCES``.

        Returns
        -------
        Check
            Its running outcome.
        """
        if name not in self.checks:
            self.checks[name] = Check(name, TOLERANCES[name][0])
        return self.checks[name]

    @property
    def ok(self) -> bool:
        """True when no check failed."""
        return all(c.ok for c in self.checks.values())

    @property
    def failures(self) -> list[str]:
        """Every failure message, as ``check: message``."""
        return [f"{c.name}: {m}" for c in self.checks.values() for m in c.messages]

    @property
    def filter_checked(self) -> int:
        """The number of filter updates recomputed."""
        return self.checks["filter"].checked if "filter" in self.checks else 0

    @property
    def lambda_checked(self) -> int:
        """The number of SDPs solved to check lambda."""
        return self.checks["lambda"].checked if "lambda" in self.checks else 0

    @property
    def worst_filter_rel(self) -> float:
        """The worst relative disagreement of the filter updates."""
        return self.checks["filter"].worst if "filter" in self.checks else 0.0

    @property
    def worst_lambda_rel(self) -> float:
        """The worst relative disagreement of lambda."""
        return self.checks["lambda"].worst if "lambda" in self.checks else 0.0

    def as_dict(self) -> dict[str, Any]:
        """The report as a JSON-ready dict (``verify --json``).

        Returns
        -------
        dict
            Every field, each check's outcome, and the first 20 failures.
        """
        return {
            "run_dir": self.run_dir, "rows": self.rows, "controller": self.controller,
            "settings": self.settings, "ok": self.ok, "elapsed_s": self.elapsed_s,
            "filter_checked": self.filter_checked, "lambda_checked": self.lambda_checked,
            "checks": {n: {"checked": c.checked, "worst": c.worst, "at": c.worst_at,
                           "tol": c.tol, "failed": c.failed, "messages": c.messages,
                           "note": c.note} for n, c in self.checks.items()},
            "notes": self.notes, "info": self.info, "failures": self.failures[:20],
        }


def _load(run_dir: Path) -> tuple[dict[str, Array], list[str], dict[str, Any]]:
    import pyarrow.parquet as pq

    if not run_dir.is_dir():
        raise InputError(f"run_dir: expected a directory written by `robq-sim run`, found "
                         f"{'a file' if run_dir.exists() else 'nothing'} at {run_dir}")
    tpath, spath = run_dir / "trajectory.parquet", run_dir / "summary.json"
    for p in (tpath, spath):
        if not p.is_file():
            raise InputError(f"run_dir: expected {p.name} in {run_dir}, found none")
    try:
        table = pq.read_table(tpath)
    except Exception as exc:  # pyarrow raises several types for a damaged file
        raise InputError(f"{tpath}: expected a Parquet table, found an unreadable file ({exc})") from exc
    try:
        summary = json.loads(spath.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{spath}: expected JSON, found an unreadable file ({exc})") from exc
    if not isinstance(summary, dict):
        raise InputError(f"{spath}: expected a JSON object, found {type(summary).__name__}")
    for key in ("axes", "controller", "filter", "dt"):
        if key not in summary:
            raise InputError(f"{spath}: expected the key {key!r}, found none")
    for key in ("axis", "k", "t", "lambda", "cost_bound", "stage_cost", "contained", "q"):
        if key not in table.column_names:
            raise InputError(f"{tpath}: expected the column {key!r}, found none")
    axis = [str(a) for a in table.column("axis").to_pylist()]
    cols = {c: np.asarray(table.column(c).to_numpy(zero_copy_only=False))
            for c in table.column_names if c != "axis"}
    return cols, axis, summary


def _axes(run_dir: Path, summary: dict[str, Any], cols: dict[str, Array], axis: list[str]
          ) -> tuple[list[str], dict[str, dict[str, Array]]]:
    """The summary's per-axis (A, B, C, Q, R), checked for shape, and the table's columns
    they need; InputError naming the file otherwise."""
    spath = run_dir / "summary.json"
    axes = summary["axes"]
    if not isinstance(axes, dict) or not axes:
        raise InputError(f"{spath}: axes: expected a table of axes, found {axes!r}")
    mats: dict[str, dict[str, Array]] = {}
    for nm, spec in axes.items():
        try:
            M = {k: np.array(spec[k], dtype=float) for k in ("A", "B", "C", "Q", "R")}
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{spath}: axes.{nm}: expected matrices A, B, C, Q, R, found {exc!r}") from exc
        n = M["A"].shape[0] if M["A"].ndim == 2 else -1
        m = M["B"].shape[1] if M["B"].ndim == 2 else -1
        shapes = {"A": (n, n), "B": (n, m), "Q": (n, n), "R": (m, m)}
        for k, shp in shapes.items():
            if n < 1 or m < 1 or M[k].shape != shp:
                raise InputError(f"{spath}: axes.{nm}.{k}: expected shape {shp}, found {M[k].shape}")
        if M["C"].ndim != 2 or M["C"].shape[1] != n:
            raise InputError(f"{spath}: axes.{nm}.C: expected shape (p, {n}), found {M['C'].shape}")
        p = M["C"].shape[0]
        need = ([f"x_{i}" for i in range(n)] + [f"xhat_{i}" for i in range(n)]
                + [f"y_{i}" for i in range(p)] + [f"u_{i}" for i in range(m)]
                + [f"{k}_{i}_{j}" for k, d in (("P", n), ("W", n), ("V", p))
                   for i in range(d) for j in range(d)])
        missing = [c for c in need if c not in cols]
        if missing:
            raise InputError(f"{run_dir / 'trajectory.parquet'}: expected the columns {missing[:4]} "
                             f"for axis {nm}, found none")
        mats[str(nm)] = M
    unknown = sorted(set(axis) - set(mats))
    if unknown:
        raise InputError(f"{run_dir / 'trajectory.parquet'}: axis: expected one of {sorted(mats)}, "
                         f"found {unknown}")
    return list(mats), mats


def _vec(cols: dict[str, Array], r: int, key: str, a: int) -> Array:
    return np.array([cols[f"{key}_{i}"][r] for i in range(a)], dtype=float)


def _vecs(cols: dict[str, Array], rows: Array, key: str, a: int) -> Array:
    """The columns key_0..key_{a-1} at ``rows``, stacked (R, a)."""
    return np.stack([np.asarray(cols[f"{key}_{i}"][rows], dtype=float) for i in range(a)], axis=1)


def _mats(cols: dict[str, Array], rows: Array, key: str, a: int) -> Array:
    """The columns key_i_j at ``rows``, stacked (R, a, a)."""
    return np.stack([_vecs(cols, rows, f"{key}_{i}", a) for i in range(a)], axis=1)


def _components(axis: str, n: int) -> list[tuple[int, int]]:
    """(world axis index, position state index) of each Cartesian axis a loop named
    ``axis`` holds: "X", "Y", "Z" (state 0), or a coupled loop named by its axes in state
    order ("XYZ", "XZ", ...: the default name of a scenario's [coupled] loop, whose state
    stacks the axes' [position, velocity]), n / len(axis) states each. Empty for any other
    name (no origin to move)."""
    if axis in _AXIS_INDEX:
        return [(_AXIS_INDEX[axis], 0)]
    if (not axis or len(set(axis)) != len(axis) or any(c not in _AXIS_INDEX for c in axis)
            or n % len(axis)):
        return []
    per = n // len(axis)
    return [(_AXIS_INDEX[c], i * per) for i, c in enumerate(axis)]


def _shifts(cols: dict[str, Array], r: Array, r1: Array, axis: str, n: int) -> Array:
    """The origin's move (R, n) between rows r and r1 (arm waypoints: setpoint_* in m ->
    mm), on each position state of the loop's axes (:func:`_components`)."""
    s = np.zeros((len(r), n))
    for j, i in _components(axis, n):
        if f"setpoint_{j}" in cols:
            sp = np.asarray(cols[f"setpoint_{j}"], dtype=float)
            s[:, i] = (sp[r1] - sp[r]) * 1000.0
    return s


def _filter_errors(xn: Array, Pn: Array, xt: Array, Pt: Array) -> tuple[Array, Array, Array]:
    """Per row (outward, inward, centre): the largest and the most negative eigenvalue of
    L^-1 (Pt - Pn) L^-T (relative errors of the recorded Pt in every direction) and the
    centre error in units of E(0, Pn), L L' = Pn + 1e-9 lambda_max I in the unit-diagonal
    scaling of Pn (so the measure is the same at any choice of units)."""
    R, n = xn.shape
    bad = ~(np.all(np.isfinite(Pt.reshape(R, -1)), axis=1) & np.all(np.isfinite(xt), axis=1)
            & np.all(np.isfinite(Pn.reshape(R, -1)), axis=1))
    diag = np.diagonal(Pn, axis1=1, axis2=2)
    D = np.where(diag > 0.0, np.sqrt(np.where(diag > 0.0, diag, 1.0)), 1.0)
    DD = D[:, :, None] * D[:, None, :]
    Pnt = np.where(bad[:, None, None], np.eye(n)[None], Pn / DD)
    Pnt = 0.5 * (Pnt + np.swapaxes(Pnt, 1, 2))
    wmax = np.maximum(np.linalg.eigvalsh(Pnt)[:, -1], 0.0)
    zero = wmax == 0.0
    wuse = np.where(zero, 1.0, wmax)
    L = np.linalg.cholesky(Pnt + (_P_FLOOR * wuse)[:, None, None] * np.eye(n)[None])
    Li = np.linalg.inv(L)
    dP = np.where(bad[:, None, None], 0.0, (Pt - Pn) / DD)
    E = Li @ dP @ np.swapaxes(Li, 1, 2)
    ev = np.linalg.eigvalsh(0.5 * (E + np.swapaxes(E, 1, 2)))
    dx = np.where(bad[:, None], 0.0, (xt - xn) / D)
    ex = np.linalg.norm(np.einsum("rij,rj->ri", Li, dx), axis=1)
    out = np.maximum(ev[:, -1], 0.0)
    inw = np.maximum(-ev[:, 0], 0.0)
    flat_bad = zero & (np.any((Pt != 0.0).reshape(R, -1), axis=1) | np.any(xt != xn, axis=1))
    for a in (out, inw, ex):
        a[bad | flat_bad] = np.inf
        a[zero & ~flat_bad & ~bad] = 0.0
    return out, inw, ex


def _add(chk: Check, values: Array, where: Any, fails: Array, message: Any) -> None:
    """Check.add over many rows: ``where(i)`` and ``message(i)`` are called only for the
    worst row and the first failures."""
    values = np.asarray(values, dtype=float)
    if not len(values):
        return
    v = np.where(np.isfinite(values), values, np.inf)
    i = int(np.argmax(v))
    if v[i] > chk.worst or chk.worst_at == "-":
        chk.worst, chk.worst_at = float(v[i]), where(i)
    chk.checked += len(values)
    bad = np.flatnonzero(fails)
    chk.failed += len(bad)
    for j in bad[:max(0, 5 - len(chk.messages))]:
        msg = message(int(j))
        chk.messages.append(f"{where(int(j))}: {msg}" if msg else where(int(j)))


#: The seed of the sample mode's draw (numpy's default_rng): the sample is the same on
#: every machine and every call.
SAMPLE_SEED = 0


def _sample(pairs: int, events: Array, n: int | None) -> Array:
    """A mask over a loop's update rows: all (n None or >= pairs), else n drawn without
    replacement by ``default_rng(SAMPLE_SEED)`` plus every flagged row and the first and
    last."""
    if n is None or n >= pairs:
        return np.ones(pairs, bool)
    mask = events.copy()
    mask[np.random.default_rng(SAMPLE_SEED).choice(pairs, size=n, replace=False)] = True
    mask[0] = mask[-1] = True
    return mask


def verify_run(run_dir: str | Path, *, max_lambda: int | None = None,
               progress: bool | None = None, sample: int | None = None) -> VerifyReport:
    """Recheck a run with independent code, under the run's own settings.

    Every filter update, lambda and the worst-case bound at the applied u, the recorded
    bounds, the stage costs, stage cost <= bound where x and w were in their sets, and
    ``contained`` (see the module docstring and docs/verify.md). A stored campaign is
    rechecked by :func:`robq_sim.verify.verify_campaign`.

    Parameters
    ----------
    run_dir : str or pathlib.Path
        A directory written by ``robq-sim run`` or :func:`robq_sim.run`.
    max_lambda : int, optional
        Solve the SDPs of the first N control rows only (None: all).
    progress : bool, optional
        A bar over the rows (None: on a terminal, see :mod:`robq_sim.progress`).
    sample : int, optional
        Recompute the filter and the SDPs on N update rows per loop, drawn by
        ``numpy.random.default_rng(SAMPLE_SEED)``, plus every row with a filter event or
        a recorded ``contained = False`` and each loop's first and last (None: every
        row). The table, containment, stage-cost and summary checks still see every row.

    Returns
    -------
    VerifyReport
        Every check's outcome.

    Raises
    ------
    InputError
        When ``run_dir`` is not a run directory or its files cannot be read.

    Examples
    --------
    >>> import tempfile
    >>> import robq_sim as rq
    >>> out = tempfile.mkdtemp() + "/ex2"
    >>> _ = rq.run("paper-example2", seed=7, out=out, figures=False)
    >>> rq.verify_run(out).ok
    True
    """
    t_start = time.perf_counter()
    run_dir = Path(run_dir)
    if sample is not None and sample < 1:
        raise InputError(f"sample: expected a whole number >= 1, found {sample!r}")
    cols, axis, summary = _load(run_dir)
    nrows = len(axis)
    controller = str(summary["controller"])
    criterion, policy = _filter_settings(run_dir, summary)
    events: dict[tuple[str, int], str] = {}
    for ev in summary.get("filter_events", []) or []:
        events[(str(ev.get("axis")), int(ev.get("k", -1)))] = str(ev.get("event", ""))
    dt = float(summary["dt"])
    rep = VerifyReport(run_dir=str(run_dir), rows=nrows, controller=controller,
                       settings={"criterion": criterion, "on_inconsistent": policy,
                                 "events": len(events), "plant": summary.get("plant")})
    names, mats = _axes(run_dir, summary, cols, axis)
    kcol, axis_arr = _check_table(rep, cols, axis, names, dt)
    _open_checks(rep, controller)
    tally = _Tally()
    bar = progress_bar(nrows, "verify", "row", enabled=progress)
    for name in names:
        _check_loop(rep, cols, kcol, axis_arr, name, mats[name], events, str(criterion),
                    str(policy), max_lambda, sample, tally, bar)
    _solve_pending(tally)
    bar.close()
    for (name, k), ev in sorted(events.items()):
        rep.checks["events"].add(1.0, f"axis {name} k={k}", True,
                                 f"summary lists event {ev!r} with no matching update row")
    rep.checks["contained"].note += f"{tally.undecided} rows"
    rep.checks["stage<=bound"].note += f"{tally.premise_failed} rows (x outside the set or w outside W)"
    _check_summary(rep, cols, axis, names, mats, summary)
    if tally.subopt and controller != "robust":
        rep.info["bound_suboptimality_of_u_max"] = float(np.max(tally.subopt))
    _coverage_notes(rep, cols, tally, len(names), sample)
    rep.elapsed_s = time.perf_counter() - t_start
    return rep


def _filter_settings(run_dir: Path, summary: dict[str, Any]) -> tuple[Any, Any]:
    """The summary's filter criterion and on_inconsistent policy, checked."""
    filt = summary["filter"] if isinstance(summary["filter"], dict) else {}
    criterion = filt.get("criterion")
    policy = filt.get("on_inconsistent")
    if criterion not in ("volume", "trace") or policy not in ("raise", "skip", "inflate"):
        raise InputError(f"{run_dir / 'summary.json'}: filter: expected a criterion 'volume' or "
                         f"'trace' and on_inconsistent 'raise', 'skip' or 'inflate', found {filt!r}")
    return criterion, policy


def _check_table(rep: VerifyReport, cols: dict[str, Array], axis: list[str], names: list[str],
                 dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The ``table`` check (row order, k, axis, t = k dt); returns the k column and the axis
    column as arrays."""
    nrows = len(axis)
    tab = rep.check("table")
    kcol = cols["k"].astype(np.int64)
    nn = max(len(names), 1)
    ridx = np.arange(nrows)
    want_k = ridx // nn
    axis_arr = np.asarray(axis, dtype=object)
    want_axis = np.asarray([names[r % nn] if names else "?" for r in range(nrows)], dtype=object)
    tcol = np.asarray(cols["t"], dtype=float)
    t_bad = ~(np.abs(tcol - kcol * dt) <= np.maximum(1e-12 * np.maximum(np.abs(tcol), np.abs(kcol * dt)),
                                                      1e-12 * dt))
    bad = (kcol != want_k) | (axis_arr != want_axis) | t_bad
    _add(tab, bad.astype(float), lambda i: f"row {i}", bad,
         lambda i: (f"expected axis {want_axis[i]} k={want_k[i]} t={want_k[i] * dt:.6g}, found axis "
                    f"{axis[i]} k={kcol[i]} t={float(cols['t'][i]):.6g}"))
    if nrows % nn:
        tab.add(1.0, "end", True, f"{nrows} rows is not a whole number of steps of {len(names)} axes")
    return kcol, axis_arr


def _open_checks(rep: VerifyReport, controller: str) -> None:
    """The checks the controller's rows get, in the report's order, with their notes."""
    bounded = controller in _BOUNDED
    for chk in ("filter", "events", "stage", "stage<=bound", "contained", "summary"):
        rep.check(chk)
    if controller == "robust":
        for chk in ("lambda", "control", "bound"):
            rep.check(chk)
    elif bounded:
        rep.check("bound")
        rep.notes.append(f"{controller}: its lambda column is the MPC's gamma, not recomputed; "
                         "its cost_bound is checked against the bound at its applied u")
    else:
        rep.notes.append(f"{controller}: records no bound; checked: the filter, containment, the "
                         "stage cost, and stage cost <= the worst-case bound of its applied u "
                         "(computed here)")
    rep.checks["contained"].note = "undecided rows accepted either way: "
    rep.checks["stage<=bound"].note = "rows whose premises fail are not judged: "


def _solve_pending(tally: _Tally) -> None:
    """Every loop's SDPs in one batched solve, then each loop's SDP checks."""
    if tally.pending:
        from robq_sim.verify.bounds import solve_bounds

        jobs = [j for ju, jo, _ in tally.pending for j in (ju, jo)]
        solved = solve_bounds(jobs)
        for i, (_, _, finish) in enumerate(tally.pending):
            finish(solved[2 * i], solved[2 * i + 1])


def _coverage_notes(rep: VerifyReport, cols: dict[str, Array], tally: _Tally, loops: int,
                    sample: int | None) -> None:
    """The rows the SDPs and the filter were recomputed on, as info and a note where fewer
    than all."""
    ctrl_rows = int(np.sum(np.isfinite(cols["u_0"]))) if "u_0" in cols else 0
    sdp_rows, sampled_rows, update_rows = tally.sdp_rows, tally.sampled_rows, tally.update_rows
    rep.info["sdp_rows"] = sdp_rows
    rep.info["control_rows"] = ctrl_rows
    if sample is not None and sampled_rows < update_rows:
        rep.info["sampled_rows"] = sampled_rows
        rep.notes.append(f"sampled: the filter and the SDPs recomputed on {sampled_rows} of "
                         f"{update_rows} update rows (--sample {sample}: drawn by "
                         f"numpy.random.default_rng({SAMPLE_SEED}), plus every row with a filter "
                         "event or contained = False, and each loop's first and last)")
    elif sdp_rows < ctrl_rows - loops:
        rep.notes.append(f"SDPs solved on the first {sdp_rows} of {ctrl_rows} control rows "
                         f"(--max-lambda)")


def _filter_batch(xh: Array, P: Array, u: Array, A: Array, B: Array, C: Array, W: Array, V: Array,
                  y: Array, criterion: str, skip: Array) -> Any:
    """recompute_filter_updates over the rows; where LAPACK refuses the batch, row by row,
    a row it still refuses giving NaN (a filter failure naming the row, not a crash)."""
    from robq_sim.verify.filter_model import FilterRecompute, recompute_filter_updates

    try:
        return recompute_filter_updates(xh, P, u, A, B, C, W, V, y, criterion, skip=skip)
    except np.linalg.LinAlgError:
        pass
    R, n = xh.shape
    xs, Ps = np.full((R, n), np.nan), np.full((R, n, n), np.nan)
    ps, qs, bs, rs = (np.full(R, np.nan) for _ in range(4))
    for i in range(R):
        try:
            one = recompute_filter_updates(xh[i:i + 1], P[i:i + 1], u[i:i + 1], A, B, C, W[i:i + 1],
                                           V[i:i + 1], y[i:i + 1], criterion, skip=skip[i:i + 1])
        except np.linalg.LinAlgError:
            continue
        xs[i], Ps[i] = one.xhat[0], one.P[0]
        ps[i], qs[i], bs[i], rs[i] = (np.asarray(v)[0] for v in (one.p, one.q, one.beta_min, one.rounding))
    return FilterRecompute(xs, Ps, ps, qs, bs, rs)


@dataclass
class _Tally:
    """Counts over the loops of one verify pass."""

    sdp_rows: int = 0
    undecided: int = 0
    premise_failed: int = 0
    sampled_rows: int = 0
    update_rows: int = 0
    subopt: list[float] = field(default_factory=list)
    #: per loop: the two SDP jobs and the checks to run once they are solved
    pending: list[Any] = field(default_factory=list)


@dataclass
class _Loop:
    """One loop's rows of the table and its model: what every check of the loop reads."""

    name: str
    rows: Array
    ks: Array
    X: Array
    XH: Array
    U: Array
    P: Array
    W: Array
    M: dict[str, Array]

    def at(self, i: int) -> str:
        """Where row i of the loop is, as a check names it."""
        return f"axis {self.name} k={int(self.ks[i])}"


def _check_loop(rep: VerifyReport, cols: dict[str, Array], kcol: Array, axis_arr: Array, name: str,
                M: dict[str, Array], events: dict[tuple[str, int], str], criterion: str, policy: str,
                max_lambda: int | None, sample: int | None, tally: _Tally, bar: Any) -> None:
    """Every check of one loop (the rows of axis ``name``), batched over its rows."""
    from robq_sim.verify.bounds import multiplier_data

    A, B, C, Q, R = (M[k] for k in ("A", "B", "C", "Q", "R"))
    n, m, p = A.shape[0], B.shape[1], C.shape[0]
    rows = np.flatnonzero(axis_arr == name)
    if not len(rows):
        return
    L = _Loop(name, rows, kcol[rows], _vecs(cols, rows, "x", n), _vecs(cols, rows, "xhat", n),
              _vecs(cols, rows, "u", m), _mats(cols, rows, "P", n), _mats(cols, rows, "W", n), M)
    mh_lo, cont = _check_containment(rep, cols, L, tally)
    # ---- the update rows: row i -> row i + 1 of this loop, where u(i) is finite
    i0 = np.flatnonzero(np.all(np.isfinite(L.U[:-1]), axis=1))
    i1 = i0 + 1
    bar.update(len(rows))
    if not len(i0):
        return
    shift = _shifts(cols, rows[i0], rows[i1], name, n)
    x1_old = L.X[i1] + shift
    _check_stage(rep, cols, L, i0, x1_old)
    # ---- events of the update rows, and the sample
    evs = [events.pop((name, int(L.ks[j]) + 1), "") for j in i1 - 1]
    flagged = np.array([bool(e) for e in evs]) | ~cont[i1] | ~cont[i0]
    sel = np.flatnonzero(_sample(len(i0), flagged, sample))
    tally.update_rows += len(i0)
    tally.sampled_rows += len(sel)
    _check_updates(rep, cols, L, i0, sel, shift, evs, criterion, policy, p)
    # ---- bounds at the applied u (the first max_lambda rows overall)
    if max_lambda is not None:
        sel_s = sel[:max(0, max_lambda - tally.sdp_rows)]
    else:
        sel_s = sel
    if not len(sel_s):
        return
    tally.sdp_rows += len(sel_s)
    a_s = i0[sel_s]
    XH, P, W, U = L.XH, L.P, L.W, L.U
    job_u = multiplier_data(XH[a_s], P[a_s], W[a_s], A, B, Q, R, U[a_s])
    job_o = multiplier_data(XH[a_s], P[a_s], W[a_s], A, B, Q, R)

    def finish(solved_u: tuple[Array, Array, Array], solved_o: tuple[Array, Array, Array]) -> None:
        """The SDP checks of this loop, once every loop's SDPs are solved together."""
        _check_bounds(rep, cols, L, tally, i0[sel_s], x1_old[sel_s], mh_lo,
                      (job_u, solved_u), (job_o, solved_o))

    tally.pending.append((job_u, job_o, finish))


def _check_containment(rep: VerifyReport, cols: dict[str, Array], L: _Loop,
                       tally: _Tally) -> tuple[Array, Array]:
    """The ``contained`` check on every row of the loop; returns the lower end of each
    row's (x-xhat)'P^-1(x-xhat) interval and the recorded flags."""
    from robq_sim.verify.geometry import mahalanobis_batch, verdicts

    mh_m, mh_lo, mh_hi = mahalanobis_batch(L.X - L.XH, L.P)
    ver = verdicts(mh_lo, mh_hi)
    cont = np.asarray(cols["contained"][L.rows]).astype(bool)
    tally.undecided += int(np.sum(ver < 0))
    wrong = (ver >= 0) & ((ver == 1) != cont)
    _add(rep.checks["contained"], wrong.astype(float), L.at, wrong,
         lambda i, c=cont, m_=mh_m, lo=mh_lo, hi=mh_hi: (
             f"recorded contained={bool(c[i])}, (x-xhat)'P^-1(x-xhat) = {m_[i]:.9g} "
             f"(in [{lo[i]:.9g}, {hi[i]:.9g}])"))
    return mh_lo, cont


def _check_stage(rep: VerifyReport, cols: dict[str, Array], L: _Loop, i0: Array, x1_old: Array) -> None:
    """The ``stage`` check: the recorded stage cost, in row k's frame (the one its bound covers)."""
    Q, R = L.M["Q"], L.M["R"]
    u0 = L.U[i0]
    st_rec = np.asarray(cols["stage_cost"][L.rows[i0]], dtype=float)
    st = np.einsum("ri,ij,rj->r", x1_old, Q, x1_old) + np.einsum("ri,ij,rj->r", u0, R, u0)
    sc = (np.einsum("ri,ij,rj->r", np.abs(x1_old), np.abs(Q), np.abs(x1_old))
          + np.einsum("ri,ij,rj->r", np.abs(u0), np.abs(R), np.abs(u0)))
    e_st = np.abs(st_rec - st) / np.maximum(sc, 1e-300)
    _add(rep.checks["stage"], e_st, lambda i: L.at(int(i0[i])), ~(e_st <= TOLERANCES["stage"][0]),
         lambda i: f"recorded {st_rec[i]:.12g}, x(k+1)'Qx(k+1) + u'Ru = {st[i]:.12g}")


def _check_updates(rep: VerifyReport, cols: dict[str, Array], L: _Loop, i0: Array, sel: Array,
                   shift: Array, evs: list[str], criterion: str, policy: str, p: int) -> None:
    """The ``events`` and ``filter`` checks on the sampled update rows ``sel``."""
    A, B, C = L.M["A"], L.M["B"], L.M["C"]
    i1 = i0 + 1
    Y = _vecs(cols, L.rows[i1[sel]], "y", p)
    V = _mats(cols, L.rows[i1[sel]], "V", p)
    Cs = np.einsum("ij,rj->ri", C, shift[sel])
    skip, vfac, ev_ok, ev_msg = _recorded_events(L, i0, sel, evs, V, Y + Cs, criterion, policy)
    # ---- filter update, batched (in the old frame: undo the shift on y, apply it after)
    a_sel = i0[sel]
    fr = _filter_batch(L.XH[a_sel], L.P[a_sel], L.U[a_sel], A, B, C, L.W[a_sel],
                       V * vfac[:, None, None], Y + Cs, criterion, skip)
    qrec = np.asarray(cols["q"][L.rows[i1[sel]]], dtype=float)
    _judge_consistency(np.asarray(fr.beta_min), skip, qrec, [evs[j] for j in sel], ev_ok, ev_msg)

    def at1(jj: int) -> str:
        return L.at(int(i1[sel[jj]]))

    _add(rep.checks["events"], (~ev_ok).astype(float), at1, ~ev_ok, lambda jj: ev_msg[jj])
    out, inw, ex = _filter_errors(fr.xhat - shift[sel], fr.P, L.XH[i1[sel]], L.P[i1[sel]])
    allow = _ROUNDING_MARGIN * np.asarray(fr.rounding, dtype=float)
    tol_f = TOLERANCES["filter"][0]
    ef = np.maximum(inw, np.maximum(np.maximum(out, ex) - allow, 0.0))
    _add(rep.checks["filter"], ef, at1, ~(ef <= tol_f),
         lambda jj: (f"recomputed update ({criterion}{', ' + evs[sel[jj]] if evs[sel[jj]] else ''}) "
                     f"differs by {max(out[jj], inw[jj], ex[jj]):.3g} (outward {out[jj]:.3g}, inward "
                     f"{inw[jj]:.3g}, centre {ex[jj]:.3g}; rounding allowance {allow[jj]:.3g})"))


def _recorded_events(L: _Loop, i0: Array, sel: Array, evs: list[str], V: Array, Y_old: Array,
                     criterion: str, policy: str) -> tuple[Array, Array, Array, list[str]]:
    """Each sampled update's recorded event against the policy: returns the rows to skip,
    the factor on V of each row, whether its event is allowed so far, and why not."""
    skip = np.zeros(len(sel), bool)
    vfac = np.ones(len(sel))
    ev_ok = np.ones(len(sel), bool)
    ev_msg = [""] * len(sel)
    for jj, j in enumerate(sel):
        ev = evs[j]
        if not ev:
            continue
        if policy == "raise":
            ev_ok[jj], ev_msg[jj] = False, f"event {ev!r} under on_inconsistent = 'raise'"
        if ev == "skipped":
            skip[jj] = True
            if policy != "skip":
                ev_ok[jj], ev_msg[jj] = False, f"event 'skipped' under on_inconsistent = {policy!r}"
        elif ev.startswith("inflated:"):
            _inflated_event(L, int(i0[j]), jj, ev, V, Y_old, criterion, policy, vfac, ev_ok, ev_msg)
        else:
            ev_ok[jj], ev_msg[jj] = False, f"unknown event {ev!r}"
    return skip, vfac, ev_ok, ev_msg


def _inflated_event(L: _Loop, a: int, jj: int, ev: str, V: Array, Y_old: Array, criterion: str,
                    policy: str, vfac: Array, ev_ok: Array, ev_msg: list[str]) -> None:
    """An ``inflated:<factor>`` event of update row ``a`` (sampled row ``jj``): the policy, the
    factor a power INFLATE_FACTOR^j (j >= 1), and V x factor / INFLATE_FACTOR still
    inconsistent; sets the row's factor on V where the event reads right."""
    from robq_sim.estimation.setmembership import INFLATE_FACTOR
    from robq_sim.verify.filter_model import recompute_filter_updates

    if policy != "inflate":
        ev_ok[jj], ev_msg[jj] = False, f"event {ev!r} under on_inconsistent = {policy!r}"
    try:
        f = float(ev.split(":", 1)[1])
    except ValueError:
        f = math.nan
    jexp = round(math.log(f) / math.log(INFLATE_FACTOR)) if f > 0 else 0
    factor = INFLATE_FACTOR ** jexp
    if not (jexp >= 1 and math.isclose(f, factor, rel_tol=1e-5)):
        ev_ok[jj], ev_msg[jj] = False, f"event {ev!r}: expected a factor {INFLATE_FACTOR}^j, j >= 1"
        return
    A, B, C = L.M["A"], L.M["B"], L.M["C"]
    prev = recompute_filter_updates(
        L.XH[a:a + 1], L.P[a:a + 1], L.U[a:a + 1], A, B, C, L.W[a:a + 1],
        V[jj:jj + 1] * (factor / INFLATE_FACTOR), Y_old[jj:jj + 1],
        criterion, skip=np.array([True]))
    bm = float(np.asarray(prev.beta_min)[0])
    if bm > 1e-9:
        ev_ok[jj], ev_msg[jj] = False, (f"event {ev!r}: V x {factor / INFLATE_FACTOR:.6g} "
                                        f"was already consistent (min beta {bm:.3g})")
    vfac[jj] = factor


def _judge_consistency(bmin: Array, skip: Array, qrec: Array, evs_sel: list[str], ev_ok: Array,
                       ev_msg: list[str]) -> None:
    """The recomputed consistency (min beta) of each update whose event is allowed: a skip
    where the measurement was consistent, an inconsistent one not skipped or inflated
    enough, or a skip with q != 0 fails the row."""
    consistent = bmin > 0.0
    near = np.abs(bmin) <= 1e-9
    for jj in np.flatnonzero(ev_ok).tolist():
        if skip[jj] and consistent[jj] and not near[jj]:
            ev_ok[jj], ev_msg[jj] = False, f"skipped a consistent measurement (min beta {bmin[jj]:.3g})"
        elif not skip[jj] and not consistent[jj] and not near[jj]:
            ev_ok[jj], ev_msg[jj] = False, (
                f"measurement inconsistent (min beta {bmin[jj]:.3g}) but "
                f"{'V inflated too little' if evs_sel[jj] else 'no event recorded'}")
        elif skip[jj] and qrec[jj] != 0.0:
            ev_ok[jj], ev_msg[jj] = False, f"skipped but q = {qrec[jj]:.3g} (expected 0)"


def _check_bounds(rep: VerifyReport, cols: dict[str, Array], L: _Loop, tally: _Tally, a_s: Array,
                  x1_s: Array, mh_lo: Array, job_u: tuple[Any, Any], job_o: tuple[Any, Any]) -> None:
    """The ``lambda``, ``control``, ``bound`` and ``stage<=bound`` checks of the update rows
    ``a_s`` (their x(k+1) in row k's frame ``x1_s``), from the solved SDPs (job, solution)
    at the applied u and at the optimum."""
    from robq_sim.verify.bounds import finish_bounds

    A, B, Q, R = (L.M[k] for k in ("A", "B", "Q", "R"))
    XH, P, W, U = L.XH[a_s], L.P[a_s], L.W[a_s], L.U[a_s]
    bu = finish_bounds(job_u[0], job_u[1], XH, P, W, A, B, Q, R, U)
    opt = finish_bounds(job_o[0], job_o[1], XH, P, W, A, B, Q, R)

    def at0(jj: int) -> str:
        return L.at(int(a_s[jj]))

    solved = np.isfinite(bu.bound) & np.isfinite(opt.bound)
    if not np.all(solved):
        _unsolved(rep, at0, solved)
    g = np.flatnonzero(solved)
    bub, obb, obl = bu.bound[g], opt.bound[g], opt.lam[g]
    denom = np.maximum(np.maximum(np.abs(obl), 1e-12 * (np.abs(obb) + np.abs(bub))), 1e-300)
    sub = (bub - obb) / denom
    tally.subopt.extend(sub.tolist())
    rs = L.rows[a_s[g]]
    cb = np.asarray(cols["cost_bound"][rs], dtype=float)

    def atg(jj: int) -> str:
        return at0(int(g[jj]))

    bounded = rep.controller in _BOUNDED
    if rep.controller == "robust":
        _check_lambda_control(rep, cols, rs, atg, bub, obb, obl, sub)
    if bounded:
        e_b = np.abs(bub - cb) / np.maximum(np.abs(cb), 1e-300)
        _add(rep.checks["bound"], e_b, atg, ~(e_b <= TOLERANCES["bound"][0]),
             lambda jj: (f"recorded cost_bound {cb[jj]:.10g}, the bound at the applied u "
                         f"is {bub[jj]:.10g}"))
    bnd = cb if bounded else bub
    _check_stage_below_bound(rep, L, tally, a_s[g], x1_s[g], mh_lo, bnd, atg)


def _unsolved(rep: VerifyReport, at0: Any, solved: Array) -> None:
    """Rows whose independent SDPs did not solve fail each SDP check the report has."""
    unsolved = np.flatnonzero(~solved)
    for chk in ("control", "bound", "stage<=bound"):
        if chk in rep.checks:
            _add(rep.checks[chk], np.full(len(unsolved), np.inf),
                 lambda jj: at0(int(unsolved[jj])),
                 np.ones(int(np.sum(~solved)), bool),
                 lambda jj: "no independent SDP solved to optimality")


def _check_lambda_control(rep: VerifyReport, cols: dict[str, Array], rs: Array, atg: Any, bub: Array,
                          obb: Array, obl: Array, sub: Array) -> None:
    """The robust law's ``lambda`` (recorded against the optimum) and ``control`` (the
    bound at its applied u against the optimal one) checks."""
    lam_rec = np.asarray(cols["lambda"][rs], dtype=float)
    e_l = np.abs(lam_rec - obl) / np.maximum(np.abs(obl), 1e-300)
    _add(rep.checks["lambda"], e_l, atg, ~(e_l <= TOLERANCES["lambda"][0]),
         lambda jj: f"recorded lambda {lam_rec[jj]:.10g}, recomputed {obl[jj]:.10g}")
    _add(rep.checks["control"], np.abs(sub), atg, ~(np.abs(sub) <= TOLERANCES["control"][0]),
         lambda jj: (f"the bound at the applied u is {bub[jj]:.10g}, the optimum {obb[jj]:.10g} "
                     f"(suboptimality {sub[jj]:.3g} of lambda)" if sub[jj] > 0 else
                     f"the bound at the applied u {bub[jj]:.10g} is below the optimum "
                     f"{obb[jj]:.10g}: the recomputations disagree"))


def _check_stage_below_bound(rep: VerifyReport, L: _Loop, tally: _Tally, ag: Array, x1g: Array,
                             mh_lo: Array, bnd: Array, atg: Any) -> None:
    """The ``stage<=bound`` check: the bound holds on the rows where its premises do (x(k)
    in the set and w(k) in E(0, W(k)), to round-off)."""
    from robq_sim.verify.geometry import mahalanobis_batch

    A, B, Q, R = (L.M[k] for k in ("A", "B", "Q", "R"))
    X, XH, U, W = L.X, L.XH, L.U, L.W
    Ax, Bu = X[ag] @ A.T, U[ag] @ B.T
    wk = x1g - Ax - Bu
    st_old = np.einsum("ri,ij,rj->r", x1g, Q, x1g) + np.einsum("ri,ij,rj->r", U[ag], R, U[ag])
    w_err = 8.0 * _EPS * (np.max(np.abs(x1g), axis=1) + np.max(np.abs(Ax), axis=1)
                          + np.max(np.abs(Bu), axis=1))
    _, mw_lo, _ = mahalanobis_batch(wk, W[ag], w_err)
    premises = (mh_lo[ag] <= 1.0 + CONTAINED_SLACK) & (mw_lo <= 1.0 + CONTAINED_SLACK)
    ah = XH[ag] @ A.T
    tol = (TOLERANCES["stage<=bound"][0] * np.abs(bnd)
           + 1e3 * _EPS * (np.einsum("ri,ij,rj->r", ah, Q, ah) + np.abs(st_old)))
    excess = (st_old - bnd) / np.maximum(np.abs(bnd), 1e-300)
    pm = np.flatnonzero(premises)
    _add(rep.checks["stage<=bound"], excess[pm], lambda jj: atg(int(pm[jj])),
         ~(st_old[pm] <= bnd[pm] + tol[pm]),
         lambda jj: f"stage cost {st_old[pm[jj]]:.10g} > bound {bnd[pm[jj]]:.10g}")
    tally.premise_failed += int(np.sum(~premises))


def _check_summary(rep: VerifyReport, cols: dict[str, Array], axis: list[str], names: list[str],
                   mats: dict[str, dict[str, Array]], summary: dict[str, Any]) -> None:
    chk = rep.checks["summary"]
    ax = np.asarray(axis)
    if "J_o" in summary and isinstance(summary["J_o"], (int, float)) and len(ax):
        J = 0.0
        for nm in names:
            sel = np.flatnonzero(ax == nm)
            if not len(sel):
                continue
            n = mats[nm]["A"].shape[0]
            r0 = sel[cols["k"][sel] == 0]
            x0 = _vec(cols, int(r0[0]) if len(r0) else int(sel[0]), "x", n)
            J += float(x0 @ mats[nm]["Q"] @ x0) + float(np.nansum(cols["stage_cost"][sel]))
        e = abs(J - float(summary["J_o"])) / max(abs(J), 1e-300)
        chk.add(e, "J_o", not e <= TOLERANCES["summary"][0], f"summary {summary['J_o']!r}, table {J!r}")
    if "containment_rate" in summary and isinstance(summary["containment_rate"], (int, float)) and len(ax):
        rate = float(np.mean(cols["contained"].astype(bool)))
        e = abs(rate - float(summary["containment_rate"]))
        chk.add(e, "containment_rate", not e <= TOLERANCES["summary"][0],
                f"summary {summary['containment_rate']!r}, table {rate!r}")


def format_report(rep: VerifyReport) -> str:
    """The report as text.

    Parameters
    ----------
    rep : VerifyReport
        The report.

    Returns
    -------
    str
        One line per check (rows, worst, where, tolerance, result), the notes, then a
        one-line summary.
    """
    head = (f"verify {rep.run_dir}: campaign store, {rep.settings.get('runs')} runs, {rep.rows} "
            "step rows" if rep.settings.get("campaign") else
            f"verify {rep.run_dir}: controller {rep.controller}, {rep.rows} rows, filter "
            f"criterion {rep.settings.get('criterion')}, on_inconsistent "
            f"{rep.settings.get('on_inconsistent')}, {rep.settings.get('events')} filter events")
    lines = [head,
             f"  {'check':<13}{'rows':>7}  {'worst':>10}  {'at':<18}{'tol':>8}  result"]
    for c in rep.checks.values():
        tol = "exact" if c.name in ("table", "events", "contained") else f"{c.tol:.0e}"
        worst = "-" if c.checked == 0 else f"{c.worst:.3g}"
        res = "ok" if c.ok else f"FAIL ({c.failed})"
        lines.append(f"  {c.name:<13}{c.checked:>7}  {worst:>10}  {c.worst_at:<18}{tol:>8}  {res}"
                     + (f"  [{c.note}]" if c.note else ""))
        lines.extend(f"      {m}" for m in c.messages)
    lines.extend(f"  note: {s}" for s in rep.notes)
    for key, val in rep.info.items():
        lines.append(f"  info: {key} = {val:.4g}" if isinstance(val, float) else f"  info: {key} = {val}")
    bad = [c for c in rep.checks.values() if not c.ok]
    if bad:
        lines.append("verify: FAILED: " + "; ".join(
            f"{c.name} on {c.failed} row(s), worst {c.worst:.3g} at {c.worst_at}" for c in bad))
    else:
        lines.append(f"verify: OK: {len(rep.checks)} checks passed on {rep.rows} rows "
                     f"({rep.info.get('sdp_rows', 0)} with SDPs) in {rep.elapsed_s:.1f} s")
    return "\n".join(lines)
