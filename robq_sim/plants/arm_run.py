"""The arm as a plant: ArmPlant (physics + inner loop) read by the laser tracker.

Axis j's state is [deviation of the tool from the setpoint along world axis j in mm,
its velocity in mm/s]; u_j is the commanded position offset in mm; y_j is the tracker's
reading minus the setpoint (mm) and V_j(k) = r(k)^2 mm^2 with r(k) = 15 um + 5 um per
metre of tracker-to-tool distance: each component of an error inside the ball of radius
r is bounded by r. Tracker error models: uniform -> uniform in the ball, sphere -> on
the sphere, worst -> each axis' sign chosen by the adversary to push the estimate away,
along (+-1, +-1, +-1)/sqrt 3 times r. The arm's disturbance is its own dynamics: it draws
no w. ``force_bound > 0`` in the config adds a process force on the tool drawn uniformly
in the ball of that radius (N), constant over each control period, from its own seeded
stream. The setpoint is the task's reference: :meth:`TrackedArmPlant.move_reference`
moves it, and the axis states' origin with it (x -> x - [delta mm, 0]).

Tracker latency (``latency_steps`` N >= 0, a scenario's ``[arm] tracker_latency_steps``):
the reading at step k is of the tool position at step k - N (the position at reset before
that), with its error bound at that position; the error draw is the k-th. N = 0 reads the
current position, as before any latency existed in the model.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

from robq_sim.arrays import Array
from robq_sim.errors import ConfigError
from robq_sim.plants.base import Adversary, Measurement, Plant
from robq_sim.plants.inner_loops import inner_loop_of
from robq_sim.plants.tracker import TRACKER_MODELS, LaserTracker
from robq_sim.tasks.base import Motion

__all__ = ["TrackedArmPlant"]

_THIRD = 1.0 / 3.0
#: The extras' scalar keys, in order, as :func:`robq_sim.plants._servo_kernel.stacked_reading`
#: returns their values.
_SCALARS = ("saturated", "clip_count", "tracker_r_mm")


class _Stack(NamedTuple):
    """The stacked step's arrays and the address table of its compiled reading."""

    d: int  #: the arm's MjData address when packed (another: a copied plant, packed again)
    X: Array
    Y: Array
    V: Array
    flat: Array
    ptr: Array
    shape: Array
    held: tuple  #: the arrays ``ptr`` addresses (kept alive with it)
    read: Any  #: :func:`robq_sim.plants._servo_kernel.stacked_reading`


class TrackedArmPlant(Plant):
    """An arm read by a :class:`LaserTracker`.

    A moving reference (a path task) reaches the robot through :meth:`follow`, as its
    controller's feed-forward would: the inverse-dynamics loop tracks the reference's
    position, velocity and acceleration inside the period (x'' = a (u - x) - b x' holds
    for the deviation exactly); the joint-servo robot receives, every period, the Cartesian
    target r(k+1) + u (the reference one period ahead: the staircase of targets then leads
    the reference by T/2 on average, which the command filter's lag tau = T/2 takes back)
    and the joint target velocity J^-1 [r'(k+1); 0] through its servos' kv (no M(q), no
    acceleration feed-forward; the industrial architecture leads its interpolator by that
    velocity instead, see :class:`~robq_sim.plants.servo.IndustrialServoPlant`). What the
    feed-forward leaves is part of the disturbance W. Each plant does its part by method
    (``start_motion``, ``step_along``, ``extras_into``, ``limit_counts``).

    Parameters
    ----------
    config : ArmConfig or ServoConfig
        The config of an inner loop of :data:`robq_sim.plants.inner_loops.INNER_LOOPS`,
        whose plant is built through that registry (an ``ArmConfig``:
        :class:`~robq_sim.plants.arm.ArmPlant`; a ``ServoConfig``: the servo plant of its
        architecture).
    tracker_model : {"uniform", "sphere", "worst"}, optional
        How the tracker's error is drawn: uniform in its ball (default), on its sphere, or
        "worst" (each axis' sign chosen by the adversary).
    seed : int, optional
        Seeds the process-force stream (default 0).
    latency_steps : int, optional
        The tracker's latency in control periods (default 0; module docstring).

    Raises
    ------
    ConfigError
        When ``config`` is neither config or ``tracker_model`` is unknown.
    """

    name = "arm"

    def __init__(self, config: Any, tracker_model: str = "uniform", seed: int = 0,
                 latency_steps: int = 0) -> None:
        self.config = config
        entry = inner_loop_of(config)
        self.arm: Any = entry.plant(config)
        self.inner_loop = entry.name
        if isinstance(latency_steps, bool) or not isinstance(latency_steps, int) or latency_steps < 0:
            raise ConfigError(
                f"[arm].tracker_latency_steps: expected a whole number >= 0, found {latency_steps!r}"
            )
        self.latency_steps = latency_steps
        self._past: list[Array] = []  # tool positions (m) of the last latency_steps steps
        self._r_at: tuple[bytes, float] | None = None  # (position bytes, radius mm) of measure()
        #: (the arm's step, radius mm) of a measure() from a compiled period's read-outs
        self._r_fresh: tuple[int, float] | None = None
        #: Per-joint limit and clip counters of the run, updated after every step (the summary
        #: holds this dict, so summary.json has the final counts).
        self.limit_counts: dict[str, Any] = {}
        if tracker_model not in TRACKER_MODELS:
            raise ConfigError(
                f"[arm].tracker_error_model: expected one of {list(TRACKER_MODELS)}, "
                f"found {tracker_model!r}"
            )
        self.tracker = LaserTracker(self.arm.tracker_position, model=tracker_model)
        self.arm._tracker_at = self.tracker.position_m  # the compiled read-outs' distance
        self.axes = ("X", "Y", "Z")
        self._anchor = np.asarray(self.arm.setpoint, dtype=float).copy()
        self._setpoint_mm = np.asarray(self.arm.setpoint, dtype=float) * 1000.0
        self._motion: Motion | None = None  # the reference the states are measured from
        self._next: Motion | None = None  # the reference at the end of the next step
        self._stack: _Stack | None = None  # step_stacked's arrays, packed on its first call
        self._stack_d = -1  # the MjData address they were packed for (or found unsupported)
        #: Bumped where a bound stacked step (:meth:`stacked_stepper`) stops holding: a reset,
        #: a reference taken or moved, the stacked arrays packed again.
        self._ver = 0
        self._force_rng = np.random.default_rng(np.random.SeedSequence([seed, 0xF0]))
        if self.config.force_bound > 0:
            fb = self.config.force_bound

            def sampler(k: int, t: float) -> Array:
                d = self._force_rng.standard_normal(3)
                d /= max(float(np.linalg.norm(d)), 1e-300)
                return fb * self._force_rng.random() ** (1.0 / 3.0) * d

            self.arm.set_external_force_sampler(sampler)

    def reference(self) -> Array | None:
        """The current setpoint, world frame.

        Returns
        -------
        ndarray
            The setpoint (3,), m (a copy).
        """
        return np.asarray(self.arm.setpoint, dtype=float).copy()

    def check_reference(self, target: Array, what: str) -> None:
        """Check that the tool can reach ``target`` with the home orientation.

        Parameters
        ----------
        target : ndarray
            The candidate setpoint (3,), m.
        what : str
            What to name in the error.

        Raises
        ------
        ConfigError
            Naming ``what``, when the target is out of reach or near a singularity.
        """
        self.arm.check_reachable(target, what)

    def check_path(self, task: Any, what: str) -> None:
        """Refuse a path whose joint speeds exceed the arm's limits, before the run.

        Joint angles by IK along the path every control period (warm-started point to
        point), velocities J^-1 [r'; 0], accelerations their difference per period. A plant
        without joint limits (the inverse-dynamics arm) is not checked.

        Parameters
        ----------
        task : Path
            The path task (``motion(k)`` for k up to ``end_step``).
        what : str
            How the error names the path.

        Raises
        ------
        ConfigError
            One line naming the joint, the need, the step and the limit.
        """
        arm = self.arm
        vmax = getattr(arm, "velocity_limits", None)
        if vmax is None:
            return
        amax = arm.acceleration_limits
        dt = arm.config.control_period
        q = arm._q_setpoint
        qd_prev: Array | None = None
        for k in range(int(task.end_step) + 1):
            mo = task.motion(k)
            q = arm.solve_target(mo.position, q, f"{what} (step {k})", ConfigError)
            qd = arm.joint_speeds(q, mo.velocity)
            over = np.abs(qd) > vmax
            if over.any():
                j = int(np.argmax(np.abs(qd) / vmax))
                raise ConfigError(
                    f"{what}: joint {self._joint(j)} needs {abs(qd[j]):.3f} rad/s at step {k} "
                    f"(t = {k * dt:.2f} s), above its velocity limit {vmax[j]:g} rad/s"
                )
            if qd_prev is not None:
                qdd = (qd - qd_prev) / dt
                if np.any(np.abs(qdd) > amax):
                    j = int(np.argmax(np.abs(qdd) / amax))
                    raise ConfigError(
                        f"{what}: joint {self._joint(j)} needs {abs(qdd[j]):.3f} rad/s^2 at step "
                        f"{k} (t = {k * dt:.2f} s), above its acceleration limit {amax[j]:g} rad/s^2"
                    )
            qd_prev = qd

    def _joint(self, j: int) -> str:
        """The name of the arm's joint ``j``."""
        return str(self.arm.robot.joint_names[j])

    def move_reference(self, target: Array) -> list[Array]:
        self._ver += 1
        delta_mm = (target - self.arm.setpoint) * 1000.0
        self.arm.setpoint = target.copy()
        self._anchor[:] = target  # in place: the stacked step's table holds their addresses
        self._setpoint_mm[:] = target * 1000.0
        return [np.array([delta_mm[j], 0.0]) for j in range(3)]

    def follow(self, motion: Motion) -> None:
        """Take the moving reference at the end of the next step (before :meth:`reset`: at the start).

        The axis states are the deviation from it (class docstring).

        Parameters
        ----------
        motion : Motion
            The reference's position (3,) m, velocity (3,) m/s and acceleration (3,) m/s^2.
        """
        self._ver += 1
        self._next = Motion(*(np.asarray(v, dtype=float).copy() for v in motion))

    def _take_next(self) -> None:
        if self._next is not None:
            self._ver += 1
            self._motion = self._next
            self._next = None
            self.arm.setpoint = self._motion.position.copy()
            self._setpoint_mm[:] = self._motion.position * 1000.0

    def reset(self, x0: Sequence[Array]) -> None:
        self._ver += 1
        X0 = np.stack([np.asarray(x, dtype=float) for x in x0])
        self._motion = None
        if self._next is not None:
            self._take_next()
            assert self._motion is not None
            X0 = X0.copy()
            X0[:, 1] += self._motion.velocity * 1000.0
            self.arm.start_motion(self._motion.velocity, self._motion.acceleration)
        self.arm.reset(X0)
        self._r_at = self._r_fresh = None
        self._past = [self.arm.tool_position()] * self.latency_steps
        self.limit_counts.update(self.arm.limit_counts())

    def step(self, us: Sequence[Array], ws: Sequence[Array] | None) -> None:
        u = np.array([float(v[0]) for v in us])
        if self.latency_steps:  # keep the positions of steps k + 1 - N .. k
            self._past.append(self.arm.tool_position())
            self._past.pop(0)
        if self._motion is None or self._next is None:
            self.arm.step(u)
        else:
            nxt = self._next
            self.arm.step_along(u, nxt.position, nxt.velocity, nxt.acceleration)
            self._take_next()
        arm = self.arm
        if not (arm._counts_same and arm._ro_k == arm._k):  # else every count is as it was
            self.limit_counts.update(arm.limit_counts())

    def step_stacked(self, U: Array, rng: np.random.Generator,
                     k: int) -> tuple[Array, Array, Array, Array, tuple[Any, ...]] | None:
        """:meth:`step`, :meth:`measure`, :meth:`states` and :meth:`extras` in the stacked
        step's arrays (:meth:`robq_sim.plants.base.Plant.step_stacked`), or None.

        The period runs compiled (the arm's ``step_fused``); the reading of its read-outs is
        one compiled call (:func:`robq_sim.plants._servo_kernel.stacked_reading`) on the
        draws made here as :meth:`LaserTracker.reading_list` makes them. Where the period
        leaves no fresh read-outs (an event handled in Python), the Python calls give the
        values.

        Parameters
        ----------
        U : ndarray
            float64 (3, 1), C-ordered: row j the command u_j (mm) of axis j.
        rng : numpy.random.Generator
            The tracker's error stream.
        k : int
            The step the reading belongs to.

        Returns
        -------
        tuple or None
            (X (3, 2), Y (3, 1), V (3, 1, 1), flat, scalars) in this plant's buffers; None,
            having done nothing, with tracker latency, the "worst" tracker model, a moving
            reference, a tool force, a period the arm does not take compiled (the numpy
            path, a reset's first two periods), another architecture's extras, or ``U``
            not a finite C-ordered float64 (3, 1) array.
        """
        arm, tracker = self.arm, self.tracker
        if (self.latency_steps or self._motion is not None or self._next is not None
                or tracker.model == "worst" or type(U) is not np.ndarray or U.dtype != np.float64
                or U.shape != (3, 1) or not U.flags.c_contiguous):
            return None
        u = U.reshape(3)  # a view of the commands, as step's array of their values
        if not all(map(math.isfinite, u.tolist())):
            return None  # step refuses it
        st = self._stack
        if self._stack_d != arm.data._address:  # first call, or a copied plant
            st = self._stack = self._stack_pack()
            self._stack_d = arm.data._address
        if st is None or not arm.step_fused(u):
            return None
        return self._stacked_tail(st, rng, k)

    def _stacked_tail(self, st: _Stack, rng: np.random.Generator,
                      k: int) -> tuple[Array, Array, Array, Array, tuple[Any, ...]]:
        """:meth:`step_stacked` after the arm's period: the limit counts as :meth:`step`
        updates them, then the reading (compiled from fresh read-outs, else the Python
        calls)."""
        arm, tracker = self.arm, self.tracker
        if not (arm._counts_same and arm._ro_k == arm._k):  # as step
            self.limit_counts.update(arm.limit_counts())
        if not (arm._ro_k == arm._k and arm._ro_tracker is tracker.position_m):
            return self._stacked_python(st, rng, k)
        g = rng.standard_normal(3)  # reading_list's draws, in its order
        while math.sqrt(g.dot(g)) == 0.0:
            g = rng.standard_normal(3)
        cr = 1.0 if tracker.model == "sphere" else rng.random() ** _THIRD
        sc = st.read(g, cr, tracker.base_mm, tracker.per_metre_mm, st.ptr, st.shape)
        self._last_r = r = sc[2]  # as measure leaves them, for extras()
        self._r_at, self._r_fresh = None, (arm._k, r)
        return st.X, st.Y, st.V, st.flat, sc

    def stacked_stepper(self, rng: np.random.Generator) -> Callable[[Array, int], Any] | None:
        """:meth:`step_stacked` bound to the plant as it is now and the tracker's stream
        ``rng``: a call ``step(U, k)`` that takes the step as :meth:`step_stacked` takes it,
        to the bit, or returns None having done nothing (where :meth:`step_stacked` may
        take it, or refuse it). Its checks are made here, once; each call checks only what
        a run changes between steps through this plant's own methods (their version:
        :meth:`reset`, :meth:`follow`, :meth:`move_reference`, a reference taken, the
        arrays packed again) and the arm's setpoint, config and MjData (by identity);
        what the arm's compiled period and reading take is bound here (the arm's force
        sampler, the tracker's model, the IK's settings: fixed for a plant once built).

        The period, the command's check (a finite (3, 1) array) and the plant's marks are
        one compiled call (``stacked_period`` of :mod:`robq_sim.plants._arm_kernel` or
        :mod:`robq_sim.plants._servo_kernel`); the tracker's draws are then made from
        ``rng`` as :meth:`LaserTracker.reading_list` makes them (after the period, as the
        plain step makes them: a period that raises leaves the stream untouched) and read
        by one compiled call. A period handed back to Python (an event, a warning's check,
        a torque clip, a limit count grown) goes on as :meth:`step_stacked` goes on.

        Parameters
        ----------
        rng : numpy.random.Generator
            The tracker's error stream (numpy's own Generator class).

        Returns
        -------
        callable or None
            The bound step, or None where the plant cannot take its steps stacked now (the
            conditions of :meth:`step_stacked`, the stacked arrays not packed yet: a step
            taken stacked packs them) or ``rng`` is not numpy's Generator itself.
        """
        arm, tracker, st = self.arm, self.tracker, self._stack
        if (st is None or self._stack_d != arm.data._address or self.latency_steps
                or self._motion is not None or self._next is not None or tracker.model == "worst"
                or type(rng) is not np.random.Generator or not hasattr(arm, "stacked_table")
                or (tracker.model != "sphere" and type(rng.bit_generator) is not np.random.PCG64)
                or arm._ro_tracker is not tracker.position_m):
            return None
        tab = arm.stacked_table()
        if tab is None:
            return None
        return _bound_step(self, st, tab, rng)

    def _stack_pack(self) -> _Stack | None:
        """The stacked step's arrays and address table, or None where the extras are not the
        ones its compiled reading writes (their keys, order and sizes, checked against
        :meth:`extras`)."""
        arm = self.arm
        if not hasattr(arm, "stacked_extras"):
            return None
        from robq_sim.plants import _mjc, _servo_kernel  # numba: imported by the first stacked step

        ro = arm._ro
        sources = {"tool_pos": ro.pos, "tool_quat": ro.quat, "qpos": arm.data.qpos,
                   "torque": arm._tau, "setpoint": self._anchor, **arm.stacked_extras()}
        arrays = [(key, v) for key, v in self.extras().items() if isinstance(v, np.ndarray)]
        scalars = tuple(key for key, v in self.extras().items() if not isinstance(v, np.ndarray))
        if ([(key, v.shape) for key, v in arrays] != [(key, v.shape) for key, v in sources.items()]
                or scalars != _SCALARS
                or not all(v.dtype == np.float64 and v.ndim == 1 and v.flags.c_contiguous
                           for v in sources.values())):
            return None
        ddot = _mjc.blas_address("cblas_ddot")  # numpy's, as g.dot(g) calls it
        if not ddot:
            return None
        X, Y, V = np.zeros((3, 2)), np.zeros((3, 1)), np.zeros((3, 1, 1))
        flat = np.zeros(sum(v.size for v in sources.values()))
        fixed = (ro.pos, ro.states, ro.dist, self._setpoint_mm, arm._sat, arm._clip_counts,
                 X, Y, V, flat, np.array([ddot], dtype=np.int64))
        held = (*fixed, *sources.values())
        ptr = np.array([a.ctypes.data for a in held], dtype=np.int64)
        shape = np.array([(a.shape[0], a.shape[1] if a.ndim > 1 else 0) for a in held],
                         dtype=np.int64).reshape(len(held), 2)
        self._ver += 1  # a bound stacked step holds the arrays it replaces
        return _Stack(arm.data._address, X, Y, V, flat, ptr, shape, held,
                      _servo_kernel.stacked_reading)

    def _stacked_python(self, st: _Stack, rng: np.random.Generator,
                        k: int) -> tuple[Array, Array, Array, Array, tuple[Any, ...]]:
        """:meth:`step_stacked` after a period that left no fresh read-outs: measure, states
        and extras as step's Observation takes them, into the arrays."""
        meas = self.measure(rng, k)
        for i, x in enumerate(self.states()):
            st.X[i] = x
        for i, (y, V) in enumerate(meas):
            st.Y[i] = y
            st.V[i] = V
        o = 0
        scalars = []
        for v in self.extras().values():
            if isinstance(v, np.ndarray):
                st.flat[o:o + v.size] = v.ravel()
                o += v.size
            else:
                scalars.append(v)
        return st.X, st.Y, st.V, st.flat, tuple(scalars)

    def _tool_seen(self) -> Array:
        """The tool position (3,) m the tracker reads now: ``latency_steps`` steps old."""
        if not self.latency_steps:
            return self.arm.tool_position()  # type: ignore[no-any-return]
        return self._past[0]

    def states(self) -> list[Array]:
        s = self.arm.axis_states()  # a new (3, 2) array: its rows are the states (no copies)
        if self._motion is not None:
            s[:, 1] -= self._motion.velocity * 1000.0
        return list(s)

    def measure(
        self,
        rng: np.random.Generator,
        k: int,
        adversary: Adversary | None = None,
    ) -> Measurement:
        tracker, arm = self.tracker, self.arm
        fresh = (not self.latency_steps and arm._ro_k == arm._k
                 and arm._ro_tracker is tracker.position_m)
        if fresh:  # the compiled period's read-outs: the tool now and its distance (m)
            pos = arm._ro.pos  # read here, never kept: the next period overwrites it
            # the radius as radius_of(pos) computes it, from the period's distance
            r = tracker.base_mm + tracker.per_metre_mm * float(arm._ro.dist[0])
        else:
            pos = self._tool_seen()  # finite: the arm checks its state every period
            r = tracker.radius_of(pos)
        V = np.array([[r * r]])
        direction = None
        if self.tracker.model == "worst":
            signs = np.ones(3)
            if adversary is not None:
                e = r / math.sqrt(3.0)
                for j in range(3):
                    _, err = adversary(j, V)
                    signs[j] = 1.0 if err(np.array([e])) >= err(np.array([-e])) else -1.0
            direction = signs / math.sqrt(3.0)
        y = tracker.reading_list(pos, r, rng, direction, self._setpoint_mm)
        self._last_r = r
        if fresh:  # for extras() while the read-outs are those of this period
            self._r_at, self._r_fresh = None, (arm._k, r)
        else:  # for extras() at the same position
            self._r_at, self._r_fresh = (pos.tobytes(), r), None
        return [(np.array([y[0]]), V), (np.array([y[1]]), V), (np.array([y[2]]), V)]

    def extras(self) -> dict[str, Any]:
        a = self.arm
        rf = self._r_fresh  # measure() has the radius if it read this period's read-outs
        if rf is not None and rf[0] == a._k == a._ro_k:
            ro = a._ro
            pos, quat, r = ro.pos.copy(), ro.quat.copy(), rf[1]
        else:
            pos, quat = a.tool_position(), a.tool_quat()
            at = self._r_at  # measure() has the radius if it read the tool at this position
            r = at[1] if at is not None and at[0] == pos.tobytes() else self.tracker.radius_of(pos)
        saturated, clips = a.clip_state()
        out: dict[str, Any] = {
            "tool_pos": pos,                          # m, world frame
            "tool_quat": quat,                        # wxyz
            "qpos": a.qpos,                           # rad (a copy)
            "torque": a.torques,                      # N m, applied in the last period (a copy)
            "saturated": saturated,                   # any joint clipped in the last period
            "clip_count": clips,                      # (joint, period) clips so far
            "tracker_r_mm": float(r),
            "setpoint": self._anchor.copy(),  # m, the current setpoint (a path's start)
        }
        moving = self._motion is not None
        if not moving:
            a.extras_into(out, False)
            return out
        a.extras_into(out, True)
        assert self._motion is not None
        ref = {"reference": self._motion.position.copy(),  # m, the moving reference
               "reference_velocity": self._motion.velocity.copy()}  # m/s
        extra = {k: out.pop(k) for k in list(out) if k == "feedforward_torque"}
        out.update(ref)
        out.update(extra)
        return out

    def describe(self) -> dict[str, Any]:
        """Static facts for the summary: setpoint, tracker, config.

        Returns
        -------
        dict
            JSON-ready values.
        """
        return {
            "setpoint_m": np.asarray(self.arm.setpoint, dtype=float),
            "tracker_position_m": np.asarray(self.arm.tracker_position, dtype=float),
            "tracker_error_model": self.tracker.model,
            "inner_loop": self.inner_loop,
            "config": self.config.to_dict(),
            "servo": self.arm.describe(),
            "tracker_latency_steps": self.latency_steps,
            "limits": self.limit_counts,
        }




def _bound_step(plant: TrackedArmPlant, st: _Stack, tab: tuple,
                rng: np.random.Generator) -> Callable[[Array, int], Any]:
    """:meth:`TrackedArmPlant.stacked_stepper`'s step, its checks made (``tab`` the arm's
    ``stacked_table()``)."""
    from robq_sim.plants import _arm_kernel, _servo_kernel

    arm, tracker = plant.arm, plant.tracker
    servo = len(tab) == 6
    K: Any = _servo_kernel if servo else _arm_kernel
    sphere = tracker.model == "sphere"
    g = np.empty(3)  # the direction's normals, drawn into it (numpy's own fill)
    normal, uniform = rng.standard_normal, rng.random
    bg: Any = rng.bit_generator  # a PCG64 (stacked_stepper)
    read, base, per, rptr, rshape = st.read, tracker.base_mm, tracker.per_metre_mm, st.ptr, st.shape

    def redraw() -> Any:
        """The reading where the direction drawn was zero (probability zero): the uniform
        drawn after it given back (one PCG64 output: advanced back by one, its cached
        32-bit half kept), the normals drawn again as reading_list draws them, then the
        uniform."""
        if not sphere:
            before = bg.state
            bg.advance(-1)
            back = dict(bg.state)
            back["has_uint32"], back["uinteger"] = before["has_uint32"], before["uinteger"]
            bg.state = back
        normal(out=g)
        while math.sqrt(g.dot(g)) == 0.0:
            normal(out=g)
        return read(g, 1.0 if sphere else uniform() ** _THIRD, base, per, rptr, rshape)

    def after(code: int, U: Array, k: int) -> Any:
        """A period the compiled call handed back (not QUIET)."""
        if code == K.REFUSED:
            return None
        if servo:
            arm.stacked_done(code, U.reshape(3))
        else:
            arm.stacked_done(code)
        return plant._stacked_tail(st, rng, k)

    consts = (plant, arm, tab, g, normal, uniform, read, base, per, rptr, rshape, sphere, K.QUIET,
              redraw, after, (st.X, st.Y, st.V, st.flat))
    step = _quiet_step(*consts, servo)
    step.held = tab[-1]  # type: ignore[attr-defined]  # the arrays the tables address
    return step


def _quiet_step(plant: TrackedArmPlant, arm: Any, tab: tuple, g: Array, normal: Any,
                uniform: Any, read: Any, base: float, per: float, rptr: Array, rshape: Array,
                sphere: bool, QUIET: int, redraw: Any, after: Any, out: tuple,
                servo: bool) -> Callable[[Array, int], Any]:
    """The bound step of either arm (:func:`_bound_step`): the compiled period, the marks
    of a quiet one (the servo's IK taken in the period; the inverse-dynamics arm's
    substeps done) and the reading."""
    kern = tab[0]
    kargs = tab[1:5] if servo else tab[1:4]  # ptr, shape, ival (and the servo's fval)
    ver, sp, cfg, data, warn, nsub = plant._ver, arm.setpoint, arm.config, arm.data, arm._warn_v, arm._nsub
    X, Y, V, flat = out
    copying = False

    def step(U: Array, k: int) -> Any:
        if plant._ver != ver or arm.setpoint is not sp or arm.config is not cfg or arm.data is not data:
            return None
        nonlocal copying
        if copying:  # read-only commands were given: copied (the dispatch's refusal is slow)
            W = _writable(U)
            if W is not None:
                U = W
        try:
            code = kern(U, arm._warn_counts, warn, *kargs)
        except TypeError:  # not a C-ordered, writable float64 2-D array: the dispatch's
            W = _writable(U)
            if W is None:
                return None
            copying = True
            return step(W, k)
        except BaseException as exc:
            arm.stacked_failed(exc)
            raise
        if code != QUIET:
            return after(code, U, k)
        n = arm._k + 1  # the marks the period leaves (_fused_run's, nothing clipped)
        arm._k = n
        arm._ro_k = n
        arm._counts_same = True
        arm._ro_sp = sp.tobytes()
        if servo:
            arm._ik_fused = True
        else:
            arm._i = nsub
        normal(out=g)  # reading_list's draws, in its order (|g| = 0: redraw)
        sc = read(g, 1.0 if sphere else uniform() ** _THIRD, base, per, rptr, rshape)
        r = sc[2]
        if r < 0.0:
            sc = redraw()
            r = sc[2]
        plant._last_r = r
        plant._r_at = None
        plant._r_fresh = (n, r)
        return X, Y, V, flat, sc

    return step


def _writable(U: Any) -> Array | None:
    """A writable copy of a read-only, C-ordered float64 2-D array (the values the bound
    step's compiled call takes, whose signature is of writable arrays), else None."""
    if (type(U) is np.ndarray and U.dtype == np.float64 and U.ndim == 2 and U.flags.c_contiguous
            and not U.flags.writeable):
        return U.copy()
    return None
