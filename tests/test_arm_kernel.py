"""The arm's compiled inner loop against an independent reference, and the floor guard.

The reference below is the inner loop written with the libraries' own routines:
numpy for the law, scipy's LAPACK ``dgesdd`` for J#, MuJoCo's ``mju_mat2Quat``/``mju_subQuat``
for the orientation error, and MuJoCo's contact pass at every physics step.
"""

from __future__ import annotations

import math
import os

os.environ.setdefault("MUJOCO_GL", "disable")

import mujoco
import numpy as np
import pytest
from child_process import assert_loaded_from_cache
from scipy.linalg.lapack import dgesdd

from robq_sim.plants import _arm_kernel as kernel
from robq_sim.plants import arm as arm_module
from robq_sim.plants.arm import ArmConfig, ArmPlant
from robq_sim.runner import run

#: Largest difference between the compiled loop and the reference, relative to each column's
#: largest magnitude, over 300 closed-loop steps (3000 physics steps). Measured: on arm
#: 6e-14 on the X/Y/Z states, 5e-13 on u, 1e-13 on the torques, 3e-14 on qpos; on
#: arm-waypoints 1e-11 on the states, 1.7e-10 on u, 1e-11 on the torques, where a step at a
#: flat optimum of the controller (k = 168, u ill-determined there) carries the round-off
#: into the rest of the run. The sources: LU against SVD for J^-1 r and another summation
#: order, each ~cond(J) eps ~ 1e-14 per step. 1e-8 leaves 50x over the worst measured for
#: another BLAS or CPU and stays two orders below any change of the law (a 1e-6 relative
#: change of a gain moves these by ~1e-6).
AGREEMENT_RTOL = 1e-8


class ReferencePlant(ArmPlant):
    """ArmPlant with the pre-kernel inner loop and the contact pass at every physics step."""

    def __init__(self, config: ArmConfig | None = None) -> None:
        super().__init__(config)
        self._guard.enable(self.model)  # contacts at every step, as before
        self.max_ncon = 0

    def _physics_steps(self) -> None:
        for i in range(self._nsub):
            self._i = i
            self._reference_step()

    def _reference_step(self) -> None:
        m, d = self.model, self.data
        cfg = self.config
        mujoco.mj_step1(m, d)
        self.max_ncon = max(self.max_ncon, int(d.ncon))
        J, Jd, M = np.zeros((6, 6)), np.zeros((6, 6)), np.zeros((6, 6))
        sid = self._site
        pos = d.site_xpos[sid]
        mujoco.mj_jacSite(m, d, J[:3], J[3:], sid)
        mujoco.mj_jacDot(m, d, Jd[:3], Jd[3:], pos, self._tool_body)
        mujoco.mj_fullM(m, d, M)
        qd = d.qvel
        v = J @ qd
        acc = np.zeros(6)
        acc[:3] = np.array(cfg.a) * (self._par[0:3] - (pos - self._par[3:6])) - np.array(cfg.b) * v[:3]
        quat, eo = np.zeros(4), np.zeros(3)
        mujoco.mju_mat2Quat(quat, d.site_xmat[sid])
        mujoco.mju_subQuat(eo, self._qref, quat)
        acc[3:] = cfg.orient_kp * (d.site_xmat[sid].reshape(3, 3) @ eo) - cfg.orient_kd * v[3:]
        r = acc - Jd @ qd
        U, s, Vt, info = dgesdd(J)
        assert info == 0
        thr = cfg.singular_threshold
        if s[5] >= thr:
            w = (U.T @ r) / s
        else:
            lam2 = cfg.inverse_damping**2 * (1.0 - (s[5] / thr) ** 2)
            w = (U.T @ r) * (s / (s * s + lam2))
        tau_raw = M @ (Vt.T @ w) + d.qfrc_bias - d.qfrc_passive
        tau = np.maximum(np.minimum(tau_raw, self._lim_hi), self._lim_lo)
        clipped = tau != tau_raw
        self._sat |= clipped
        self.physics_clip_count += int(clipped.sum())
        d.ctrl[:] = tau
        mujoco.mj_step2(m, d)
        if d.warning.number.sum() != self._warn0:
            self._check_divergence()


def _table(monkeypatch: pytest.MonkeyPatch, cls: type, scenario: str, steps: int):
    # the inner-loop registry looks the class up in its module at build time
    monkeypatch.setattr(arm_module, "ArmPlant", cls)
    plants: list[ArmPlant] = []
    orig_init = cls.__init__

    def init(self, *a, **k):  # keep the plant for its counters
        orig_init(self, *a, **k)
        plants.append(self)

    monkeypatch.setattr(cls, "__init__", init)
    table = run(scenario, seed=3, steps=steps, figures=False, progress=False).table
    monkeypatch.undo()
    return table, plants[0]


def _worst_rel(a: np.ndarray, b: np.ndarray) -> float:
    scale = np.max(np.abs(a))
    return float(np.max(np.abs(a - b)) / scale) if scale > 0 else float(np.max(np.abs(a - b)))


@pytest.mark.parametrize("scenario, steps", [("arm", 300), ("arm-waypoints", 300)])
def test_tables_agree_with_the_reference_loop(monkeypatch, scenario, steps) -> None:
    ref, ref_plant = _table(monkeypatch, ReferencePlant, scenario, steps)
    new, new_plant = _table(monkeypatch, ArmPlant, scenario, steps)
    assert ref.num_rows == new.num_rows == 3 * (steps + 1)
    # No contact ever formed in the reference, which ran MuJoCo's contact pass at every step,
    # and the compiled loop never needed it: skipping it changed nothing.
    assert ref_plant.max_ncon == 0
    assert new_plant.contact_steps == 0
    # Each column relative to its largest magnitude; the torques relative to the largest of
    # all six (the round-off of M qdd + bias is that of its largest terms: the wrist-2 torque
    # stays below 1e-6 N m while the shoulder's reaches 40 N m).
    groups = {"X/Y/Z states": ["x_0", "x_1"], "u": ["u_0"],
              "torques": [f"torque_{j}" for j in range(6)], "tool z": ["tool_pos_2"],
              "qpos": [f"qpos_{j}" for j in range(6)]}
    worst = {}
    for name, cols in groups.items():
        a = np.stack([ref.column(c).to_numpy() for c in cols])
        b = np.stack([new.column(c).to_numpy() for c in cols])
        ok = np.isfinite(a)
        assert np.array_equal(ok, np.isfinite(b)), name
        if name == "torques":
            worst[name] = _worst_rel(a[ok], b[ok])
        else:
            worst[name] = max(_worst_rel(a[i][ok[i]], b[i][ok[i]]) for i in range(len(cols)))
    assert max(worst.values()) < AGREEMENT_RTOL, worst
    assert ref.column("contained").to_pylist() == new.column("contained").to_pylist()
    assert ref.column("saturated").to_pylist() == new.column("saturated").to_pylist()


def test_damped_branch_agrees_with_the_reference() -> None:
    """Through s_min < singular_threshold, where the kernel hands J# to the SVD."""
    out = []
    for cls in (ReferencePlant, ArmPlant):
        p = cls()
        p.reset([[-400.0, 0], [0, 0], [0, 0]])
        xs, smin = [], []
        for _ in range(150):
            p.step([-520.0, 0, 0])
            xs.append(p.axis_states())
            smin.append(p._sigma_min())
        out.append((np.array(xs), np.array(smin), p.torques))
    (xr, sr, tr), (xn, sn, tn) = out
    assert sr.min() < ArmConfig().singular_threshold  # the damped branch was visited
    assert _worst_rel(xr, xn) < AGREEMENT_RTOL
    assert _worst_rel(tr, tn) < AGREEMENT_RTOL


def test_orientation_error_matches_mujoco() -> None:
    """mat_to_quat and orientation_error against mju_mat2Quat and mju_subQuat on random
    rotations (every Shepperd branch, angles up to pi): 1e-14 rad is a few ulps of pi."""
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(2000):
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        qref = rng.standard_normal(4)
        qref /= np.linalg.norm(qref)
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, q)
        m_q, k_q = np.zeros(4), np.zeros(4)
        mujoco.mju_mat2Quat(m_q, mat)
        kernel.mat_to_quat(mat, k_q)
        assert np.allclose(k_q, m_q, rtol=0, atol=1e-14) or np.allclose(k_q, -m_q, rtol=0, atol=1e-14)
        m_e, k_e = np.zeros(3), np.zeros(3)
        mujoco.mju_subQuat(m_e, qref, m_q)
        kernel.orientation_error(qref, k_q, k_e)
        if np.linalg.norm(m_e) < math.pi - 1e-6:  # at pi the sign of the axis is a tie
            assert np.allclose(k_e, m_e, rtol=0, atol=1e-14), (k_e, m_e)
        diag = mat[[0, 4, 8]]
        seen.add(-1 if diag.sum() > 0 else int(np.argmax(diag)))
    assert seen == {-1, 0, 1, 2}
    e = np.zeros(3)
    kernel.orientation_error(qref, qref, e)
    assert np.linalg.norm(e) < 1e-15  # no rotation: zero to round-off


def _low_plant() -> ArmPlant:
    # The tool 100 mm above the floor: every link's bounding sphere clears it at the start.
    home = ArmPlant()
    setpoint = home.home_tool_position.copy()
    setpoint[2] = 0.10
    return ArmPlant(ArmConfig(setpoint=tuple(setpoint)))


def test_floor_guard_hands_the_step_to_contacts() -> None:
    """Tamper: command the tool into the floor. The guard fails, MuJoCo's contact pass runs
    at those steps and the result equals contacts at every step, bit for bit; with the guard
    removed (contacts never computed) the tool goes through the floor."""
    runs = {}
    for mode in ("guarded", "always", "never"):
        p = _low_plant()
        assert p._guard.active
        if mode == "always":  # the test fails at every step: contacts at every step
            p._guard.rows = p._guard.rows.copy()
            p._guard.rows[:, 4] = np.inf
        elif mode == "never":
            p._guard.rows = np.zeros((0, 5))
        p.reset(np.zeros((3, 2)))
        zs = []
        for _ in range(60):
            p.step([0.0, 0.0, -110.0])  # 110 mm down: 10 mm below the floor
            zs.append(p.tool_position()[2])
        runs[mode] = (np.array(zs), p.qpos, p.contact_steps, int(p.data.ncon))
    assert 0 < runs["guarded"][2] < runs["always"][2] == 600  # some steps, not all
    assert np.array_equal(runs["guarded"][0], runs["always"][0])
    assert np.array_equal(runs["guarded"][1], runs["always"][1])
    # The floor holds the tool up (measured: 1.8 mm below the floor at most, where the wrist's
    # hull meets it); without contacts it follows the command to 10 mm below.
    assert runs["always"][0].min() > -3e-3
    assert runs["never"][0].min() < -9e-3
    assert not np.array_equal(runs["guarded"][0], runs["never"][0])


def test_contact_steps_restart_at_reset() -> None:
    """Contact steps are counted since reset: a run into the floor counts some, a reset puts
    the count back to zero, and the same run again counts the same number."""
    p = _low_plant()
    counts = []
    for _ in range(2):
        p.reset(np.zeros((3, 2)))
        assert p.contact_steps == 0
        for _ in range(30):
            p.step([0.0, 0.0, -110.0])  # 110 mm down: 10 mm below the floor
        counts.append(p.contact_steps)
    assert counts[0] > 0
    assert counts[0] == counts[1]


def test_floor_guard_shape() -> None:
    """The shipped scene: the shoulder link's height never changes (it turns about the
    vertical pan axis) and its lowest vertex is 24 mm above the floor, so it is left out; the
    other moving links are tested each step; the static base is never tested (one weld)."""
    p = ArmPlant()
    g = p._guard
    assert g.active
    assert set(g.invariant) == {"shoulder_link_collision"}
    assert 0.02 < g.invariant["shoulder_link_collision"] < 0.03
    names = {p.model.geom(int(i)).name for i in g.rows[:, 0]}
    assert names == {"upper_arm_link_collision", "forearm_link_collision", "wrist_1_link_collision",
                     "wrist_2_link_collision", "wrist_3_link_collision", "ee_link_box"}
    assert p.model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT


def test_kernel_is_cached_on_disk(tmp_path) -> None:
    """A fresh process loads the compiled inner loop from numba's cache instead of compiling."""
    code = ("import numpy as np\n"
            "from robq_sim.plants.arm import ArmPlant\n"
            "from robq_sim.plants import _arm_kernel as nb\n"
            "p = ArmPlant(); p.reset(np.zeros((3, 2))); p.step(np.ones(3))\n"
            "print(len(nb.inner_law.stats.cache_misses), len(nb.inner_law.stats.cache_hits))\n")
    assert_loaded_from_cache(code, tmp_path)
