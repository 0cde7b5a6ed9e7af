"""Scenario files (TOML): the shipped ``paper-example1``, ``paper-example2`` and ``arm``,
or a user's own path; loaded into a validated :class:`Scenario`.

Minimal linear scenario (every other key is optional)::

    steps = 30
    dt = 0.01                      # s
    [system]                       # discrete time unless continuous = true
    A = [[...]]  B = [[...]]  C = [[...]]
    [cost]
    Q = [[...]]  R = [[...]]
    [bounds]
    W = [[...]]  V = [[...]]       # constant bounds
    [initial]
    xhat = [...]  P = [[...]]

Optional: ``name``, ``description``, ``plant = "linear" | "arm"``; in ``[system]``
``continuous = true`` with ``discretisation = "euler" | "zoh"`` (A, B are then the
continuous-time matrices); ``[noise] model``; ``[filter] criterion``
(``"volume"``/``"trace"``) and ``on_inconsistent`` (``"raise"``/``"skip"``/``"inflate"``).

Several independent linear systems, one loop each (the table's ``axis`` names them):
``[systems.NAME]`` tables with the keys of ``[system]`` instead of ``[system]``; they share
``[cost]``, ``[bounds]`` and ``[initial]``, so their (n, m, p) must agree.

Time-varying bounds: instead of a matrix, a bound may be an inline table
``{ form = "atan-squared", scale = s, matrix = M }`` meaning (s * atan k)^2 M (the
paper's Example 1), or ``{ form = "sequence", values = [M0, M1, ...] }`` giving M_k,
the last one repeated after the list ends.

Arm scenarios (``plant = "arm"``) replace ``[system]`` by ``[axes]`` (per-axis (a, b)
of x'' = a (u - x) - b x' and a ``discretisation``), take V from the laser tracker
(``V = "tracker"``; a per-axis ``W`` in ``[axes].X = { a, b, W }`` replaces ``[bounds].W`` for
that axis) and add an ``[arm]`` table that the scenario builder (``build.py``) reads for the arm
plant and its task (a setpoint, or ``waypoints_mm``).

A coupled design (one loop over every axis: one filter, one controller) is a ``[coupled]``
table beside the per-axis ones, which still describe the plant and the initial set the
true x(0) is drawn from::

    [coupled]                      # state [x_1, v_1, x_2, v_2, ...]: the axes' in order
    A = [[...]]  B = [[...]]       # (n, n), (n, m); n, m the sums over the axes
    W = [[...]]                    # (n, n) or a time-varying form, as [bounds].W

Optional there: ``C`` (default: the block diagonal of the axes' C), ``Q``, ``R`` (default:
the block diagonal of [cost]'s), ``xhat`` (default: the axes' stacked) and ``P`` (default:
q x the block diagonal of the axes' P for q axes: the smallest such multiple containing
every x(0) the per-axis sets allow, since a point of the product of q ellipsoids has
sum_i (x_i - c_i)' P_i^-1 (x_i - c_i) <= q), ``name`` (default: the axis names joined, "XYZ").

Values: numbers are TOML integers or floats, never strings ("0.01" is refused) nor
booleans (``true`` in a matrix is refused); a matrix is a list of rows, a vector a flat list
(a column ``[[1], [2]]`` is refused); a number stands for a 1 x 1 matrix or a length-1
vector (``R = 0.1`` when m = 1). ``name`` and ``description`` are strings. ``steps`` is at
most :data:`MAX_STEPS`. Q, R, W, V, P are symmetric and positive semidefinite to what double
precision resolves (a negative eigenvalue beyond the round-off 2 n eps ||S||_2 is refused);
R and V are positive definite (for V's form ``atan-squared``, its ``matrix``: V(k) for
k >= 1, the steps that fuse a reading). Arrays nest at most as deep as a matrix.

Size (over 500 lines, on purpose): the file format's one validating parser (the schema
in its docstring, every key checked with an error naming it); plants and tasks are built
in :mod:`robq_sim.scenarios.build`, overrides in :mod:`robq_sim.scenarios.overrides`.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from robq_sim.arrays import Array
from robq_sim.checks import as_matrix, as_psd, as_scalar, as_vector
from robq_sim.errors import ConfigError, InputError
from robq_sim.estimation.setmembership import InconsistencyPolicy
from robq_sim.noise import NOISE_MODELS
from robq_sim.scenarios.keys import table_keys
from robq_sim.scenarios.toml_text import read_toml_text
from robq_sim.systems import DISCRETISATIONS, DiscreteSystem, discretise, second_order_axis

__all__ = [
    "MAX_ENTRY",
    "MAX_STEPS",
    "AxisSpec",
    "Scenario",
    "Schedule",
    "builtin_scenarios",
    "check_range",
    "load_scenario",
    "parse_scenario",
    "read_toml_text",
]


_TOP_KEYS = table_keys("")
_TABLE_KEYS = {t: table_keys(t) for t in ("system", "cost", "bounds", "initial", "noise", "filter")}


@dataclass(frozen=True)
class Schedule:
    """A matrix that may vary with the step k: ``schedule(k) -> (d, d)``.

    Attributes
    ----------
    form : {"constant", "atan-squared", "sequence"}
        Constant; (scale atan k)^2 M (the paper's Example 1); or the listed matrices, the last
        one held after the list ends.
    values : tuple of ndarray
        The matrices (d, d): one for "constant" and "atan-squared", the list for "sequence".
    scale : float
        The "atan-squared" scale (1.0 otherwise).
    spec : object
        The value as the scenario file gave it (for the summary; not compared).
    """

    form: str
    values: tuple[Array, ...]
    scale: float = 1.0
    spec: Any = field(default=None, compare=False, repr=False)

    def __call__(self, k: int) -> Array:
        if self.form == "constant":
            return self.values[0]
        if self.form == "atan-squared":
            return (self.scale * math.atan(k)) ** 2 * self.values[0]
        return self.values[min(k, len(self.values) - 1)]

    @property
    def dim(self) -> int:
        """The matrices' dimension d."""
        return int(self.values[0].shape[0])

    @classmethod
    def constant(cls, M: Array) -> Schedule:
        """A constant schedule.

        Parameters
        ----------
        M : ndarray
            The matrix (d, d).

        Returns
        -------
        Schedule
            ``Schedule("constant", (M,))``.
        """
        return cls("constant", (np.asarray(M, dtype=float),))


#: Most steps a scenario may ask for: a long run streams its rows to its Parquet file, but
#: the file, the figures' pass over it and the wall time grow with the steps (10^7 steps of
#: a linear run are about 2 GB of table and some 15 minutes on one core; 10^6 steps of
#: paper-example2 peak at 349 MiB of memory); the longest runs measured, 200,000 steps of
#: the arm and 10^6 of paper-example2, are well inside.
MAX_STEPS = 10_000_000


def _check_steps(steps: Any) -> int:
    if not isinstance(steps, int) or isinstance(steps, bool) or not 1 <= steps <= MAX_STEPS:
        raise ConfigError(f"steps: expected a whole number in 1..{MAX_STEPS:,} (split a longer "
                          f"run), found {steps!r}")
    return steps


def _psd(name: str, value: Any, n: int | None = None, *, definite: bool = False) -> Array:
    """as_psd with the semidefinite test at round-off (a scenario's matrices)."""
    return as_psd(name, value, n, definite=definite, roundoff=True)


def _schedule(name: str, value: Any, d: int, *, definite: bool) -> Schedule:
    if isinstance(value, Mapping):
        form = value.get("form")
        if form == "atan-squared":
            _only(name, value, table_keys("bound form atan-squared"))
            M = _psd(f"{name}.matrix", _need(name, value, "matrix"), d, definite=definite)
            s = as_scalar(f"{name}.scale", value.get("scale", 1.0), positive=True)
            return Schedule("atan-squared", (M,), s, dict(value))
        if form == "sequence":
            _only(name, value, table_keys("bound form sequence"))
            vals = _need(name, value, "values")
            if not isinstance(vals, list) or not vals:
                raise ConfigError(f"{name}.values: expected a non-empty list of matrices, found {vals!r}")
            mats = tuple(_psd(f"{name}.values[{i}]", v, d, definite=definite) for i, v in enumerate(vals))
            return Schedule("sequence", mats, 1.0, dict(value))
        raise ConfigError(
            f"{name}.form: expected 'atan-squared' or 'sequence', found {form!r}"
        )
    return Schedule("constant", (_psd(name, value, d, definite=definite),), 1.0, value)


@dataclass(frozen=True)
class AxisSpec:
    """One linear system (one Cartesian axis on the arm), as a scenario gives it.

    Attributes
    ----------
    name : str
        The axis' name.
    system : DiscreteSystem
        The discrete model (A, B, C).
    Q : ndarray
        The weight (n, n) on x(k+1).
    R : ndarray
        The weight (m, m) on u(k).
    W : Schedule
        The disturbance bound W(k) (n, n).
    V : Schedule or None
        The measurement bound V(k) (p, p) (None: the sensor sets it, as the tracker does).
    xhat0 : ndarray
        The initial set's centre (n,).
    P0 : ndarray
        The initial set's shape (n, n).
    continuous : tuple of ndarray or None
        The continuous model (Ac, Bc, Cc) it was discretised from, if any.
    """

    name: str
    system: DiscreteSystem
    Q: Array
    R: Array
    W: Schedule
    V: Schedule | None
    xhat0: Array
    P0: Array
    continuous: tuple[Array, Array, Array] | None = None


@dataclass(frozen=True)
class Scenario:
    """A validated scenario.

    Attributes
    ----------
    name : str
        Its name (a built-in name or the file's stem).
    description : str
        One line from the file.
    steps : int
        The number of control steps N.
    dt : float
        The control period, s.
    plant : {"linear", "arm"}
        The plant kind.
    axes : tuple of AxisSpec
        The axes (one per linear system; X, Y, Z on the arm).
    noise : str
        The noise model (uniform, boundary, truncated-gaussian, adversarial).
    criterion : {"volume", "trace"}
        The filter's criterion.
    on_inconsistent : {"raise", "skip", "inflate"}
        The filter's policy for an inconsistent reading.
    discretisation : str
        "discrete", or how a continuous model was discretised ("euler", "zoh").
    arm : mapping
        The ``[arm]`` table, as validated (empty for a linear plant).
    source : str
        Where it came from (``builtin:NAME`` or the file's path).
    overrides : mapping
        What was changed over the source: {"overlay": [files], "set": {dotted key: value}}.
    coupled : AxisSpec or None
        The one coupled system over the stacked axes (``[coupled]``), if given.
    """

    name: str
    description: str
    steps: int
    dt: float
    plant: str
    axes: tuple[AxisSpec, ...]
    noise: str = "uniform"
    criterion: str = "volume"
    on_inconsistent: InconsistencyPolicy = "raise"
    discretisation: str = "discrete"
    arm: Mapping[str, Any] = field(default_factory=dict)
    source: str = ""
    #: What was changed over the source: {"overlay": [files], "set": {dotted key: value}}.
    overrides: Mapping[str, Any] = field(default_factory=dict)
    coupled: AxisSpec | None = None

    @property
    def loop_axes(self) -> tuple[AxisSpec, ...]:
        """The loops' systems: the one coupled system when given, else every axis."""
        return (self.coupled,) if self.coupled is not None else self.axes

    def with_overrides(self, **changes: Any) -> Scenario:
        """A copy with some fields replaced, re-validated.

        Parameters
        ----------
        **changes
            Field name -> new value (``steps``, ``noise``, ...).

        Returns
        -------
        Scenario
            The changed copy.

        Raises
        ------
        ConfigError
            When a changed value is out of range.
        """
        from dataclasses import replace

        out = replace(self, **changes)
        _check_top(out)
        return out


def _check_top(s: Scenario) -> None:
    _check_steps(s.steps)
    if s.noise not in NOISE_MODELS:
        raise ConfigError(f"noise: expected one of {list(NOISE_MODELS)}, found {s.noise!r}")


def _only(where: str, table: Mapping[str, Any], allowed: set[str]) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {unknown}; expected some of {sorted(allowed)}"
        )


def _need(where: str, table: Mapping[str, Any], key: str) -> Any:
    if key not in table:
        raise ConfigError(f"{where}.{key}: missing (required)")
    return table[key]


def _table(doc: Mapping[str, Any], key: str, required: bool = True) -> Mapping[str, Any]:
    if key not in doc:
        if required:
            raise ConfigError(f"[{key}]: missing table (required)")
        return {}
    val = doc[key]
    if not isinstance(val, Mapping):
        raise ConfigError(f"[{key}]: expected a table, found {type(val).__name__}")
    if key in _TABLE_KEYS:
        _only(f"[{key}]", val, _TABLE_KEYS[key])
    return val


#: Largest magnitude of a scenario's entries (A, B, C, Q, R, W, V, xhat, P; after
#: discretisation, and for a schedule its largest value). The filter and the SDP multiply
#: up to four of them (B'Q A P A'Q B), and 1e75^4 = 1e300 stays below the largest double
#: (1.8e308) with room for the sums; beyond it a product overflows to inf and the solver
#: fails far from the cause. Small entries are not limited (zero is common).
MAX_ENTRY = 1e75


def check_range(name: str, value: Any) -> None:
    """ConfigError naming ``name`` and the entry when an entry exceeds :data:`MAX_ENTRY`
    in magnitude (or is not finite)."""
    a = np.asarray(value, dtype=float)
    if a.size == 0:
        return
    mag = np.abs(a)
    i = int(np.argmax(np.where(np.isnan(mag), np.inf, mag)))
    big = float(mag.flat[i])
    if not big <= MAX_ENTRY:
        where = "" if a.ndim == 0 else f" at {list(int(j) for j in np.unravel_index(i, a.shape))}"
        raise ConfigError(
            f"{name}: expected entries of magnitude <= {MAX_ENTRY:.0e} (the filter and the SDP "
            f"multiply up to four of them; more overflows double precision), found "
            f"{float(a.flat[i]):.3g}{where}; rescale the units"
        )


def _check_ranges(axes: tuple[AxisSpec, ...], plant: str) -> None:
    for ax in axes:
        where = (f"[axes].{ax.name}" if plant == "arm" else "[system]" if len(axes) == 1
                 else f"[systems.{ax.name}]")
        if ax.continuous is not None:
            for nm, M in zip("ABC", ax.continuous, strict=True):
                check_range(f"{where}.{nm}", M)
        disc = " (discretised)" if ax.continuous is not None else ""
        for nm, M in (("A", ax.system.A), ("B", ax.system.B), ("C", ax.system.C)):
            check_range(f"{where}.{nm}{disc}", M)
    ax = axes[0]
    check_range("[cost].Q", ax.Q)
    check_range("[cost].R", ax.R)
    check_range("[initial].xhat", ax.xhat0)
    check_range("[initial].P", ax.P0)
    for nm, sched in (("W", ax.W), ("V", ax.V)):
        if sched is None:
            continue
        top = (sched.scale * math.pi / 2) ** 2 if sched.form == "atan-squared" else 1.0
        for i, M in enumerate(sched.values):
            check_range(f"[bounds].{nm}" + (f".values[{i}]" if sched.form == "sequence" else ""),
                        top * M)


def _wrap(fn: Callable[[], Any]) -> Any:
    try:
        return fn()
    except InputError as exc:
        raise ConfigError(str(exc)) from exc


def _discretised(where: str, A: Array, B: Array, C: Array, dt: float, disc: str) -> DiscreteSystem:
    """discretise(), its overflow named by the scenario's key."""
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            return discretise(A, B, C, dt, disc)
    except InputError as exc:
        raise ConfigError(f"{where}.A (discretised, {disc}, dt = {dt:g} s): expected entries of "
                          f"magnitude <= {MAX_ENTRY:.0e}, found a non-finite one ({exc}); "
                          "rescale the units or shorten dt") from None


def _linear_system(
    where: str, sysd: Mapping[str, Any], dt: float
) -> tuple[DiscreteSystem, tuple[Array, Array, Array] | None, str]:
    """One linear system table (A, B, C; ``continuous`` with a ``discretisation``)."""
    cont = sysd.get("continuous", False)
    if not isinstance(cont, bool):
        raise ConfigError(f"{where}.continuous: expected true or false, found {cont!r}")
    A = _wrap(lambda: as_matrix(f"{where}.A", _need(where, sysd, "A")))
    if A.shape[0] != A.shape[1]:
        raise ConfigError(f"{where}.A: expected a square matrix, found {A.shape}")
    n = A.shape[0]
    B = _wrap(lambda: as_matrix(f"{where}.B", _need(where, sysd, "B"), (n, None)))
    C = _wrap(lambda: as_matrix(f"{where}.C", _need(where, sysd, "C"), (None, n)))
    if cont:
        disc = sysd.get("discretisation", "euler")
        if disc not in DISCRETISATIONS:
            raise ConfigError(
                f"{where}.discretisation: expected one of {list(DISCRETISATIONS)}, found {disc!r}"
            )
        return _discretised(where, A, B, C, dt, disc), (A, B, C), disc
    if "discretisation" in sysd:
        raise ConfigError(f"{where}.discretisation: only with continuous = true")
    return DiscreteSystem(A, B, C), None, "discrete"


def _options(doc: Mapping[str, Any]) -> tuple[str, str, str]:
    """([noise].model, [filter].criterion, [filter].on_inconsistent), each checked."""
    noise = _table(doc, "noise", required=False)
    filt = _table(doc, "filter", required=False)
    model = noise.get("model", "uniform")
    if model not in NOISE_MODELS:
        raise ConfigError(f"[noise].model: expected one of {list(NOISE_MODELS)}, found {model!r}")
    criterion = filt.get("criterion", "volume")
    if criterion not in ("volume", "trace"):
        raise ConfigError(f"[filter].criterion: expected 'volume' or 'trace', found {criterion!r}")
    policy = filt.get("on_inconsistent", "raise")
    if policy not in ("raise", "skip", "inflate"):
        raise ConfigError(
            f"[filter].on_inconsistent: expected 'raise', 'skip' or 'inflate', found {policy!r}"
        )
    return model, criterion, policy


_Systems = list[tuple[str, DiscreteSystem, tuple[Array, Array, Array] | None]]


def _linear_systems(doc: Mapping[str, Any], dt: float) -> tuple[_Systems, str]:
    """The [system] (named "x") or the named [systems.NAME] of a linear plant, all of one
    (n, m, p), and how they were discretised."""
    systems: _Systems = []
    disc = "discrete"
    if "axes" in doc or "arm" in doc:
        raise ConfigError("[axes]/[arm]: only for plant = 'arm'")
    if "system" in doc and "systems" in doc:
        raise ConfigError("[system]/[systems]: give one system or named systems, not both")
    if "systems" not in doc:
        sys_, cont_, disc = _linear_system("[system]", _table(doc, "system"), dt)
        return [("x", sys_, cont_)], disc
    named = _table(doc, "systems")
    if not named or not all(isinstance(v, Mapping) for v in named.values()):
        raise ConfigError("[systems]: expected named tables such as [systems.a] with A, B, C")
    for nm in named:
        where = f"[systems.{nm}]"
        _only(where, named[nm], _TABLE_KEYS["system"])
        sys_, cont_, disc = _linear_system(where, named[nm], dt)
        systems.append((str(nm), sys_, cont_))
    first = systems[0][1]
    for nm, sys_, _ in systems[1:]:
        if (sys_.n, sys_.m, sys_.p) != (first.n, first.m, first.p):
            raise ConfigError(
                f"[systems.{nm}]: expected (n, m, p) = {(first.n, first.m, first.p)} as the "
                f"first system (cost, bounds and initial set are shared), "
                f"found {(sys_.n, sys_.m, sys_.p)}"
            )
    return systems, disc


def _arm_axes(doc: Mapping[str, Any], dt: float) -> tuple[_Systems, str, dict[str, Any]]:
    """The arm's [axes] (one second-order axis each, discretised as [axes].discretisation
    says), the discretisation, and the per-axis W that replace [bounds].W."""
    if "system" in doc or "systems" in doc:
        raise ConfigError("[system]/[systems]: not used with plant = 'arm'; give [axes]")
    axes = _table(doc, "axes")
    disc = axes.get("discretisation", "zoh")
    if disc not in DISCRETISATIONS:
        raise ConfigError(
            f"[axes].discretisation: expected one of {list(DISCRETISATIONS)}, found {disc!r}"
        )
    names = [k for k in axes if k != "discretisation"]
    if not names:
        raise ConfigError("[axes]: expected per-axis tables such as X = { a = ..., b = ... }")
    systems: _Systems = []
    axis_W: dict[str, Any] = {}
    for nm in names:
        spec = axes[nm]
        if not isinstance(spec, Mapping):
            raise ConfigError(f"[axes].{nm}: expected a table {{ a = ..., b = ... }}")
        _only(f"[axes].{nm}", spec, table_keys("axes.NAME"))
        if "W" in spec:
            axis_W[nm] = spec["W"]
        where = f"[axes].{nm}"
        a = _wrap(lambda w=where, t=spec: as_scalar(f"{w}.a", _need(w, t, "a"), positive=True))
        b = _wrap(lambda w=where, t=spec: as_scalar(f"{w}.b", _need(w, t, "b"), nonnegative=True))
        Ac, Bc, Cc = second_order_axis(a, b)
        systems.append((nm, _discretised(where, Ac, Bc, Cc, dt, disc), (Ac, Bc, Cc)))
    arm_table = doc.get("arm", {})
    if not isinstance(arm_table, Mapping):
        raise ConfigError("[arm]: expected a table")
    return systems, disc, axis_W


def parse_scenario(doc: Mapping[str, Any], source: str = "<dict>") -> Scenario:
    """Validate a parsed TOML document into a Scenario.

    Parameters
    ----------
    doc : mapping
        The document, as ``tomllib`` returns it.
    source : str, optional
        Where it came from, for the scenario's ``source`` (default ``"<dict>"``).

    Returns
    -------
    Scenario
        The validated scenario.

    Raises
    ------
    ConfigError
        Naming the key, for an unknown key or a wrong value.
    ShapeError
        Naming the key, for a matrix of the wrong shape.
    """
    _only("scenario", doc, _TOP_KEYS)
    steps = _check_steps(doc.get("steps"))
    for key in ("name", "description"):
        if key in doc and not isinstance(doc[key], str):
            raise ConfigError(f"{key}: expected a string (in quotes), found {doc[key]!r}")
    dt = _wrap(lambda: as_scalar("dt", _need("scenario", doc, "dt"), positive=True))
    plant = doc.get("plant", "linear")
    if plant not in ("linear", "arm"):
        raise ConfigError(f"plant: expected 'linear' or 'arm', found {plant!r}")
    cost = _table(doc, "cost")
    bounds = _table(doc, "bounds")
    init = _table(doc, "initial")
    model, criterion, policy = _options(doc)
    axis_W: dict[str, Any] = {}  # arm: per-axis W replacing [bounds].W
    if plant == "linear":
        systems, disc = _linear_systems(doc, dt)
    else:
        systems, disc, axis_W = _arm_axes(doc, dt)

    n, m, p = systems[0][1].n, systems[0][1].m, systems[0][1].p
    Q = _wrap(lambda: _psd("[cost].Q", _need("[cost]", cost, "Q"), n))
    R = _wrap(lambda: _psd("[cost].R", _need("[cost]", cost, "R"), m, definite=True))
    W: Schedule | None = None
    if "W" in bounds or len(axis_W) < len(systems):
        W = _wrap(lambda: _schedule("[bounds].W", _need("[bounds]", bounds, "W"), n, definite=False))
    Ws = {nm: _wrap(lambda w=w, nm=nm: _schedule(f"[axes].{nm}.W", w, n, definite=False))
          for nm, w in axis_W.items()}
    Vraw = _need("[bounds]", bounds, "V")
    if Vraw == "tracker":
        if plant != "arm":
            raise ConfigError("[bounds].V: 'tracker' only for plant = 'arm'")
        V = None
    else:
        V = _wrap(lambda: _schedule("[bounds].V", Vraw, p, definite=True))
    xhat0 = _wrap(lambda: as_vector("[initial].xhat", _need("[initial]", init, "xhat"), n))
    P0 = _wrap(lambda: _psd("[initial].P", _need("[initial]", init, "P"), n))
    axes_out = tuple(
        AxisSpec(nm, sysd_, Q, R, Ws[nm] if nm in Ws else W, V, xhat0, P0, cont_)  # type: ignore[arg-type]
        for nm, sysd_, cont_ in systems
    )
    _check_ranges(axes_out, plant)
    coupled = _coupled(doc["coupled"], axes_out, dt) if "coupled" in doc else None
    name = doc.get("name", Path(source).stem if source else "scenario")
    return Scenario(
        name=str(name),
        description=str(doc.get("description", "")),
        steps=steps,
        dt=dt,
        plant=plant,
        axes=axes_out,
        noise=model,
        criterion=criterion,
        on_inconsistent=policy,
        discretisation=disc,
        arm=dict(doc.get("arm", {})),
        source=source,
        coupled=coupled,
    )


def _coupled(table: Any, axes: tuple[AxisSpec, ...], dt: float) -> AxisSpec:
    """The ``[coupled]`` system over every axis (see the module docstring)."""
    from scipy.linalg import block_diag

    if not isinstance(table, Mapping):
        raise ConfigError("[coupled]: expected a table with A, B, W")
    _only("[coupled]", table, table_keys("coupled"))
    n = sum(ax.system.n for ax in axes)
    m = sum(ax.system.m for ax in axes)
    A = _wrap(lambda: as_matrix("[coupled].A", _need("[coupled]", table, "A"), (n, n)))
    B = _wrap(lambda: as_matrix("[coupled].B", _need("[coupled]", table, "B"), (n, m)))
    C0 = block_diag(*[ax.system.C for ax in axes])
    C = _wrap(lambda: as_matrix("[coupled].C", table.get("C", C0), (C0.shape[0], n)))
    W = _wrap(lambda: _schedule("[coupled].W", _need("[coupled]", table, "W"), n, definite=False))
    Q = _wrap(lambda: _psd("[coupled].Q", table.get("Q", block_diag(*[ax.Q for ax in axes])), n))
    R = _wrap(lambda: _psd("[coupled].R", table.get("R", block_diag(*[ax.R for ax in axes])), m,
                             definite=True))
    xhat = _wrap(lambda: as_vector("[coupled].xhat",
                                   table.get("xhat", np.concatenate([ax.xhat0 for ax in axes])), n))
    P = _wrap(lambda: _psd("[coupled].P",
                             table.get("P", len(axes) * block_diag(*[ax.P0 for ax in axes])), n))
    name = table.get("name", "".join(ax.name for ax in axes))
    if not isinstance(name, str) or not name:
        raise ConfigError(f"[coupled].name: expected a non-empty string, found {name!r}")
    return AxisSpec(name, DiscreteSystem(A, B, C), Q, R, W, None, xhat, P, None)


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped in the package.

    Returns
    -------
    list of str
        Sorted names (``arm``, ``paper-example2``, ...).
    """
    root = resources.files("robq_sim.scenarios")
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def load_scenario(
    name_or_path: str | Path,
    *,
    overrides: Mapping[str, Any] | Sequence[str] = (),
    overlay: str | Path | Sequence[str | Path] = (),
    origin: str = "python",
) -> Scenario:
    """A shipped scenario by name, or a scenario file, validated.

    Parameters
    ----------
    name_or_path : str or pathlib.Path
        A built-in name (:func:`builtin_scenarios`) or a TOML file's path.
    overrides : mapping or sequence of str, optional
        Values replacing the file's, as ``{"cost.Q": [[1, 0], [0, 0.001]]}`` or
        ``["cost.Q=[[1, 0], [0, 0.001]]"]`` (TOML values); see
        :mod:`robq_sim.scenarios.overrides`.
    overlay : str, pathlib.Path or sequence of them, optional
        TOML file(s) merged over it, table by table, before ``overrides``.
    origin : {"python", "cli"}, optional
        How an error names an override: ``"python"`` (``overrides['cost.Q']``, the
        default) or ``"cli"`` (``--set cost.Q``).

    Returns
    -------
    Scenario
        The validated scenario (recording its overrides).

    Raises
    ------
    ConfigError
        For an unknown name, a file that is not valid TOML, or a bad key or value (naming
        it, and the override it came from).

    Examples
    --------
    >>> import robq_sim as rq
    >>> sc = rq.load_scenario("paper-example2", overrides={"cost.Q": [[1.0, 0.0], [0.0, 0.001]]})
    >>> sc.steps, sc.axes[0].Q.tolist()
    (30, [[1.0, 0.0], [0.0, 0.001]])
    """
    text: str
    key = str(name_or_path)
    if key in builtin_scenarios():
        text = (resources.files("robq_sim.scenarios") / f"{key}.toml").read_text()
        source = f"builtin:{key}"
    else:
        path = Path(key)
        if not path.is_file():
            close = difflib.get_close_matches(key, builtin_scenarios(), n=1, cutoff=0.6)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ConfigError(
                f"scenario: expected a built-in name {builtin_scenarios()} or a TOML file, "
                f"found {key!r}{hint}"
            )
        text = read_toml_text(path, "scenario")
        source = str(path)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"scenario {key!r}: not valid TOML: {exc}") from exc
    except RecursionError:
        raise ConfigError(f"scenario {key!r}: expected arrays nested at most as deep as a "
                          f"matrix, found nesting too deep to parse") from None
    if overrides or overlay:
        from robq_sim.scenarios.overrides import apply_overrides

        files = [overlay] if isinstance(overlay, (str, Path)) else list(overlay)
        return apply_overrides(doc, source, overrides, files, parse=parse_scenario, origin=origin)
    return parse_scenario(doc, source)
