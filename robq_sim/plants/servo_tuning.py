"""Measuring the joint-servo arm per Cartesian axis: step responses, (a, b) fits, bandwidth.

A small step ``amp_mm`` on one Cartesian axis' command (the others held) from rest at a pose;
the sampled response of that axis is fitted, by least squares (``scipy.optimize``), to the
exact zero-order-hold step response of the per-axis model x'' = a (u - x) - b x' (u held
over each period T, sampled every T). The -3 dB bandwidth is that of the fitted model:
|a / (a - w^2 + i b w)| = 1/sqrt(2) at w^2 = (a - b^2/2) + sqrt((a - b^2/2)^2 + a^2).
The peak cross response of axis i to a step on axis j is max_k |x_i(k)| / amp as a percentage.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from robq_sim.checks import as_scalar, as_vector
from robq_sim.errors import InputError

__all__ = [
    "DEFAULT_WN",
    "DEFAULT_ZETA",
    "AxisFit",
    "FrequencyResponse",
    "StepStudy",
    "bandwidth_3db",
    "fit_second_order",
    "frequency_response",
    "loop_speed",
    "pd_gains",
    "step_study",
    "zoh_step_response",
]

Array = NDArray[np.float64]
AXES = ("X", "Y", "Z")
#: Joint natural frequencies (rad/s) and damping ratio behind ServoConfig's default gains.
DEFAULT_WN: tuple[float, ...] = (30.0, 42.0, 60.0, 70.0, 70.0, 70.0)
DEFAULT_ZETA = 0.75


def pd_gains(plant: object, wn: ArrayLike = DEFAULT_WN, zeta: float = DEFAULT_ZETA) -> tuple[Array, Array]:
    """(kp (6,) N m/rad, kv (6,) N m s/rad) giving each joint alone the natural frequency wn_j
    (rad/s) and damping ratio zeta: kp = wn^2 I, kv = 2 zeta wn I - damping, where I (6,) is the
    diagonal of the joint-space inertia (armature included) at the plant's home pose."""
    import mujoco

    w = as_vector("wn", wn, 6)
    z = as_scalar("zeta", zeta, positive=True)
    m = plant.model  # type: ignore[attr-defined]
    d = mujoco.MjData(m)
    d.qpos[:] = plant.config.home_qpos  # type: ignore[attr-defined]
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    inertia = np.diag(M).copy()
    return w * w * inertia, 2.0 * z * w * inertia - m.dof_damping


class AxisFit(NamedTuple):
    """a 1/s^2, b 1/s, bandwidth rad/s (-3 dB of the fit), nrmse (fit residual / response
    range), final_error (|1 - x(end)/amp|, the fraction of the step not reached at the end)."""

    a: float
    b: float
    bandwidth: float
    nrmse: float
    final_error: float


class StepStudy(NamedTuple):
    """fits: per commanded axis; cross_pct (3, 3): row j = step on axis j, column i = peak
    |x_i| / amp in % (the diagonal is the on-axis peak); orientation_max rad over all steps."""

    fits: tuple[AxisFit, AxisFit, AxisFit]
    cross_pct: Array
    orientation_max: float


def bandwidth_3db(a: float, b: float) -> float:
    """-3 dB bandwidth (rad/s) of a / (s^2 + b s + a)."""
    c = a - 0.5 * b * b
    return math.sqrt(c + math.sqrt(c * c + a * a))


def zoh_step_response(a: float, b: float, T: float, n: int) -> Array:
    """Samples x(kT), k = 0..n, of x'' = a (1 - x) - b x' from rest (exact, unit step)."""
    from scipy.linalg import expm  # scipy imported where used (import cost)

    A = np.array([[0.0, 1.0], [-a, -b]])
    B = np.array([0.0, a])
    M = np.zeros((3, 3))
    M[:2, :2] = A * T
    M[:2, 2] = B * T
    E = expm(M)
    Ad, Bd = E[:2, :2], E[:2, 2]
    z = np.zeros(2)
    out = np.empty(n + 1)
    out[0] = 0.0
    for k in range(n):
        z = Ad @ z + Bd
        out[k + 1] = z[0]
    return out


def fit_second_order(y: ArrayLike, T: float, a0: float = 1000.0, b0: float = 40.0) -> AxisFit:
    """Least-squares (a, b) of the unit-step samples ``y`` (n + 1,) (x(0) = 0) at period T s."""
    from scipy.optimize import least_squares

    yy = as_vector("y", y)
    T = as_scalar("T", T, positive=True)
    if yy.size < 5:
        raise InputError(f"y: expected at least 5 samples, found {yy.size}")
    n = yy.size - 1

    def resid(p: Array) -> Array:
        return zoh_step_response(math.exp(p[0]), math.exp(p[1]), T, n) - yy

    sol = least_squares(resid, np.log([a0, b0]), method="lm", xtol=1e-12, ftol=1e-12)
    a, b = (float(math.exp(v)) for v in sol.x)
    rng = float(np.ptp(yy)) or 1.0
    nrmse = float(np.sqrt(np.mean(sol.fun**2))) / rng
    return AxisFit(a, b, bandwidth_3db(a, b), nrmse, abs(1.0 - float(yy[-1])))


def step_study(plant: object, amp_mm: float = 1.0, n: int = 60) -> StepStudy:
    """Per axis: reset ``plant`` (a ServoPlant or ArmPlant) at rest, command ``amp_mm`` on that
    axis for ``n`` periods; fit (a, b), record peak cross responses and the orientation error."""
    amp = as_scalar("amp_mm", amp_mm, positive=True)
    T = plant.config.control_period  # type: ignore[attr-defined]
    fits = []
    cross = np.zeros((3, 3))
    omax = 0.0
    for j in range(3):
        plant.reset(np.zeros((3, 2)))  # type: ignore[attr-defined]
        u = np.zeros(3)
        u[j] = amp
        xs = np.empty((n + 1, 3))
        xs[0] = plant.axis_states()[:, 0]  # type: ignore[attr-defined]
        for k in range(n):
            plant.step(u)  # type: ignore[attr-defined]
            xs[k + 1] = plant.axis_states()[:, 0]  # type: ignore[attr-defined]
            omax = max(omax, plant.orientation_error())  # type: ignore[attr-defined]
        cross[j] = np.max(np.abs(xs), axis=0) / amp * 100.0
        fits.append(fit_second_order(xs[:, j] / amp, T))
    return StepStudy((fits[0], fits[1], fits[2]), cross, omax)


#: Poses of the cross-coupling study besides the home pose: tool positions (m), tool down.
STUDY_SETPOINTS: tuple[tuple[float, float, float], ...] = (
    (0.35, -0.30, 0.30),
    (0.65, 0.25, 0.55),
    (0.25, 0.40, 0.20),
)


class FrequencyResponse(NamedTuple):
    """omega (n,) rad/s; gain (n, 3): |X_i / U_j| for the driven axis j, per axis i;
    bandwidth rad/s: where the driven axis' gain first falls below 1/sqrt(2) (log-interpolated;
    nan if it never does)."""

    omega: Array
    gain: Array
    bandwidth: float


def frequency_response(
    plant: object,
    axis: int,
    omega: ArrayLike,
    amp_mm: float = 0.5,
    periods: int = 4,
    settle: int = 2,
) -> FrequencyResponse:
    """Sine tests on one axis' command: u_j = amp sin(w k T), the others held at 0; per
    frequency, run ``settle + periods`` sine periods from rest and fit a sine and cosine of w
    (least squares) to the last ``periods`` of every axis' position."""
    w = as_vector("omega", omega)
    amp = as_scalar("amp_mm", amp_mm, positive=True)
    if axis not in (0, 1, 2):
        raise InputError(f"axis: expected 0, 1 or 2, found {axis!r}")
    T = plant.config.control_period  # type: ignore[attr-defined]
    gain = np.empty((w.size, 3))
    for i, wi in enumerate(w):
        n_per = 2.0 * math.pi / (wi * T)
        n_fit = math.ceil(periods * n_per)
        n_all = math.ceil(settle * n_per) + n_fit
        plant.reset(np.zeros((3, 2)))  # type: ignore[attr-defined]
        u = np.zeros(3)
        xs = np.empty((n_all, 3))
        for k in range(n_all):
            u[axis] = amp * math.sin(wi * k * T)
            plant.step(u)  # type: ignore[attr-defined]
            xs[k] = plant.axis_states()[:, 0]  # type: ignore[attr-defined]
        # x(k) is sampled at (k + 1) T; the phase does not matter for the gain.
        t = (np.arange(n_all - n_fit, n_all) + 1) * T
        basis = np.column_stack([np.sin(wi * t), np.cos(wi * t), np.ones_like(t)])
        coef, *_ = np.linalg.lstsq(basis, xs[n_all - n_fit :], rcond=None)
        gain[i] = np.hypot(coef[0], coef[1]) / amp
    g = gain[:, axis]
    bw = math.nan
    below = np.nonzero(g < 1.0 / math.sqrt(2.0))[0]
    if below.size and below[0] > 0:
        k = below[0]
        lg = np.log(g[k - 1 : k + 1])
        lw = np.log(w[k - 1 : k + 1])
        target = math.log(1.0 / math.sqrt(2.0))
        bw = float(math.exp(lw[0] + (target - lg[0]) * (lw[1] - lw[0]) / (lg[1] - lg[0])))
    return FrequencyResponse(w, gain, bw)


def loop_speed(steps: int = 1000, repeats: int = 2) -> dict[str, dict[str, float]]:
    """Whole closed loops of the ``arm`` scenario (filters, robust controllers, tracker, table
    rows), once on the inverse-dynamics ArmPlant and once on the joint-servo plant, alternated
    ``repeats`` times; per inner loop the best compute time s, the real-time factor and the
    containment rate. Until ``[arm] inner_loop`` is wired into the runner, the servo run swaps
    the plant class inside :mod:`robq_sim.plants.arm_run` (``unittest.mock.patch``), with the
    scenario's control period, physics step, setpoint, tracker, force bound and home pose."""
    from unittest import mock

    from robq_sim.plants import arm_run
    from robq_sim.plants.servo import ServoConfig, ServoPlant
    from robq_sim.runner import run

    def servo_factory(cfg: Any) -> ServoPlant:
        return ServoPlant(
            ServoConfig(
                physics_dt=cfg.physics_dt,
                control_period=cfg.control_period,
                setpoint=cfg.setpoint,
                tracker_position=cfg.tracker_position,
                force_bound=cfg.force_bound,
                home_qpos=cfg.home_qpos,
            )
        )

    out: dict[str, dict[str, float]] = {}
    for _ in range(repeats):
        for name in ("inverse-dynamics", "joint-servo"):
            if name == "joint-servo":
                with mock.patch.object(arm_run, "ArmPlant", servo_factory):
                    r = run("arm", seed=3, steps=steps, figures=False, progress=False)
            else:
                r = run("arm", seed=3, steps=steps, figures=False, progress=False)
            comp = float(r.summary["compute_s"])
            best = out.get(name, {}).get("compute_s", math.inf)
            if comp < best:
                sim_s = steps * float(r.summary["dt"])
                out[name] = {
                    "compute_s": comp,
                    "realtime_factor": sim_s / comp,
                    "containment_rate": float(r.summary["containment_rate"]),
                }
    return out


def main() -> None:
    """Print the step study at the home pose and at :data:`STUDY_SETPOINTS`, the IK solvers'
    time per call and accuracy, and the wall time of 1,000 control steps
    (``python -m robq_sim.plants.servo_tuning``)."""
    import time

    from robq_sim.plants.servo import ServoConfig, ServoPlant

    poses: list[tuple[float, float, float] | None] = [None, *STUDY_SETPOINTS]
    for sp in poses:
        plant = ServoPlant(ServoConfig(setpoint=sp))
        smin = float(np.linalg.svd(plant._jac(), compute_uv=False)[-1])
        study = step_study(plant)
        where = np.round(plant.setpoint, 4).tolist()
        print(f"pose {where} m (sigma_min {smin:.3f}), 1 mm steps:")
        for name, f in zip(AXES, study.fits, strict=True):
            print(
                f"  {name}: a = {f.a:8.1f} 1/s^2 (sqrt a = {math.sqrt(f.a):5.1f} rad/s), "
                f"b = {f.b:6.1f} 1/s, -3 dB {f.bandwidth:5.1f} rad/s, NRMSE {f.nrmse:.4f}, "
                f"unreached after 0.6 s {100 * f.final_error:.2f}%"
            )
        off = study.cross_pct[~np.eye(3, dtype=bool)]
        print("  peak response (% of the step), row = stepped axis, columns X Y Z:")
        for name, row in zip(AXES, study.cross_pct, strict=True):
            print(f"    {name}: " + "  ".join(f"{v:6.1f}" for v in row))
        print(f"  largest cross response {off.max():.1f}%; orientation error max "
              f"{study.orientation_max:.2e} rad")
        if sp is None:
            omega = np.geomspace(5.0, 120.0, 16)
            for j, name in enumerate(AXES):
                fr = frequency_response(plant, j, omega)
                cross = np.delete(fr.gain, j, axis=1).max()
                print(
                    f"  {name}: sine tests 0.5 mm, -3 dB at {fr.bandwidth:5.1f} rad/s, peak gain "
                    f"{fr.gain[:, j].max():.2f}, largest cross gain {100 * cross:.1f}% "
                    f"(over {omega[0]:g}-{omega[-1]:g} rad/s)"
                )
    rng = np.random.default_rng(0)
    for solver in ("newton", "mink"):
        plant = ServoPlant(ServoConfig(ik_solver=solver))
        q0 = plant.joint_targets
        targets = plant.setpoint + rng.uniform(-0.001, 0.001, (300, 3))
        t0 = time.perf_counter()
        res = [plant.ik.solve(tg, q0) for tg in targets]
        per = (time.perf_counter() - t0) / len(targets)
        err = 0.0
        for tg, r in zip(targets, res, strict=True):
            plant.data.qpos[:] = r.q
            import mujoco

            mujoco.mj_kinematics(plant.model, plant.data)
            err = max(err, float(np.linalg.norm(plant.data.site_xpos[plant._site] - tg)))
        plant.reset(np.zeros((3, 2)))
        u = rng.uniform(-1.0, 1.0, (1000, 3))
        t0 = time.perf_counter()
        plant.run(u)
        wall = time.perf_counter() - t0
        print(
            f"IK {solver}: {per * 1e6:.0f} us per call (targets within 1 mm), position error "
            f"max {err:.2e} m (forward kinematics); 1,000 control steps {wall:.3f} s wall = "
            f"{10.0 / wall:.0f}x real time"
        )

    for name, speed in loop_speed().items():
        comp, rtf, cont = speed["compute_s"], speed["realtime_factor"], speed["containment_rate"]
        print(
            f"whole loop, arm scenario, 1,000 control steps, {name}: {comp:.3f} s "
            f"= {rtf:.0f}x real time (containment {cont:.4f})"
        )

if __name__ == "__main__":
    main()
