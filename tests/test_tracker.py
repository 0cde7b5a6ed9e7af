"""The laser tracker: error bound r(d), the three error models, determinism, input errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robq_sim.errors import InputError
from robq_sim.plants.tracker import TRACKER_MODELS, LaserTracker

TOOL = np.array([0.4869, 0.10915, 0.431859])  # m, the arm's home tool position
N = 4000


def test_radius_formula() -> None:
    t = LaserTracker([0.0, 0.0, 0.0])
    assert t.radius_mm([1.0, 0.0, 0.0]) == pytest.approx(0.020, abs=1e-15)
    assert t.radius_mm([0.0, 0.0, 0.0]) == pytest.approx(0.015, abs=1e-15)
    assert t.radius_mm([0.0, 3.0, 4.0]) == pytest.approx(0.040, abs=1e-15)
    assert t.V([1.0, 0.0, 0.0]) == pytest.approx(0.020**2, rel=1e-12)
    t2 = LaserTracker([1.0, 1.0, 1.0], base_mm=0.01, per_metre_mm=0.002)
    assert t2.radius_mm([1.0, 1.0, 3.0]) == pytest.approx(0.014, abs=1e-15)


@pytest.mark.parametrize("model", ["uniform", "sphere", "worst"])
def test_readings_within_radius(model: str) -> None:
    t = LaserTracker([1.95, 0.10, 0.80], model=model)
    rng = np.random.default_rng(1234)
    r_expected = t.radius_mm(TOOL)
    for i in range(N):
        tool = TOOL + 0.001 * np.sin(i) * np.ones(3)
        reading, r = t.measure(tool, rng)
        assert r == pytest.approx(t.radius_mm(tool), abs=1e-15)
        err = np.linalg.norm(reading - tool * 1000.0)
        assert err <= r * (1 + 1e-9)
        assert np.all(np.abs(reading - tool * 1000.0) <= r * (1 + 1e-9))  # per-axis V = r^2
    assert 0.0224 < r_expected < 0.0226  # ~1.5 m away


def test_uniform_fills_the_ball_sphere_is_on_it() -> None:
    rng = np.random.default_rng(7)
    uni = LaserTracker([0.0, 0.0, 0.0], model="uniform")
    sph = LaserTracker([0.0, 0.0, 0.0], model="sphere")
    p = np.array([1.0, 0.0, 0.0])
    e_u = np.array([uni.measure(p, rng)[0] - 1000.0 * p for _ in range(N)])
    e_s = np.array([sph.measure(p, rng)[0] - 1000.0 * p for _ in range(N)])
    r = 0.020
    rho_u = np.linalg.norm(e_u, axis=1) / r
    # Uniform in the ball: P(rho < 1/2) = 1/8; mean of each component ~ 0.
    assert abs(np.mean(rho_u < 0.5) - 0.125) < 0.02
    assert np.all(np.abs(e_u.mean(axis=0)) < 0.05 * r)
    np.testing.assert_allclose(np.linalg.norm(e_s, axis=1), r, rtol=1e-9)
    assert np.all(np.abs(e_s.mean(axis=0)) < 0.05 * r)


def test_worst_direction() -> None:
    t = LaserTracker([0.0, 0.0, 0.0], model="worst")
    rng = np.random.default_rng(0)
    p = np.array([1.0, 0.0, 0.0])
    reading, r = t.measure(p, rng)
    np.testing.assert_allclose(reading - 1000 * p, np.full(3, r / np.sqrt(3)), atol=1e-12)
    reading, r = t.measure(p, rng, worst_direction=[0.0, -2.0, 0.0])
    np.testing.assert_allclose(reading - 1000 * p, [0.0, -r, 0.0], atol=1e-12)
    with pytest.raises(InputError, match=r"worst_direction: expected a non-zero vector"):
        t.measure(p, rng, worst_direction=[0.0, 0.0, 0.0])
    with pytest.raises(InputError, match=r"worst_direction: expected \(3,\)"):
        t.measure(p, rng, worst_direction=[1.0, 0.0])


@pytest.mark.parametrize("model", ["uniform", "sphere"])
def test_deterministic_for_a_seed(model: str) -> None:
    t = LaserTracker([1.95, 0.10, 0.80], model=model)
    a = [t.measure(TOOL, np.random.default_rng(42))[0] for _ in range(3)]
    rng1, rng2 = np.random.default_rng(5), np.random.default_rng(5)
    s1 = np.array([t.measure(TOOL, rng1)[0] for _ in range(50)])
    s2 = np.array([t.measure(TOOL, rng2)[0] for _ in range(50)])
    np.testing.assert_array_equal(a[0], a[1])
    np.testing.assert_array_equal(s1, s2)
    assert not np.array_equal(s1[0], s1[1])


def test_bad_inputs_name_the_argument() -> None:
    with pytest.raises(InputError, match=r"^position_m: expected \(3,\)"):
        LaserTracker([0.0, 0.0])
    with pytest.raises(InputError, match=r"^position_m: expected finite"):
        LaserTracker([0.0, np.nan, 0.0])
    with pytest.raises(InputError, match=r"^base_mm: expected a non-negative"):
        LaserTracker([0.0, 0.0, 0.0], base_mm=-1.0)
    with pytest.raises(InputError, match=r"^per_metre_mm: expected a non-negative"):
        LaserTracker([0.0, 0.0, 0.0], per_metre_mm=-0.1)
    with pytest.raises(InputError, match=r"^model: expected one of"):
        LaserTracker([0.0, 0.0, 0.0], model="gaussian")
    t = LaserTracker([0.0, 0.0, 0.0])
    with pytest.raises(InputError, match=r"^tool_pos_m: expected \(3,\)"):
        t.measure([1.0, 2.0, 3.0, 4.0], np.random.default_rng(0))
    with pytest.raises(InputError, match=r"^tool_pos_m: expected \(3,\)"):
        t.radius_mm([1.0])
    with pytest.raises(InputError, match=r"^rng: expected a numpy.random.Generator"):
        t.measure([1.0, 0.0, 0.0], 42)  # type: ignore[arg-type]


@pytest.mark.parametrize("model", TRACKER_MODELS)
@pytest.mark.parametrize("scale", [1e-8, 1.0, 1e8])
def test_reading_list_is_the_numpy_expression_to_the_bit(model: str, scale: float) -> None:
    # The reference: the reading as (3,) numpy expressions with the same draws; the scalar
    # path must round every element the same way (exact comparison of the bytes).
    tr = LaserTracker([0.5, -1.0, 0.3], model=model)
    gen = np.random.default_rng(11)
    for _ in range(300):
        p = gen.uniform(-2.0, 2.0, 3) * scale
        off = gen.uniform(-2000.0, 2000.0, 3) * scale
        direction = gen.normal(size=3)
        r = tr.radius_of(p)
        seed = int(gen.integers(2**32))
        a, b = np.random.default_rng(seed), np.random.default_rng(seed)
        if model == "worst":
            e = r * (direction / np.linalg.norm(direction))
        else:
            g = a.standard_normal(3)
            n = math.sqrt(g.dot(g))
            rho = r if model == "sphere" else r * float(a.random()) ** (1.0 / 3.0)
            e = g * (rho / n)
        want = p * 1000.0 + e - off
        got = np.array(tr.reading_list(p, r, b, direction, off))
        assert got.tobytes() == want.tobytes()
        assert np.array(tr.reading_list(p, r, np.random.default_rng(seed), direction)).tobytes() \
            == (p * 1000.0 + e).tobytes()
