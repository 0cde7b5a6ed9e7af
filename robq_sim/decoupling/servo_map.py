"""The experiments of the decoupling map on the joint-servo robot at one pose.

Units: mm, mm/s, s; the state of axis j is [tool position - pose along world axis j (mm),
its velocity (mm/s)], its input the commanded position offset (mm); the stacked state of
the coupled model is [x, vx, y, vy, z, vz].

- :func:`identify_pose`: the experiment of ``robq-sim identify``
  (:func:`robq_sim.identify.experiment.run_experiment`) at the pose: multisines from rest
  on each axis alone, on all three at once (several phase draws) and command steps (alone
  and with every relative sign), then a held-out multisine on all three; per axis the
  grey-box (a, b) fitted on its own record, its W on the one-step residuals of every fit
  experiment (so it covers what the other axes and the command steps put on it), validated
  on the held-out one, and whether the paper's W = diag(9, 25) covers every residual; the
  cross-coupling matrix; the coupled 6-state model with its own 6x6 W.
- :func:`speed_case`: a line or circle at a feed rate (:func:`path_task`, the closed
  loop's paths), the command the reference plus the per-axis model's feed-forward; per
  axis the largest d' W^-1 d of the identified model's one-step residuals against the W
  identified at rest.
- :func:`closed_loop_case`: the robust loop at the pose (set-membership filter, Theorem 1,
  laser tracker), decoupled (three loops with the identified per-axis models and W) or
  coupled (one loop with the identified 6-state model and its W), holding the pose or
  following a line or circle at a feed rate (the run's own feed-forward,
  :class:`robq_sim.plants.arm_run.TrackedArmPlant`), on a seed not used for identification
  (the identification's only random numbers are its multisine phases, from its own seed;
  it draws no noise).

Cross-coupling ``cross_coupling_pct[i][j]``: the response of axis i to the excitation of
axis j alone, in % of axis j's own response; ``peak`` = max_k |x_i(k)| / max_k |x_j(k)|
over the whole record, ``gain`` = the mean of |X_i(f)| / |X_j(f)| over axis j's multisine
lines (the DFT of the whole record, whole periods), as ``robq-sim identify`` reports them.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from robq_sim.arrays import Array
from robq_sim.errors import RobqError
from robq_sim.identify.experiment import ExperimentSettings

__all__ = [
    "BASE_CONTROLLERS",
    "CONTROLLERS",
    "PAPER_W",
    "MapSettings",
    "closed_loop_case",
    "identify_pose",
    "law_probe",
    "pd_gains",
    "speed_case",
]

AXES = ("X", "Y", "Z")
#: The paper's Example 2 bound on each axis' one-step disturbance [mm^2, (mm/s)^2].
PAPER_W = np.diag([9.0, 25.0])


@dataclass(frozen=True)
class MapSettings:
    """The experiments' settings. Identification: ``experiment`` (ExperimentSettings, the
    ``robq-sim identify`` defaults) with multisine phase seed ``identification_seed``, at
    the control period ``dt`` s. Paths: ``feeds_mm_s``, a ``line_mm`` long line along
    (1, 1, 0)/sqrt 2 and a circle of ``circle_radius_mm`` in the horizontal plane, each
    with cosine speed ramps of at most ``ramp_s`` and at most ``cruise_s`` at the feed rate.
    Closed loop: at least ``closed_loop_steps`` steps (a path case runs to its end and
    ``closed_loop_settle_steps`` beyond), the initial set E(xhat0, P0) per axis, weights
    Q, R per axis."""

    dt: float = 0.01
    experiment: ExperimentSettings = field(default_factory=ExperimentSettings)
    identification_seed: int = 0
    feeds_mm_s: tuple[float, ...] = (10.0, 25.0, 50.0, 100.0, 200.0, 300.0, 500.0, 750.0)
    line_mm: float = 100.0
    circle_radius_mm: float = 30.0
    ramp_s: float = 0.15
    cruise_s: float = 2.0
    closed_loop_steps: int = 300
    closed_loop_settle_steps: int = 50
    settle_s: float = 1.0
    xhat0: tuple[float, float] = (0.0, 0.0)
    P0: tuple[float, float] = (1.0, 25.0)
    Q: float = 1e-3
    R: float = 1.0
    spectrum: Any = None
    sweep: Any = None

    @classmethod
    def quick(cls) -> MapSettings:
        return cls(feeds_mm_s=(10.0, 100.0, 500.0), cruise_s=0.6, closed_loop_steps=100, settle_s=0.5)

    @classmethod
    def atlas(cls, quick: bool = False) -> MapSettings:
        """The atlas' settings: every pose with the 3 x 3 coupling spectrum
        (:class:`robq_sim.decoupling.spectrum.SpectrumSettings`, 0.1-49.9 Hz at 1 mm) and the
        sweep where asked; closed loops of 250 steps (2.5 s) assessed after 1 s (quick: 200
        steps, after 1 s, and two multisine periods per identification experiment instead
        of three; the servo's own transients from x(0)
        in E(0, diag(1, 25)): 1 s is 5 x the slowest identified axis' open-loop 2% settling
        time 8 / b at home, b ~ 40 /s for Y)."""
        from robq_sim.decoupling.spectrum import SpectrumSettings, SweepSettings

        ex = ExperimentSettings(periods=2) if quick else ExperimentSettings()
        return cls(experiment=ex, feeds_mm_s=(100.0,) if quick else (50.0, 200.0, 500.0), cruise_s=0.6,
                   closed_loop_steps=200 if quick else 250, settle_s=1.0,
                   spectrum=SpectrumSettings(), sweep=SweepSettings())

    def describe(self) -> dict[str, Any]:
        from dataclasses import asdict

        d = asdict(self)
        for k in ("spectrum", "sweep"):
            v = getattr(self, k)
            d[k] = None if v is None else v._asdict()
        return d


# ----------------------------------------------------------------------------- identification


def identify_pose(plant: Any, s: MapSettings, path: str | None = None,
                  feed_mm_s: float | None = None) -> dict[str, Any]:
    """The identification at the plant's pose: :func:`robq_sim.identify.experiment.run_experiment`
    (what ``robq-sim identify`` runs) on this plant with ``s.experiment`` and phase seed
    ``s.identification_seed``; with ``path`` ("line" | "circle") and ``feed_mm_s``, every
    experiment runs along that path from the pose (:func:`path_task`) with the run's
    feed-forward, as ``identify`` does for a path scenario (on a fresh robot of the pose's
    config; ``clip_count`` is then None). Returns a JSON-ready dict: per axis ``a``, ``b``, ``fit``
    (NRMSE and VAF % on the held-out "validation" experiment, NRMSE on the fitted ones),
    ``W``, ``W_validation_max``, ``W_margin``, ``paper_W_max`` (largest d' diag(9, 25)^-1 d
    over the axis' residuals of every experiment), ``paper_W_covers``, ``A``, ``B``;
    ``cross_coupling_pct`` (peak) and ``cross_coupling_gain_pct`` (mean over the band) (3, 3);
    ``coupled`` (A (6, 6), B (6, 3), its own W (6, 6) fitted like the per-axis ones, fit,
    block ratios); ``clip_count`` (torque saturation events over all experiments);
    ``excitation``; ``wall_s``."""
    from robq_sim.identify import fit_disturbance_bound, one_step_residuals
    from robq_sim.identify.ellipsoids import quad_form
    from robq_sim.identify.experiment import run_experiment

    t0 = time.perf_counter()
    T = float(plant.config.control_period)
    if not math.isclose(T, s.dt, rel_tol=1e-12):
        raise RobqError(f"settings.dt: expected the plant's control period {T:g} s, found {s.dt:g} s")
    clips = [0]

    def count_clips(name: str, total: int) -> None:  # after each experiment, before the next reset
        clips[0] += int(plant.clip_count)

    if path is None:
        res = run_experiment(lambda pose: plant, None, s.experiment, s.identification_seed,
                             progress=count_clips)
    else:
        if feed_mm_s is None:
            raise RobqError("feed_mm_s: expected a feed rate in mm/s with a path, found None")
        task = path_task(path, feed_mm_s, np.asarray(plant.setpoint, dtype=float), s)
        res = run_experiment(plant.config, None, s.experiment, s.identification_seed, task=task)
        clips[0] = -1
    names = (*res.fit_experiments, "validation")
    axes: dict[str, Any] = {}
    for nm in AXES:
        fit, wb = res.fits[nm], res.bounds[nm]
        d_all = np.concatenate([one_step_residuals(r, fit.A, fit.B) for r in res.axis_records(nm, names)])
        paper_max = float(np.max(quad_form(d_all, PAPER_W)))
        axes[nm] = {
            "a": fit.a, "b": fit.b,
            "fit": {"nrmse": fit.quality_validation.nrmse, "vaf_pct": fit.quality_validation.vaf_pct,
                    "nrmse_fit": fit.quality_fit.nrmse},
            "W": wb.W.tolist(), "W_validation_max": wb.validation_max, "W_margin": wb.margin,
            "paper_W_max": paper_max, "paper_W_covers": bool(paper_max <= 1.0),
            "A": fit.A.tolist(), "B": fit.B.tolist(),
        }
    cf = res.coupled
    cw = fit_disturbance_bound(cf.residuals_fit, cf.residuals_validation, margin=s.experiment.margin)
    _w_evidence(res, axes, s.experiment.margin)
    coupled = {"A": cf.A.tolist(), "B": cf.B.tolist(), "W": cw.W.tolist(),
               **_coupled_evidence(res, cf, s.experiment.margin),
               "W_validation_max": cw.validation_max,
               "fit": {"nrmse": cf.quality_validation.nrmse, "vaf_pct": cf.quality_validation.vaf_pct},
               "A_ratio": cf.A_ratio.tolist(), "B_ratio": cf.B_ratio.tolist(),
               "cross_gain_dc_pct": None if cf.cross_gain_pct is None else cf.cross_gain_pct.tolist()}
    return {"axes": axes, "cross_coupling_pct": res.cross_peak_pct.tolist(),
            "cross_coupling_gain_pct": res.cross_gain_pct.tolist(),
            "coupled": coupled, "clip_count": None if clips[0] < 0 else clips[0], "task": res.task,
            "excitation": {**s.experiment.to_dict(), "seed": s.identification_seed,
                           "experiments": list(res.excitations),
                           "fit_experiments": list(res.fit_experiments)},
            "wall_s": time.perf_counter() - t0}


def _split(names: tuple[str, ...]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(every fit experiment, the fit experiments without the command steps)."""
    return names, tuple(n for n in names if not n.startswith("step-"))


def _w_evidence(res: Any, axes: dict[str, Any], margin: float) -> None:
    """Per axis into ``axes``: W fitted without the command steps (``W_no_steps`` and its
    held-out max), the fit residuals' mean and its size in W (sqrt(m' W^-1 m): 0 for the
    centred set's centre, 1 on its boundary), and the held-out margin evidence
    (:func:`robq_sim.decoupling.w_margin.held_out_margin`) with and without the steps."""
    from robq_sim.decoupling.w_margin import held_out_margin
    from robq_sim.identify import fit_disturbance_bound, one_step_residuals

    with_steps, no_steps = _split(tuple(res.fit_experiments))
    for nm in AXES:
        fit = res.fits[nm]
        ev: dict[str, Any] = {}
        D_val = one_step_residuals(res.axis_records(nm, ("validation",))[0], fit.A, fit.B)
        for label, names in (("", with_steps), ("_no_steps", no_steps)):
            D = np.concatenate([one_step_residuals(r, fit.A, fit.B) for r in res.axis_records(nm, names)])
            wb = fit_disturbance_bound(D, D_val, margin=margin)
            m = D.mean(axis=0)
            ev[f"W{label}"] = wb.W.tolist()
            ev[f"W{label}_validation_max"] = wb.validation_max
            ev[f"disturbance_mean{label}"] = m.tolist()
            ev[f"disturbance_mean_in_W{label}"] = float(np.sqrt(m @ np.linalg.solve(wb.W, m)))
            ev[f"margin_evidence{label}"] = held_out_margin(D, D_val, margin_in_use=margin)
        ev.pop("W")
        ev.pop("W_validation_max")
        axes[nm].update(ev)


def _coupled_evidence(res: Any, cf: Any, margin: float) -> dict[str, Any]:
    """The 6-D coupled model's W without the command steps and its held-out margin evidence,
    as :func:`_w_evidence` for an axis."""
    from robq_sim.decoupling.w_margin import held_out_margin
    from robq_sim.identify import fit_disturbance_bound

    def resid(name: str) -> Array:
        r = res.records[name]
        return np.asarray(r.states[1:] - r.states[:-1] @ cf.A.T - r.inputs @ cf.B.T)

    with_steps, no_steps = _split(tuple(res.fit_experiments))
    D_val = resid("validation")
    out: dict[str, Any] = {}
    for label, names in (("", with_steps), ("_no_steps", no_steps)):
        D = np.concatenate([resid(n) for n in names])
        if label:
            wb = fit_disturbance_bound(D, D_val, margin=margin)
            out["W_no_steps"] = wb.W.tolist()
            out["W_no_steps_validation_max"] = wb.validation_max
        out[f"margin_evidence{label}"] = held_out_margin(D, D_val, margin_in_use=margin)
    return out


# ----------------------------------------------------------------------------- paths at speed


def _path_samples(task: Any, n: int, shift: float) -> tuple[Array, Array, Array]:
    """Position, velocity, acceleration (n, 3) (mm from the path's start, mm/s, mm/s^2) of
    the path ``task`` at t_k + ``shift`` s, t_k = k dt."""
    out = np.empty((3, n, 3))
    for k in range(n):
        m = task.at(*task.profile(k * task.dt + shift))
        out[0, k], out[1, k], out[2, k] = m.position - task.start, m.velocity, m.acceleration
    out *= 1000.0
    return out[0], out[1], out[2]


def speed_case(plant: Any, ident: dict[str, Any], path: str, v: float, s: MapSettings) -> dict[str, Any]:
    """The path at feed ``v`` mm/s (module docstring): per axis ``residual_max`` (the
    largest d' W^-1 d with the W identified at rest), ``tracking_max_mm`` (the largest
    |tool - reference|); ``clip_count``; ``status`` ("ok" or the error that stopped it)."""
    from robq_sim.identify.ellipsoids import quad_form

    t0 = time.perf_counter()
    task = path_task(path, v, np.asarray(plant.setpoint, dtype=float), s, start_s=0.0)
    n = task.end_step + 41  # and 0.4 s of hold at the end
    ref, _, _ = _path_samples(task, n, 0.0)
    mid, vmid, amid = _path_samples(task, n, 0.5 * s.dt)  # mid-period: the held command's best
    a = np.array([ident["axes"][n]["a"] for n in AXES])
    b = np.array([ident["axes"][n]["b"] for n in AXES])
    cmd = mid + (b * vmid + amid) / a  # x'' = a (c - x) - b x' followed exactly at mid-period
    N = cmd.shape[0] - 1
    plant.reset(np.zeros((3, 2)))
    X = np.full((N + 1, 3, 2), np.nan)
    X[0] = plant.axis_states()
    status = "ok"
    try:
        for k in range(N):
            plant.step(cmd[k])
            X[k + 1] = plant.axis_states()
    except RobqError as exc:
        status = f"error: {type(exc).__name__}: {exc}"
    ok = np.all(np.isfinite(X.reshape(N + 1, -1)), axis=1)
    n_ok = int(np.argmin(ok)) if not ok.all() else N + 1
    out: dict[str, Any] = {"path": path, "feed_mm_s": v, "steps": N, "status": status,
                           "clip_count": int(plant.clip_count), "residual_max": {}, "tracking_max_mm": {}}
    for j, name in enumerate(AXES):
        A = np.array(ident["axes"][name]["A"])
        B = np.array(ident["axes"][name]["B"])
        W = np.array(ident["axes"][name]["W"])
        x = X[:n_ok, j]
        d = x[1:] - x[:-1] @ A.T - np.outer(cmd[: n_ok - 1, j], B[:, 0])
        out["residual_max"][name] = float(np.max(quad_form(d, W))) if d.shape[0] else None
        out["tracking_max_mm"][name] = float(np.max(np.abs(x[:, 0] - ref[:n_ok, j])))
    out["wall_s"] = time.perf_counter() - t0
    return out


# ----------------------------------------------------------------------------- closed loop


def _tracked(plant: Any, seed: int) -> Any:
    """The pose's robot ``plant`` itself (its payload and servo architecture included) read
    by the laser tracker, as a runner plant: a TrackedArmPlant of the plant's config whose
    arm is ``plant`` (the same setpoint and tracker position, so the tracker and the
    reference anchor it derived from its own arm hold for this one)."""
    from robq_sim.plants.arm_run import TrackedArmPlant

    tp = TrackedArmPlant(plant.config, "uniform", seed)
    tp.arm = plant
    return tp


#: Seconds a closed-loop path case holds its start before the path sets off (the filter's
#: first steps shrink the initial set at rest).
PATH_START_S = 0.3


def path_task(path: str, feed_mm_s: float, start_m: Array, s: MapSettings,
              start_s: float = PATH_START_S) -> Any:
    """The map's ``path`` ("line" | "circle") from ``start_m`` (3,) m at ``feed_mm_s`` as a
    run's task (:mod:`robq_sim.tasks.paths`): the line along (1, 1, 0)/sqrt 2, the circle in
    the horizontal plane, both cut to at most ``s.cruise_s`` at the feed rate (the line to at
    most ``s.line_mm``, the circle to one turn), cosine ramps of ``s.ramp_s`` (shorter if
    the path is: at most half its time), starting after ``start_s``."""
    from robq_sim.tasks.paths import Circle, Line

    v = float(feed_mm_s)
    if not v > 0:
        raise RobqError(f"feed_mm_s: expected a positive feed rate, found {feed_mm_s!r}")
    if path == "line":
        length = min(s.line_mm, v * (s.ramp_s + s.cruise_s))
        ramp = min(s.ramp_s, 0.5 * length / v)
        e = np.array([1.0, 1.0, 0.0]) / math.sqrt(2.0)
        return Line(start_m, np.asarray(start_m) + e * length / 1000.0, v, s.dt, ramp_s=ramp,
                    start_s=start_s)
    if path == "circle":
        full = 2.0 * math.pi * s.circle_radius_mm
        length = min(full, v * (s.ramp_s + s.cruise_s))
        ramp = min(s.ramp_s, 0.5 * length / v)
        return Circle(start_m, s.circle_radius_mm, "xy", v, s.dt, turns=length / full, ramp_s=ramp,
                      start_s=start_s)
    raise RobqError(f"path: expected 'line' or 'circle', found {path!r}")


#: The closed-loop comparison's controllers: name -> (loop design, control law). Every
#: decoupled-design run carries the three set-membership filters with the identified
#: per-axis models and W (its containment is theirs, whatever the law).
CONTROLLERS = {
    "robust-decoupled": ("decoupled", "robust"),
    "robust-coupled": ("coupled", "robust"),
    "hold": ("decoupled", "hold"),
    "pd": ("decoupled", "pd"),
    "ce": ("decoupled", "ce"),
    "lqg": ("decoupled", "lqg"),
    "robust-decoupled+i": ("decoupled", "robust+i"),
    "robust-decoupled-taskQ": ("decoupled", "robust-taskQ"),
}
#: The comparison's required controllers (the options +i and -taskQ are extra).
BASE_CONTROLLERS = ("robust-decoupled", "robust-coupled", "hold", "pd", "ce", "lqg")
#: Today's design names -> the comparison's controller names.
DESIGNS = {"decoupled": "robust-decoupled", "coupled": "robust-coupled"}

_PD_CACHE: dict[str, Any] = {}


def pd_gains(ident: dict[str, Any], s: MapSettings, r_mm: float) -> Any:
    """The PD's gains at the pose (:func:`robq_sim.decoupling.baselines.tune_pd`), cached
    per identified model in the worker process."""
    import json as _json

    from robq_sim.decoupling.baselines import tune_pd

    models = [(np.array(ident["axes"][n]["A"]), np.array(ident["axes"][n]["B"])) for n in AXES]
    key = _json.dumps([[m[0].tolist(), m[1].tolist()] for m in models]) + f"|{r_mm!r}|{s.closed_loop_steps}"
    if key not in _PD_CACHE:
        _PD_CACHE[key] = tune_pd(models, s.dt, r_mm, np.diag(s.P0), s.closed_loop_steps)
    return _PD_CACHE[key]


def _law(law: str, backend: str, ident: dict[str, Any], s: MapSettings, r_mm: float) -> Any:
    from robq_sim.control import make_controller
    from robq_sim.decoupling.baselines import HoldController, TrackerPD

    if law == "hold":
        return HoldController()
    if law == "pd":
        g = pd_gains(ident, s, r_mm)
        return TrackerPD(g.kp, g.kd, s.dt)
    if law in ("robust", "robust-taskQ"):
        return make_controller("robust", backend, "clarabel")
    if law == "robust+i":
        from robq_sim.decoupling.baselines import IntegratingLaw

        return IntegratingLaw(make_controller("robust", backend, "clarabel"))
    return make_controller(law)


def law_probe(ident: dict[str, Any], s: MapSettings, backend: str = "fast",
              xs_mm: tuple[float, ...] = (0.1, 0.3, 1.0)) -> dict[str, Any]:
    """The robust law's decision at the pose, per axis: u for xhat = (x, 0) (a position
    offset at rest) with P = diag(P0) (the start set), for the identified W and the paper's
    diag(9, 25), under the paper's weights and the task weights; ``gain`` = u / x (1: the
    law keeps the offset, cancelling the servo's own position stiffness in
    x'' = a (u - x) - b x'; 0: u = 0; < 0: it pulls back)."""
    from robq_sim.control import make_controller
    from robq_sim.control.base import ControlStep
    from robq_sim.decoupling.baselines import TASK_Q

    ctrl = make_controller("robust", backend, "clarabel")
    P = np.diag(s.P0)
    out: dict[str, Any] = {"x_mm": list(xs_mm), "P": P.tolist()}
    for n in AXES:
        A, B = np.array(ident["axes"][n]["A"]), np.array(ident["axes"][n]["B"])
        row: dict[str, Any] = {}
        for wn, W in (("identified_W", np.array(ident["axes"][n]["W"])), ("paper_W", PAPER_W)):
            for qn, Qm in (("paper_weights", s.Q * np.eye(2)), ("task_weights", TASK_Q)):
                us = []
                for x in xs_mm:
                    ctrl.reset()
                    st = ControlStep(k=1, xhat=np.array([x, 0.0]), P=P, W=W, A=A, B=B, Q=Qm,
                                     R=s.R * np.eye(1))
                    us.append(float(ctrl.control(st).u[0]))
                row[f"{wn}/{qn}"] = {"u_mm": us, "gain": [u / x for u, x in zip(us, xs_mm, strict=True)]}
        out[n] = row
    return out


def closed_loop_case(plant: Any, ident: dict[str, Any], seed: int, design: str, s: MapSettings,
                     backend: str = "fast", path: str | None = None,
                     feed_mm_s: float | None = None) -> dict[str, Any]:
    """One closed-loop run at the pose (module docstring), holding it (``path`` None) or
    following ``path`` at ``feed_mm_s`` (:func:`path_task`); ``design`` "decoupled" |
    "coupled" (the robust law) or a :data:`CONTROLLERS` name. Returns J_o (the loops' own
    weights, the paper's Q = s.Q I, R = s.R), ``J_o_task`` and ``J_o_paper`` (recomputed
    from the true states and the commands: x(0)'Q x(0) + sum_k x(k+1)'Q x(k+1) + u(k)'R u(k),
    task Q = diag(1, 0.001), R = 1; paper Q = 0.001 I, R = 1), ``effort_share_paper`` (the
    sum of u'R u over J_o_paper), containment_rate, ``rms_um`` and ``max_um`` (the tool's
    Euclidean error from the reference after ``s.settle_s``), ``offset_um`` (per axis, its
    mean over that window), ``x0_um`` (the start), ``u_over_xhat`` (decoupled: per axis the
    least-squares gain of u on the estimate's position over that window: 1 keeps an
    offset, 0 is u = 0), ``tracker_bound_um`` (the tracker's error radius at the pose),
    tracking_rms_mm and tracking_final_rms_mm (all axes; the second half of the run),
    median_solve_ms (the three loops' sum when decoupled), steps, path, feed_mm_s, status."""
    from robq_sim.environment import Environment
    from robq_sim.noise import NoiseModel
    from robq_sim.output.recorders import TableRecorder
    from robq_sim.runner import run_loops
    from robq_sim.sets.ellipsoid import Ellipsoid

    t0 = time.perf_counter()
    name_ = DESIGNS.get(design, design)
    if name_ not in CONTROLLERS:
        raise RobqError(f"design: expected one of {['decoupled', 'coupled', *CONTROLLERS]}, found {design!r}")
    layout, law = CONTROLLERS[name_]
    tp = _tracked(plant, seed)
    r_mm = float(tp.tracker.radius_mm(tp.reference()))
    Q = s.Q * np.eye(2)
    initial = [Ellipsoid(np.array(s.xhat0), np.diag(s.P0)) for _ in AXES]
    loops, groups = _case_loops(layout, law, ident, s, backend, r_mm)
    task, steps = _case_task(tp, path, feed_mm_s, s)
    env = Environment(tp, task, NoiseModel("uniform"), initial, [Q] * 3, groups)
    env.seed(seed)
    rec = TableRecorder({}, [lp.model for lp in loops])
    err = run_loops(env, loops, steps, s.dt, [rec])
    out: dict[str, Any] = {"design": design, "controller": name_, "seed": seed, "path": path,
                           "feed_mm_s": None if feed_mm_s is None else float(feed_mm_s),
                           "status": "ok" if err is None else f"error: {type(err).__name__}: {err}"}
    summ, table = rec.summary, rec.table
    out["J_o"] = summ.get("J_o")
    out["containment_rate"] = summ.get("containment_rate")
    out["tracker_bound_um"] = 1000.0 * r_mm
    if law == "pd":
        g = pd_gains(ident, s, r_mm)
        out["pd_gains"] = {"kp": g.kp, "kd_s": g.kd, "rule": g.rule}
    if table is not None and table.num_rows:
        _case_statistics(out, table, layout, s)
    out["wall_s"] = time.perf_counter() - t0
    return out


def _case_loops(layout: str, law: str, ident: dict[str, Any], s: MapSettings, backend: str,
                r_mm: float) -> tuple[list[Any], Any]:
    """The case's loops (three per-axis ones, or one coupled over XYZ) and their groups."""
    from robq_sim.decoupling.baselines import TASK_Q
    from robq_sim.environment import block_diag
    from robq_sim.estimation.setmembership import SetMembershipFilter
    from robq_sim.loops import Loop, LoopModel
    from robq_sim.systems import DiscreteSystem

    P0 = np.diag(s.P0)
    xhat0 = np.array(s.xhat0)
    Q, R = s.Q * np.eye(2), s.R * np.eye(1)
    Qd = TASK_Q if law == "robust-taskQ" else Q  # the law's design weights
    C = np.array([[1.0, 0.0]])
    if layout == "decoupled":
        specs = [(n, np.array(ident["axes"][n]["A"]), np.array(ident["axes"][n]["B"]), C,
                  np.array(ident["axes"][n]["W"]), Qd, R, xhat0, P0) for n in AXES]
        groups = None
    else:
        c = ident["coupled"]
        specs = [("XYZ", np.array(c["A"]), np.array(c["B"]), block_diag(C, C, C), np.array(c["W"]),
                  block_diag(Q, Q, Q), block_diag(R, R, R), np.tile(xhat0, 3), 3.0 * block_diag(P0, P0, P0))]
        groups = [(0, 1, 2)]
    loops: list[Any] = []
    for name, A, B, Cm, W, Qm, Rm, x0, Pm in specs:
        ctrl = _law(law, backend, ident, s, r_mm)
        ctrl.reset()
        loops.append(Loop(LoopModel(name, DiscreteSystem(A, B, Cm), Qm, Rm, lambda k, W=W: W),
                          SetMembershipFilter(x0, Pm, criterion="volume", on_inconsistent="raise"), ctrl))
    return loops, groups


def _case_task(tp: Any, path: str | None, feed_mm_s: float | None, s: MapSettings) -> tuple[Any, int]:
    """The case's task (hold the reference, or follow ``path`` at ``feed_mm_s``, every point
    checked reachable) and its step count."""
    from robq_sim.tasks import Setpoint

    steps = s.closed_loop_steps
    if path is None:
        return Setpoint(tp.reference()), steps
    if feed_mm_s is None:
        raise RobqError("feed_mm_s: expected a feed rate in mm/s with a path, found None")
    task = path_task(path, feed_mm_s, tp.reference(), s)
    for i, pt in enumerate(task.points(1e-3)):
        tp.check_reference(pt, f"path (point {i} of the {path}, at {np.round(pt, 6).tolist()} m)")
    return task, max(steps, task.end_step + s.closed_loop_settle_steps)


def _case_statistics(out: dict[str, Any], table: Any, layout: str, s: MapSettings) -> None:
    """J_o under the task and the paper's weights, the tool error after settling, the law's
    closed-loop gain (decoupled), tracking and solve times, from the run's table into ``out``."""
    from robq_sim.decoupling.baselines import TASK_Q

    Q = s.Q * np.eye(2)
    axis = np.asarray(table.column("axis").to_pylist())
    if layout == "coupled":
        X = np.stack([np.stack([table.column(f"x_{2 * j + i}").to_numpy() for i in (0, 1)], axis=1)
                      for j in range(3)], axis=1)  # (N + 1, 3, 2)
        U = np.stack([table.column(f"u_{j}").to_numpy() for j in range(3)], axis=1)
        solve = table.column("solve_ms").to_numpy()
    else:
        X = np.stack([np.stack([table.column(f"x_{i}").to_numpy()[axis == n] for i in (0, 1)], axis=1)
                      for n in AXES], axis=1)
        U = np.stack([table.column("u_0").to_numpy()[axis == n] for n in AXES], axis=1)
        XH = np.stack([table.column("xhat_0").to_numpy()[axis == n] for n in AXES], axis=1)
        sm = np.stack([table.column("solve_ms").to_numpy()[axis == n] for n in AXES], axis=1)
        solve = np.sum(sm, axis=1)
    pos = X[:, :, 0]
    Uf = np.nan_to_num(U[:-1]) if U.shape[0] == X.shape[0] else np.nan_to_num(U)
    for label, Qw in (("task", TASK_Q), ("paper", Q)):
        xq = float(np.einsum("kji,il,kjl->", X, Qw, X))
        uq = float(s.R * np.sum(Uf**2))
        out[f"J_o_{label}"] = xq + uq
        if label == "paper":
            out["effort_share_paper"] = uq / (xq + uq) if xq + uq > 0 else None
    k_settle = min(round(s.settle_s / s.dt), pos.shape[0] - 1)
    tail = pos[k_settle:]
    err_um = 1000.0 * np.linalg.norm(tail, axis=1)
    out["settle_s"] = s.settle_s
    out["rms_um"] = float(np.sqrt(np.mean(err_um**2)))
    out["max_um"] = float(np.max(err_um))
    out["offset_um"] = (1000.0 * np.mean(tail, axis=0)).tolist()
    out["x0_um"] = (1000.0 * pos[0]).tolist()
    if layout == "decoupled":  # the law's gain in closed loop: u on xhat's position, settled window
        xh = XH[k_settle:U.shape[0]]
        uu = np.nan_to_num(U[k_settle:])[: xh.shape[0]]
        den = np.sum(xh * xh, axis=0)
        out["u_over_xhat"] = [float(v) if d > 0 else None
                              for v, d in zip(np.sum(uu * xh, axis=0) / np.where(den > 0, den, 1.0), den,
                                              strict=True)]
    out["tracking_rms_mm"] = float(np.sqrt(np.mean(np.sum(pos**2, axis=1))))
    out["tracking_final_rms_mm"] = float(np.sqrt(np.mean(np.sum(pos[pos.shape[0] // 2:] ** 2, axis=1))))
    out["median_solve_ms"] = float(np.nanmedian(solve)) if np.any(np.isfinite(solve)) else None
    out["steps"] = int(pos.shape[0] - 1)
