"""The loop bank (:class:`robq_sim.loops.LoopBank`): one compiled call for every loop's
control and one for every filter step with the divergence checks gives, bit for bit, what
the loops stepped one by one give (the runner's own per-loop path): every control result,
every estimate and filter step, every loop's reading, bound and warm start, the same
CVXPY fallback for the same loop, the same errors with the same messages. The comparison
is shown to see a sum reassociated and the loops' warm starts swapped."""

from __future__ import annotations

import math
import types
from collections.abc import Callable

import numpy as np
import pytest
from table_helpers import same_fields

from robq_sim.control.fast import FastRobustController
from robq_sim.environment import LoopObservation
from robq_sim.errors import DivergenceError, InconsistentMeasurementError
from robq_sim.estimation import SetMembershipFilter
from robq_sim.kernels import kernel_path
from robq_sim.loops import Loop, LoopBank, LoopModel
from robq_sim.runner import _advance, _decide, _limit, _Scale, problem_scale, run
from robq_sim.scenarios import Schedule
from robq_sim.systems import DiscreteSystem

pytestmark = pytest.mark.skipif(kernel_path() != "compiled",
                                reason="the bank runs on the compiled path only")


def _spd(rng: np.random.Generator, d: int, scale: float, singular: bool = False) -> np.ndarray:
    Q, _ = np.linalg.qr(rng.standard_normal((d, d)))
    ev = scale * 10.0 ** -rng.uniform(0, 4, d)
    if singular:
        ev[-1] = 0.0
    S = (Q * ev) @ Q.T
    return 0.5 * (S + S.T)


class _Spec:
    """One random loop: its model arrays, schedule and initial set, and its settings."""

    def __init__(self, rng: np.random.Generator, m: int, r: int, sp: float) -> None:
        A = rng.standard_normal((2, 2))
        self.A = A * rng.uniform(0.5, 1.3) / max(abs(np.linalg.eigvals(A)))
        self.B = rng.standard_normal((2, m))
        self.C = rng.standard_normal((r, 2))
        self.Q = _spd(rng, 2, 10.0 ** rng.uniform(-3, 3), singular=rng.uniform() < 0.1)
        self.R = _spd(rng, m, 10.0 ** rng.uniform(-3, 3))
        pick = rng.uniform()
        W0 = _spd(rng, 2, sp * 10.0 ** rng.uniform(-2, 2))
        if pick < 0.6:
            self.W = Schedule("constant", (W0,))
        elif pick < 0.85:  # W changes by value at k = 2 and 4
            self.W = Schedule("sequence", (W0, W0, 1.7 * W0, 1.7 * W0, _spd(rng, 2, sp)))
        else:  # W(0) = 0: the exact image, then growing
            self.W = Schedule("atan-squared", (W0,), 0.5)
        self.xhat0 = rng.standard_normal(2) * math.sqrt(sp)
        self.P0 = _spd(rng, 2, sp)
        self.Vs = _spd(rng, r, sp * 10.0 ** rng.uniform(-3, 1))
        self.policy = "skip" if rng.uniform() < 0.8 else "raise"
        self.max_iter = 1 if rng.uniform() < 0.03 else 200  # 1: the CVXPY fallback

    def loop(self, name: str) -> Loop:
        model = LoopModel(name, DiscreteSystem(self.A, self.B, self.C), self.Q, self.R, self.W)
        ctl = FastRobustController(max_iter=self.max_iter)
        ctl.reset()
        filt = SetMembershipFilter(self.xhat0, self.P0, on_inconsistent=self.policy)
        lp = Loop(model, filt, ctl)
        lp.reset(self.Vs)
        return lp


def _loop_state(lp: Loop) -> tuple[object, ...]:
    """What a loop carries to its next step and its record, as bytes and reprs."""
    f = lp.filter
    V = None if lp.V is None else lp.V.tobytes()
    u = None if lp.u_prev is None else lp.u_prev.tobytes()
    return (f.xhat.tobytes(), f.P.tobytes(), f.xhat.dtype, f.P.shape, f.k, lp.y.tobytes(), V, u,
            lp.controller._state.tobytes(), lp.controller.fallbacks)  # type: ignore[attr-defined]


def _outcome(fn: Callable[..., object], *args: object) -> tuple[str, object]:
    try:
        return "ok", fn(*args)
    except (DivergenceError, InconsistentMeasurementError) as exc:
        return type(exc).__name__, str(exc)


def _loops_equal(a: Loop, b: Loop) -> bool:
    """Two loops' states and last filter steps bit for bit."""
    if _loop_state(a) != _loop_state(b) or (a.last is None) != (b.last is None):
        return False
    return a.last is None or same_fields(a.last, b.last)


def _readings(rng: np.random.Generator, loops: list[Loop], specs: list[_Spec], us: list,
              k: int, sp: float) -> tuple[list[LoopObservation], list[np.ndarray]]:
    """Per loop, a true state in its prior and a reading inside its bound; now and then a
    reading far outside, a state beyond the limit or NaN, a shift of the origin."""
    seen, states = [], []
    for j, (lp, s) in enumerate(zip(loops, specs, strict=True)):
        prior, _ = lp.filter.predict(us[j], s.A, s.B, s.W(k), check=False)
        x = prior.sample(rng, 1)[0]
        r = s.C.shape[0]
        v = np.linalg.cholesky(s.Vs + 1e-300 * np.eye(r)) @ rng.uniform(-1, 1, r) / math.sqrt(r)
        y = s.C @ x + v
        pick = rng.uniform()
        if pick < 0.05:  # a reading far outside: skipped, or the error under "raise"
            y = y + 1e3 * math.sqrt(float(np.max(np.abs(prior.shape)))) + 10.0
        elif pick < 0.07:  # a state beyond the divergence limit, or not finite
            x = x * 1e12 + (1e12 * sp if pick < 0.06 else math.nan)
        shift = rng.standard_normal(2) * math.sqrt(sp) if rng.uniform() < 0.05 else None
        seen.append(LoopObservation(y, s.Vs, shift))
        states.append(x)
    return seen, states


def _drive(rng: np.random.Generator, plant: Callable[[LoopBank], None] | None = None,
           taken: list[int] | None = None) -> tuple[int, bool]:
    """One random bank of 1-4 loops against its twin loops stepped one by one, 6 steps:
    (steps compared, all bit-equal). ``plant`` alters the bank (the checker's own test);
    ``taken`` counts the steps whose controls and whose updates the bank itself took, and
    the loop-steps whose containment verdict it carried."""
    L = int(rng.integers(1, 5))
    m, r = int(rng.integers(1, 3)), int(rng.integers(1, 3))
    sp = 10.0 ** rng.uniform(-4, 4)
    specs = [_Spec(rng, m, r, sp) for _ in range(L)]
    alone = [s.loop(f"a{j}") for j, s in enumerate(specs)]
    banked = [s.loop(f"a{j}") for j, s in enumerate(specs)]
    sc_a = [_Scale(problem_scale(lp.filter.xhat, lp.filter.P)) for lp in alone]
    sc_b = [_Scale(problem_scale(lp.filter.xhat, lp.filter.P)) for lp in banked]
    bank = LoopBank.of(banked, sc_b, _limit)
    assert bank is not None
    if plant is not None:
        plant(bank)
    if taken is not None:
        real_update = bank.update

        def update(*args):  # type: ignore[no-untyped-def]
            code = real_update(*args)
            taken[1] += code is not None
            return code

        bank.update = update  # type: ignore[method-assign]
    steps = 0
    for k in range(6):
        ca: list = []
        cb: list = []
        oa = _outcome(_decide, None, [lp.control for lp in alone], ca, k)
        ob = _outcome(_decide, bank, [lp.control for lp in banked], cb, k)
        if oa[0] != ob[0] or len(ca) != len(cb) or not all(map(same_fields, ca, cb)):
            return steps, False
        if oa[0] != "ok":
            return steps, oa[1] == ob[1]
        if taken is not None:
            taken[0] += ob[1] is bank.us
        us = oa[1]
        seen, states = _readings(rng, alone, specs, us, k, sp)
        ua = _outcome(_advance, None, alone, sc_a, k, us, states, seen)
        ub = _outcome(_advance, bank, banked, sc_b, k, ob[1], states, seen)
        if ua != ub or not all(map(_loops_equal, alone, banked)):
            return steps, False
        if ua[0] == "ok":  # the table's containment: the bank's verdict is contains()' own
            for la, lb, x in zip(alone, banked, states, strict=True):
                hinted = "_inside" in lb.filter.estimate.__dict__
                if taken is not None:
                    taken[2] += hinted
                if la.filter.estimate.contains(x, 1e-9) is not lb.filter.estimate.contains(x, 1e-9):
                    return steps, False
        steps += 1
        if ua[0] != "ok":
            break
    return steps, True


def test_bank_is_the_loops_one_by_one_bit_for_bit() -> None:
    # 600 random banks (1-4 loops, m and r 1-2, scales 1e-4..1e4, singular Q, W constant,
    # changing by value and starting at 0, readings far outside under "skip" and "raise",
    # states beyond the limit or NaN, reference shifts, a few CVXPY fallbacks), 6 steps each
    rng = np.random.default_rng(2026)
    compared = 0
    taken = [0, 0, 0]
    for i in range(600):
        n, ok = _drive(rng, taken=taken)
        assert ok, f"bank {i} differs at step {n}"
        compared += n
    assert compared > 3000
    # the bank took the steps itself (a bank that gave every step back would pass trivially)
    assert taken[0] >= compared and taken[1] >= 0.9 * compared, (taken, compared)
    assert taken[2] >= 0.9 * compared  # loop-steps whose containment the bank decided


def test_comparison_sees_a_reassociated_sum() -> None:
    # the planted bank's filter returns each centre as (x + 1) - 1: the same real number
    # after a reassociated sum, other last bits: the comparison must see it
    def plant(bank: LoopBank) -> None:
        real = bank._sk

        def step2_bank(*args):
            code = real.step2_bank(*args)
            xo = args[14]
            xo[:, 0] = (xo[:, 0] + 1.0) - 1.0
            return code

        bank._sk = types.SimpleNamespace(step2_bank=step2_bank, BANK_OK=real.BANK_OK,  # type: ignore[assignment]
                                         BANK_STATE_BEYOND=real.BANK_STATE_BEYOND)

    rng = np.random.default_rng(5)
    assert not all(_drive(rng, plant)[1] for _ in range(20))


def test_comparison_sees_a_wrong_containment_verdict() -> None:
    # the planted bank's filter call reports every decided verdict the other way round
    from robq_sim.sets.kernel_layout import OUT_SIZE

    def plant(bank: LoopBank) -> None:
        real = bank._sk

        def step2_bank(*args):
            code = real.step2_bank(*args)
            col = args[13][:, OUT_SIZE + 1]
            col[col >= 0.0] = 1.0 - col[col >= 0.0]
            return code

        bank._sk = types.SimpleNamespace(step2_bank=step2_bank, BANK_OK=real.BANK_OK,  # type: ignore[assignment]
                                         BANK_STATE_BEYOND=real.BANK_STATE_BEYOND)

    rng = np.random.default_rng(7)
    assert not all(_drive(rng, plant)[1] for _ in range(20))


def test_comparison_sees_the_warm_starts_swapped() -> None:
    # the planted bank solves each loop from the next loop's warm start (the loops' states
    # in another order): the certified answers move in their last bits, which must be seen
    def plant(bank: LoopBank) -> None:
        real = bank._fk

        def control_bank(packs, P, X, states, outs):
            rolled = np.ascontiguousarray(np.roll(states, 1, axis=0))
            bad = real.control_bank(packs, P, X, rolled, outs)
            states[:] = np.roll(rolled, -1, axis=0)
            return bad

        bank._fk = types.SimpleNamespace(control_bank=control_bank, OUT_HEAD=real.OUT_HEAD)  # type: ignore[assignment]

    rng = np.random.default_rng(6)
    results = [_drive(rng, plant)[1] for _ in range(40)]
    assert not all(results)


def _digest(scenario: str, steps: int) -> str:
    from test_table_hashes import table_digest

    return table_digest(run(scenario, seed=3, steps=steps, figures=False, progress=False).table)


@pytest.mark.parametrize(("scenario", "steps"), [("arm-servo", 120), ("arm-waypoints", 210),
                                                 ("paper-example1", 30)])
def test_runs_with_and_without_the_bank_are_one_table(scenario, steps, monkeypatch) -> None:
    # the runner's bank against its loops one by one on whole runs: arm-waypoints shifts
    # the reference at k = 100 and 200 (the bank reads the shifted estimates back);
    # paper-example1's W(k) grows every step (a new pack and limit at every step)
    decided: set[int] = set()  # the steps whose controls the bank decided
    real_control, real_lane = LoopBank.control, LoopBank.lane_control
    real_step = LoopBank.lane_step

    def counted(self, k):
        res = real_control(self, k)
        if res is not None:
            decided.add(k)
        return res

    # the runner's lane (tests/test_lane.py): the same calls, the controls at k + 1 also
    # by the lane's fused call after step k
    def counted_lane(self, k):
        res = real_lane(self, k)
        if res is not None:
            decided.add(k)
        return res

    def counted_step(self, k, *a):
        code = real_step(self, k, *a)
        if self.next_controls is not None:
            decided.add(k + 1)
        return code

    monkeypatch.setattr(LoopBank, "control", counted)
    monkeypatch.setattr(LoopBank, "lane_control", counted_lane)
    monkeypatch.setattr(LoopBank, "lane_step", counted_step)
    with_bank = _digest(scenario, steps)
    assert decided == set(range(steps))  # every step took the bank
    monkeypatch.setattr(LoopBank, "of", classmethod(lambda cls, *a: None))
    assert _digest(scenario, steps) == with_bank


def test_bank_is_not_built_off_the_compiled_bound_paths() -> None:
    rng = np.random.default_rng(1)
    spec = _Spec(rng, 1, 1, 1.0)
    scales = [_Scale(1.0)]
    assert LoopBank.of([spec.loop("x")], scales, _limit) is not None
    lp = spec.loop("x")  # a W that is not a Schedule: its shape and dtype are not known
    lp.model = lp.model._replace(W=lambda k: spec.W(k))
    assert LoopBank.of([lp], scales, _limit) is None
    tr = spec.loop("x")  # the trace criterion has no compiled step
    tr.filter = SetMembershipFilter(spec.xhat0, spec.P0, criterion="trace")
    tr._bind()
    assert LoopBank.of([tr], scales, _limit) is None
    shared = spec.loop("x")  # one controller for two loops
    other = spec.loop("y")
    other.controller = shared.controller
    other._bind()
    assert LoopBank.of([shared, other], [_Scale(1.0), _Scale(1.0)], _limit) is None
    assert LoopBank.of([], [], _limit) is None


def test_numpy_path_builds_no_bank(monkeypatch) -> None:
    # a process on the numpy path whose kernels were never loaded steps its loops alone
    import robq_sim.control.fast as fast
    import robq_sim.estimation.setmembership as sm
    import robq_sim.kernels as kernels

    spec = _Spec(np.random.default_rng(2), 1, 1, 1.0)
    monkeypatch.setattr(fast, "_NB", None)
    monkeypatch.setattr(sm, "_kernels", None)
    monkeypatch.setattr(kernels, "_path", "numpy")
    assert LoopBank.of([spec.loop("x")], [_Scale(1.0)], _limit) is None
    monkeypatch.setattr(kernels, "_path", "compiled")
    assert LoopBank.of([spec.loop("x")], [_Scale(1.0)], _limit) is not None


@pytest.mark.parametrize("C", [[1.0, 0.0], [0.0, 1.0]])
def test_divergence_in_a_bank_run_is_the_per_loop_error(C, monkeypatch) -> None:
    # tests/test_divergence.py's unstable system under the robust law (a bank of one
    # loop): the fused checks find the step the per-loop checks find, and the runner
    # raises their message (a state, or P for the unobserved direction)
    from test_divergence import _doc

    from robq_sim.scenarios import parse_scenario

    def diverge() -> tuple[str, int | None]:
        with pytest.raises(DivergenceError) as info:
            run(parse_scenario(_doc(C)), seed=2, figures=False, progress=False)
        return str(info.value), info.value.k

    calls = {"bank": 0}
    real_update = LoopBank.update

    def counted(self, *a):
        code = real_update(self, *a)
        calls["bank"] += code is not None
        return code

    monkeypatch.setattr(LoopBank, "update", counted)
    msg, k = diverge()
    assert calls["bank"] == k  # every step up to the error went through the bank
    monkeypatch.setattr(LoopBank, "of", classmethod(lambda cls, *a: None))
    msg2, k2 = diverge()
    assert (msg, k) == (msg2, k2)
    assert "diverged at k=" in msg


def test_containment_verdict_is_contains_own() -> None:
    # the verdict a bank's set carries: contains() of the same set without it, for states
    # over the prior out to its boundary and beyond (inside and outside the fused set),
    # scales 1e-8, 1 and 1e8
    import robq_sim.loops as loops_mod
    from robq_sim.output.recorders import CONTAINS_RTOL
    from robq_sim.sets.ellipsoid import Ellipsoid

    assert loops_mod._CONTAINS_RTOL == CONTAINS_RTOL  # the rtol the bank decides for
    rng = np.random.default_rng(9)
    spec = _Spec(rng, 1, 1, 1.0)
    spec.policy = "skip"
    decided = 0
    seen_verdicts = {True: 0, False: 0}
    for i in range(3000):
        scale = 10.0 ** rng.choice([-8.0, 0.0, 8.0])
        lp = spec.loop("x")
        lp.filter.estimate = Ellipsoid.trusted(rng.standard_normal(2) * scale, _spd(rng, 2, scale * scale))
        bank = LoopBank.of([lp], [_Scale(scale)], _limit)
        assert bank is not None
        W0 = spec.W(0)
        bank._refresh(0, [W0], [W0.tobytes()])  # W(0)'s limit, as control(0) sets it (no solve)
        u = rng.standard_normal(1) * scale
        prior, _ = lp.filter.predict(u, spec.A, spec.B, W0, check=False)
        # a true state in the prior, out to its boundary and a little beyond
        d = rng.standard_normal(2)
        d /= math.sqrt(float(d @ np.linalg.solve(prior.shape, d)))
        x = prior.center + d * rng.uniform(0.0, 1.0) ** 0.25
        y = spec.C @ x
        # the state the bank is handed (the one the record tests): the reading's, or one
        # moved out along its offset from the prior's centre (outside the fused set too)
        if rng.uniform() < 0.5:
            x = x + (x - prior.center) * rng.uniform(0.0, 3.0)
        code = bank.update(0, [u], [x], [LoopObservation(y, spec.Vs * scale * scale)])
        est = lp.filter.estimate
        if code is None or "_inside" not in est.__dict__:
            continue
        plain = Ellipsoid.trusted(est.center, est.shape)
        verdict = est.contains(x, CONTAINS_RTOL)
        assert verdict is plain.contains(x, CONTAINS_RTOL), i
        seen_verdicts[verdict] += 1
        assert est.contains(x, 1e-6) is plain.contains(x, 1e-6)  # another rtol: not the verdict's
        decided += 1
    # most loop-steps carry a verdict (the rest: readings skipped, sets the closed form
    # leaves to the general path), both verdicts among them
    assert decided > 1500 and min(seen_verdicts.values()) > 200, (decided, seen_verdicts)
