"""An identification experiment on an arm plant: designed excitation around a tool pose,
then the per-axis fits, the coupled fit and W, validated on data held out from every fit.

:func:`run_experiment` is a pure function of (plant config or factory, pose, settings,
seed, payload): it builds its own plant, so a decoupling map can call it per pose on Dask
workers (the configs are frozen dataclasses and pickle). Units: mm, mm/s, s, kg.

The experiments (each from rest at the pose, x(0) = 0):

- ``"X"``, ``"Y"``, ``"Z"``: a multisine on that axis' command, the others held at 0;
- ``"XYZ"`` (and ``"XYZ-2"``, ... up to ``settings.joint_experiments``): multisines on all
  three at once, on interleaved DFT lines (exactly uncorrelated over a period, see
  :mod:`robq_sim.identify.excitation`), each with its own random phases;
- ``"step-X"``, ``"step-Y"``, ``"step-Z"`` (``settings.step_experiments``): a square wave
  of command steps on one axis, and ``"step-+++"``, ``"step-++-"``, ``"step-+-+"``,
  ``"step--++"``: on all three at once with those relative signs, for W only (see
  :class:`ExperimentSettings`);
- ``"validation"``: all three at once again, with a different seed (other random phases:
  a signal no fit has seen), used only to validate.

Records hold, with ``settings.data = "truth"`` (default), the plant's true per-axis state
[deviation from the pose mm, velocity mm/s] (the tool velocity J(q) q' from the physics, see
:mod:`robq_sim.identify.records`) and the commands u (mm). With ``data = "tracker"`` they
hold what a real cell has instead: the laser tracker's readings of the tool position (its
bounded error drawn from a stream seeded by the experiment's seed, the tracker latency
``settings.tracker_latency_steps`` periods) minus the pose or the moving reference, and the
velocity by central differences of those readings ((y(k+1) - y(k-1)) / 2T; one-sided at the
ends). The per-joint closed-loop bandwidths of a servo plant are measured too
(:func:`robq_sim.identify.joints.joint_bandwidths`).

Axis j's (a, b) is fitted on its own experiment (the clean single-input
response) through the exact ZOH by one-step prediction error. W_j is the margin times the
minimum-volume centred ellipsoid of axis j's one-step residuals over every fit experiment
(its own, the other axes' and the joint ones), so it covers what axis j receives from the
others as well as its own model error; its validation max d'W^-1 d is taken on the
``"validation"`` experiment. The coupled 6-state, 3-input model is fitted on all the fit
experiments and validated on the same held-out one.

Cross coupling (3, 3), row i = responding axis, column j = excited axis, in % of axis j's
own response in experiment j: ``cross_peak_pct`` by peak |x_i| in time, ``cross_gain_pct``
by the mean DFT magnitude ratio over axis j's excited lines (gain over the band).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from robq_sim.arrays import Array
from robq_sim.checks import as_scalar, as_vector
from robq_sim.errors import InputError
from robq_sim.identify.axis import AxisFit, fit_axis, one_step_residuals
from robq_sim.identify.coupled import CoupledFit, fit_coupled
from robq_sim.identify.disturbance import DEFAULT_MARGIN, DisturbanceBound, fit_disturbance_bound
from robq_sim.identify.excitation import Excitation, multisine
from robq_sim.identify.records import Record, axis_record

__all__ = [
    "AXES",
    "ExperimentResult",
    "ExperimentSettings",
    "Payload",
    "PlantFactory",
    "add_payload",
    "make_arm_plant",
    "run_experiment",
    "tracker_record",
]

AXES = ("X", "Y", "Z")


class ArmLike(Protocol):
    """What an experiment needs of a plant (ArmPlant and ServoPlant both have it)."""

    model: Any
    config: Any
    setpoint: Array

    def reset(self, x0: ArrayLike) -> None: ...

    def step(self, u_mm: ArrayLike) -> None: ...

    def axis_states(self) -> Array: ...


#: ``factory(pose (3,) m or None) -> plant`` for plants not built from a config.
PlantFactory = Callable[[tuple[float, float, float] | None], ArmLike]


@dataclass(frozen=True)
class Payload:
    """A payload on the tool: ``mass_kg`` and principal inertia ``inertia_kg_m2`` (3,)
    about its centre of mass, placed at the tool body's centre of mass (the added mass moves
    nothing, so the combined inertia is the sum in the body's inertial frame)."""

    mass_kg: float
    inertia_kg_m2: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        m = as_scalar("payload.mass_kg", self.mass_kg, nonnegative=True)
        inertia = as_vector("payload.inertia_kg_m2", self.inertia_kg_m2, 3)
        if not np.all(inertia >= 0):
            raise InputError(f"payload.inertia_kg_m2: expected values >= 0, found {inertia.tolist()}")
        object.__setattr__(self, "mass_kg", m)
        object.__setattr__(self, "inertia_kg_m2", tuple(float(v) for v in inertia))


@dataclass(frozen=True)
class ExperimentSettings:
    """The excitation and the fits: multisine ``amplitude_mm`` (peak per excited axis) over
    ``band_hz`` (lo, hi) Hz, period ``n_period`` samples repeated ``periods`` times (every
    experiment is ``n_period * periods`` control periods); the first ``settle_periods`` of
    them are discarded (the start from rest is a transient the periodic signal is not);
    ``margin`` the factor on W's shape (>= 1); ``joint_experiments`` the number of
    all-axes fit experiments (each with its own random phases: the cross-axis residuals
    depend on how the axes' motions combine, so W needs several combinations to cover
    them); ``step_experiments``: also, per axis, a square wave between 0 and
    ``amplitude_mm`` (steps from rest every n_period / 2 samples), alone and on all three
    axes at once with every relative sign, in W's data (not in the (a, b) fit): a closed
    loop's first correction is a command step from rest, where the command filter's lag is
    largest against the second-order model, and W covers it only if it has seen one.
    ``data``: "truth" (the plant's states) or "tracker" (the tracker's readings, module
    docstring), read with ``tracker_latency_steps`` periods of latency (>= 0)."""

    amplitude_mm: float = 2.0
    band_hz: tuple[float, float] = (0.2, 8.0)
    n_period: int = 250
    periods: int = 3
    settle_periods: int = 0
    margin: float = DEFAULT_MARGIN
    joint_experiments: int = 3
    step_experiments: bool = True
    data: str = "truth"
    tracker_latency_steps: int = 0

    def __post_init__(self) -> None:
        as_scalar("amplitude_mm", self.amplitude_mm, positive=True)
        if not isinstance(self.band_hz, tuple | list) or len(self.band_hz) != 2:
            raise InputError(f"band_hz: expected (lo, hi) in Hz, found {self.band_hz!r}")
        object.__setattr__(self, "band_hz", (float(self.band_hz[0]), float(self.band_hz[1])))
        for name, lo in (("n_period", 4), ("periods", 1), ("settle_periods", 0), ("joint_experiments", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise InputError(f"{name}: expected a whole number >= {lo}, found {v!r}")
        if self.data not in ("truth", "tracker"):
            raise InputError(f"data: expected 'truth' or 'tracker', found {self.data!r}")
        lat = self.tracker_latency_steps
        if isinstance(lat, bool) or not isinstance(lat, int) or lat < 0:
            raise InputError(f"tracker_latency_steps: expected a whole number >= 0, found {lat!r}")
        if not isinstance(self.step_experiments, bool):
            raise InputError(f"step_experiments: expected true or false, found {self.step_experiments!r}")
        if self.settle_periods >= self.periods:
            raise InputError(
                f"settle_periods: expected fewer than periods={self.periods}, found {self.settle_periods}"
            )
        if not as_scalar("margin", self.margin) >= 1.0:
            raise InputError(f"margin: expected a factor >= 1 on the shape, found {self.margin!r}")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["band_hz"] = list(self.band_hz)
        return d


@dataclass(frozen=True)
class ExperimentResult:
    """One pose's identification. ``pose_m`` (3,) the tool position; ``inner_loop``;
    ``T`` s; ``seed``; ``settings``; ``payload`` (None: none); ``task`` the path's
    description (None: at rest); ``excitations`` and ``records`` by experiment name
    (module docstring; records (N + 1, 6) states and (N, 3) commands), ``fit_experiments``
    the names W is fitted on; ``fits`` and ``bounds`` by axis "X", "Y", "Z"; ``coupled``;
    ``cross_peak_pct`` and ``cross_gain_pct`` (3, 3) (module docstring); ``joints`` the
    per-joint bandwidths (:class:`~robq_sim.identify.joints.JointBandwidths`, None without
    joint loops); ``servo`` the plant's ``describe()`` (parameters and sources)."""

    pose_m: tuple[float, float, float]
    inner_loop: str
    T: float
    seed: int
    settings: ExperimentSettings
    payload: Payload | None
    task: Mapping[str, Any] | None
    excitations: Mapping[str, Excitation]
    fit_experiments: tuple[str, ...]
    records: Mapping[str, Record]
    fits: Mapping[str, AxisFit]
    bounds: Mapping[str, DisturbanceBound]
    coupled: CoupledFit
    cross_peak_pct: Array = field(repr=False)
    cross_gain_pct: Array = field(repr=False)
    joints: Any = None
    servo: Mapping[str, Any] | None = None

    def axis_records(self, axis: str, experiments: tuple[str, ...] | None = None) -> list[Record]:
        """Axis ``axis``' part of the named experiments' records (default: the fit ones)."""
        j = AXES.index(axis)
        names = self.fit_experiments if experiments is None else experiments
        return [axis_record(self.records[e], j) for e in names]

    def summary(self) -> dict[str, Any]:
        """Per axis a, b, held-out NRMSE and VAF, W and its validation max (plain floats)."""
        out: dict[str, Any] = {}
        for nm in AXES:
            f, wb = self.fits[nm], self.bounds[nm]
            out[nm] = {
                "a": f.a, "b": f.b,
                "nrmse_validation": f.quality_validation.nrmse,
                "vaf_validation_pct": f.quality_validation.vaf_pct,
                "W": np.asarray(wb.W).tolist(),
                "validation_max": wb.validation_max,
            }
        return out


def make_arm_plant(config: Any, pose_m: tuple[float, float, float] | None) -> ArmLike:
    """The arm plant of an inner loop's config (built through
    :data:`robq_sim.plants.inner_loops.INNER_LOOPS`) with its setpoint at ``pose_m`` (None:
    the config's)."""
    from robq_sim.plants.inner_loops import make_arm

    if pose_m is not None and dataclasses.is_dataclass(config):
        config = dataclasses.replace(config, setpoint=tuple(pose_m))  # type: ignore[type-var]
    return make_arm(config)  # type: ignore[no-any-return]


def add_payload(plant: Any, payload: Payload) -> None:
    """Add ``payload`` to the tool body of ``plant``'s MuJoCo model in place (mass, inertia;
    derived constants recomputed with ``mj_setConst``): the body of the plant's robot's tool
    link (the UR5's ``tool0`` for the inverse-dynamics arm). Gravity compensation, where
    enabled, compensates the payload too (MuJoCo's gravcomp acts on the body mass)."""
    import mujoco

    from robq_sim.plants.arm_model import TOOL_BODY

    m = plant.model
    robot = getattr(plant, "robot", None)
    bid = m.body(robot.tool_link if robot is not None else TOOL_BODY).id
    m.body_mass[bid] += payload.mass_kg
    m.body_inertia[bid] += np.asarray(payload.inertia_kg_m2)
    d = mujoco.MjData(m)
    mujoco.mj_setConst(m, d)


def _run(plant: ArmLike, signal: Array) -> tuple[Record, Array, Array]:
    """(record of true states, tool positions (N + 1, 3) m = setpoint + deviation, the
    references (N + 1, 3) m: the setpoint)."""
    plant.reset(np.zeros((3, 2)))
    N = signal.shape[0]
    X = np.empty((N + 1, 6))
    X[0] = plant.axis_states().ravel()
    for k in range(N):
        plant.step(signal[k])
        X[k + 1] = plant.axis_states().ravel()
    ref = np.broadcast_to(np.asarray(plant.setpoint, dtype=float), (N + 1, 3)).copy()
    return Record(X, signal.copy()), ref + X[:, 0::2] / 1000.0, ref


def _run_path(plant: Any, task: Any, signal: Array) -> tuple[Record, Array, Array]:
    """The experiment along a moving reference: ``plant`` a TrackedArmPlant following
    ``task.motion(k)`` (its feed-forward as in a run), states the deviation from it."""
    plant.follow(task.motion(0))
    plant.reset([np.zeros(2)] * 3)
    N = signal.shape[0]
    X = np.empty((N + 1, 6))
    P = np.empty((N + 1, 3))
    R = np.empty((N + 1, 3))
    X[0] = np.concatenate(plant.states())
    P[0], R[0] = plant.arm.tool_position(), task.motion(0).position
    for k in range(N):
        plant.follow(task.motion(k + 1))
        plant.step([signal[k, j:j + 1] for j in range(3)], None)
        X[k + 1] = np.concatenate(plant.states())
        P[k + 1], R[k + 1] = plant.arm.tool_position(), task.motion(k + 1).position
    return Record(X, signal.copy()), P, R


def tracker_record(record: Record, positions: Array, references: Array, tracker: Any,
                   rng: np.random.Generator, latency_steps: int, T: float) -> Record:
    """The record a real cell has, from a record of the true states.

    Parameters
    ----------
    record : Record
        The experiment's record (its commands are kept).
    positions, references : ndarray
        (N + 1, 3) m: the tool positions and the references (pose or moving reference).
    tracker : LaserTracker
        The tracker that reads the positions.
    rng : numpy.random.Generator
        The stream of the tracker's error draws.
    latency_steps : int
        Sample k reads the position at k - latency_steps (the first position before that).
    T : float
        The sample period, s.

    Returns
    -------
    Record
        States per axis [reading - reference mm, its central difference mm/s (one-sided at
        the ends)], the commands as they were.
    """
    N1 = positions.shape[0]
    y = np.empty((N1, 3))
    for k in range(N1):
        p = positions[max(k - latency_steps, 0)]
        y[k] = tracker.reading_of(p, tracker.radius_of(p), rng) - references[k] * 1000.0
    v = np.empty_like(y)
    v[1:-1] = (y[2:] - y[:-2]) / (2.0 * T)
    v[0] = (y[1] - y[0]) / T
    v[-1] = (y[-1] - y[-2]) / T
    X = np.empty((N1, 6))
    X[:, 0::2] = y
    X[:, 1::2] = v
    return Record(X, record.inputs.copy())


def _cross(records: Mapping[str, Record], ex: Mapping[str, Excitation]) -> tuple[Array, Array]:
    """(peak %, band gain %) (3, 3) from the single-axis experiments (module docstring).
    Each record spans whole multisine periods, so every excited line is one DFT bin."""
    peak = np.zeros((3, 3))
    gain = np.zeros((3, 3))
    for j, nm in enumerate(AXES):
        r, e = records[nm], ex[nm]
        pos = r.states[1:, 0::2]  # (N, 3) positions
        peak[:, j] = 100.0 * np.max(np.abs(pos), axis=0) / np.max(np.abs(pos[:, j]))
        N = pos.shape[0]
        F = np.fft.rfft(pos, axis=0)
        bins = np.rint(e.lines_hz[0] * N * e.T).astype(int)
        mag = np.abs(F[bins])
        gain[:, j] = 100.0 * np.mean(mag / mag[:, j:j + 1], axis=0)
    return peak, gain


def run_experiment(
    plant: Any,
    pose_m: ArrayLike | None = None,
    settings: ExperimentSettings | None = None,
    seed: int = 0,
    payload: Payload | None = None,
    task: Any = None,
    progress: Callable[[str, int], None] | None = None,
) -> ExperimentResult:
    """Identify the arm around the tool position ``pose_m`` (3,) m (None: the config's
    setpoint). ``plant``: an ``ArmConfig`` (inverse dynamics) or ``ServoConfig`` (joint
    servo), or a :data:`PlantFactory`. ``seed`` sets the multisines' random phases (the
    result is the same for the same arguments, bit for bit). ``task``: a path task
    (:class:`robq_sim.tasks.paths.Path`, built around the same pose) to run every experiment
    along its moving reference, with the run's feed-forward, so W covers the path's
    residuals too. ``progress(name, total)`` is called after each experiment (name, the
    number of experiments). See the module docstring."""
    st = settings if settings is not None else ExperimentSettings()
    if not isinstance(st, ExperimentSettings):
        raise InputError(f"settings: expected ExperimentSettings, found {type(st).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise InputError(f"seed: expected a whole number >= 0, found {seed!r}")
    seed = int(seed)
    pose: tuple[float, float, float] | None = None
    if pose_m is not None:
        pv = as_vector("pose_m", pose_m, 3)
        pose = (float(pv[0]), float(pv[1]), float(pv[2]))
    if payload is not None and not isinstance(payload, Payload):
        raise InputError(f"payload: expected a Payload or None, found {type(payload).__name__}")
    arm, tracked = _experiment_arm(plant, pose, task)
    if payload is not None:
        add_payload(arm, payload)
    T = float(arm.config.control_period)
    ex = _excitations(st, T, seed)
    fit_names = tuple(nm for nm in ex if nm != "validation")
    records = _records(arm, tracked, task, ex, st, seed, T, progress)
    val = records["validation"]
    fits: dict[str, AxisFit] = {}
    bounds: dict[str, DisturbanceBound] = {}
    for j, nm in enumerate(AXES):
        own = axis_record(records[nm], j)
        f = fit_axis(own, T, validation=axis_record(val, j))
        fits[nm] = f
        res_fit = np.concatenate([one_step_residuals(axis_record(records[e], j), f.A, f.B)
                                  for e in fit_names])
        res_val = one_step_residuals(axis_record(val, j), f.A, f.B)
        bounds[nm] = fit_disturbance_bound(res_fit, res_val, margin=st.margin)
    coupled = fit_coupled([records[e] for e in fit_names], validation=val, axes=3)
    peak, gain = _cross(records, ex)
    if not (np.all(np.isfinite(peak)) and np.all(np.isfinite(gain))):
        raise InputError("experiment: the on-axis response was zero; the axis did not move")
    pose_out = pose if pose is not None else tuple(float(v) for v in arm.setpoint)
    from robq_sim.identify.joints import joint_bandwidths

    joints = joint_bandwidths(arm)
    return ExperimentResult(
        pose_m=pose_out,  # type: ignore[arg-type]
        inner_loop=str(getattr(arm, "inner_loop", "inverse-dynamics")),
        T=T,
        seed=seed,
        settings=st,
        payload=payload,
        task=None if tracked is None else dict(task.describe()),
        excitations=ex,
        fit_experiments=fit_names,
        records=records,
        fits=fits,
        bounds=bounds,
        coupled=coupled,
        cross_peak_pct=peak,
        cross_gain_pct=gain,
        joints=joints,
        servo=arm.describe() if hasattr(arm, "describe") else None,
    )


def _experiment_arm(plant: Any, pose: tuple[float, float, float] | None, task: Any) -> tuple[Any, Any]:
    """(the arm plant, the tracked plant running a moving reference or None) at ``pose``."""
    tracked: Any = None
    if task is not None and task.motion(0) is not None:
        if callable(plant):
            raise InputError("task: a moving reference needs a plant config (ArmConfig or ServoConfig)")
        from robq_sim.plants.arm_run import TrackedArmPlant

        cfg = dataclasses.replace(plant, setpoint=pose) if pose is not None else plant
        tracked = TrackedArmPlant(cfg)
        arm = tracked.arm
    else:
        arm = plant(pose) if callable(plant) else make_arm_plant(plant, pose)
    return arm, tracked


def _excitations(st: ExperimentSettings, T: float, seed: int) -> dict[str, Excitation]:
    """Every experiment's excitation by name, in the order they run: a multisine per axis,
    on all three, the validation multisine, the further joint draws, then the steps."""
    seeds = np.random.SeedSequence(seed).generate_state(4 + st.joint_experiments)
    ex: dict[str, Excitation] = {}
    for j, nm in enumerate(AXES):
        ex[nm] = multisine(st.n_period, T, st.amplitude_mm, st.band_hz, periods=st.periods, m=3,
                           active=(j,), phases="random", seed=int(seeds[j]))
    ex["XYZ"] = multisine(st.n_period, T, st.amplitude_mm, st.band_hz, periods=st.periods, m=3,
                          phases="random", seed=int(seeds[3]))
    ex["validation"] = multisine(st.n_period, T, st.amplitude_mm, st.band_hz, periods=st.periods, m=3,
                                 phases="random", seed=int(seeds[4]))
    for i in range(2, st.joint_experiments + 1):
        ex[f"XYZ-{i}"] = multisine(st.n_period, T, st.amplitude_mm, st.band_hz, periods=st.periods, m=3,
                                   phases="random", seed=int(seeds[3 + i]))
    if st.step_experiments:
        ex.update(_step_excitations(st, T, seed))
    return ex


def _step_excitations(st: ExperimentSettings, T: float, seed: int) -> dict[str, Excitation]:
    """Square-wave command steps on each axis alone, then on all three with every relative sign."""
    ex: dict[str, Excitation] = {}
    n_half = max(st.n_period // 2, 1)
    k = np.arange(st.n_period * st.periods)
    square = np.where((k // n_half) % 2 == 0, st.amplitude_mm, 0.0)
    for j, nm in enumerate(AXES):
        sig = np.zeros((k.size, 3))
        sig[:, j] = square
        ex[f"step-{nm}"] = Excitation(sig, T, (1.0 / (2 * n_half * T), 0.5 / T), st.amplitude_mm,
                                      "steps", (j,), seed)
    for signs in ((1, 1, 1), (1, 1, -1), (1, -1, 1), (-1, 1, 1)):  # every relative sign
        sig = np.outer(square, np.asarray(signs, dtype=float))
        name = "step-" + "".join("+" if v > 0 else "-" for v in signs)
        ex[name] = Excitation(sig, T, (1.0 / (2 * n_half * T), 0.5 / T), st.amplitude_mm,
                              "steps", (0, 1, 2), seed)
    return ex


def _records(arm: Any, tracked: Any, task: Any, ex: dict[str, Excitation], st: ExperimentSettings,
             seed: int, T: float, progress: Callable[[str, int], None] | None) -> dict[str, Record]:
    """Run every experiment (along the task's reference where ``tracked``), read by the
    tracker where the settings say so, the settling periods dropped."""
    skip = st.settle_periods * st.n_period
    records: dict[str, Record] = {}
    tracker: Any = None
    if st.data == "tracker":
        from robq_sim.plants.tracker import LaserTracker

        tracker = LaserTracker(arm.tracker_position)
        trng = np.random.default_rng(np.random.SeedSequence([seed, 0x7AC]))
    for nm, e in ex.items():
        r, P, R = _run(arm, e.signal) if tracked is None else _run_path(tracked, task, e.signal)
        if tracker is not None:
            r = tracker_record(r, P, R, tracker, trng, st.tracker_latency_steps, T)
        records[nm] = Record(r.states[skip:], r.inputs[skip:]) if skip else r
        if progress is not None:
            progress(nm, len(ex))
    return records
