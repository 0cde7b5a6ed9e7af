"""The lane kernel's stage cost against numpy's own x.dot(Q).dot(x) + (0 + (0 + u r) u),
bit for bit, and its check refusing a stage cost that rounds otherwise."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from robq_sim.kernels import kernel_path

pytestmark = pytest.mark.skipif(kernel_path() != "compiled", reason="compiled path only")


def _numpy_stage(x: np.ndarray, Q: np.ndarray, r: float, u: float) -> float:
    return float(x.dot(Q).dot(x)) + (0.0 + (0.0 + u * r) * u)


@pytest.mark.parametrize("scale", [1e-8, 1.0, 1e8])
def test_stage_costs_are_numpys_to_the_bit(scale) -> None:
    from robq_sim import lane_kernel as lk

    fn = lk.addresses()
    assert fn is not None
    rng = np.random.default_rng(11)
    n = 20000
    X = rng.standard_normal((n, 2)) * scale * 10.0 ** rng.uniform(-3, 3, (n, 1))
    M = rng.standard_normal((n, 2, 2))
    # symmetric PSD weights as the models have them, and general ones
    Q = np.ascontiguousarray(np.where(np.arange(n)[:, None, None] % 3 != 0,
                                      M @ M.transpose(0, 2, 1), M))
    r00 = rng.uniform(0.0, 3.0, n)
    U = rng.standard_normal((n, 1)) * scale
    got = np.empty(n)
    lk.stage_costs(fn, Q, r00, X, U, np.empty(2), got)
    want = np.array([_numpy_stage(x, q, r, float(u[0]))
                     for x, q, r, u in zip(X, Q, r00.tolist(), U, strict=True)])
    assert np.array_equal(got.view(np.int64), want.view(np.int64))
    # a scalar form rounds otherwise (numpy's BLAS uses fused multiply-adds): the bits
    # above are not those of any form
    scalar = (X[:, 0] * (X[:, 0] * Q[:, 0, 0] + X[:, 1] * Q[:, 1, 0])
              + X[:, 1] * (X[:, 0] * Q[:, 0, 1] + X[:, 1] * Q[:, 1, 1]))
    assert not np.array_equal(scalar, np.array([float(x.dot(q).dot(x)) for x, q in zip(X, Q, strict=True)]))


def test_check_passes_numpys_bits_and_refuses_a_scalar_form(monkeypatch) -> None:
    from robq_sim import lane_kernel as lk

    fn = lk.addresses()
    assert fn is not None
    assert lk.check(fn)

    def scalar(fn, Q, r00, X, U, work, out):  # the same cost, without numpy's BLAS
        for j in range(X.shape[0]):
            x0, x1 = X[j]
            q = Q[j]
            u = U[j, 0]
            out[j] = (x0 * (x0 * q[0, 0] + x1 * q[1, 0]) + x1 * (x0 * q[0, 1] + x1 * q[1, 1])
                      + (0.0 + (0.0 + u * r00[j]) * u))

    monkeypatch.setattr(lk, "stage_costs", scalar)
    assert not lk.check(fn)


def test_the_kernels_clock_is_perf_counters() -> None:
    # clock_gettime(CLOCK_MONOTONIC), read from the compiled code, against perf_counter
    from robq_sim import lane_kernel as lk

    clock = lk.clock_address()
    assert clock is not None
    ts = np.zeros(2, dtype=np.int64)
    before = time.perf_counter()
    ns = lk._now(clock, ts)
    after = time.perf_counter()
    # perf_counter's float of the same ns count: within its rounding (1 us at ~1e9 s)
    assert before - 1e-6 <= ns * 1e-9 <= after + 1e-6
    assert math.isfinite(ns * 1e-9)
