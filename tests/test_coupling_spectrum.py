"""The coupling frequency-response estimator against a linear 3-axis plant whose coupling
is known in closed form.

The plant: per axis the exact ZOH of x'' = a (u - x) - b x' (T = 10 ms), and axis Y's
position also receives c times axis X's position through a first-order low-pass
(pole p): y(k+1) += c (1 - p) s(k), s(k+1) = p s(k) + (1 - p) x(k). Its frequency
response G(z) = C (zI - A)^-1 B at z = exp(j 2 pi f T) is computed independently of the
estimator, by solving the 9-state system at each line.
"""

from __future__ import annotations

import numpy as np
import pytest

from robq_sim.decoupling.spectrum import (
    SpectrumSettings,
    SweepSettings,
    coupling_spectrum,
    coupling_vs_amplitude,
    spectrum_lines,
)
from robq_sim.identify import zoh_axis

T = 0.01
AB = ((1900.0, 80.0), (700.0, 40.0), (1800.0, 60.0))


class CoupledLinear:
    """9 states: [x, vx, y, vy, z, vz, s] + 2 unused; u (3,) mm. ``c``: X -> Y gain,
    ``p``: the low-pass pole; ``cubic``: a nonlinearity y += cubic * x^3 (mm) to break
    linearity on purpose."""

    def __init__(self, c: float = 0.3, p: float = 0.9, cubic: float = 0.0) -> None:
        A = np.zeros((7, 7))
        B = np.zeros((7, 3))
        for j, (a, b) in enumerate(AB):
            Ad, Bd = zoh_axis(a, b, T)
            A[2 * j:2 * j + 2, 2 * j:2 * j + 2] = Ad
            B[2 * j:2 * j + 2, j] = Bd[:, 0]
        A[6, 6] = p
        A[6, 0] = 1.0 - p
        A[2, 6] = c * (1.0 - p)
        self.A, self.B, self.cubic = A, B, cubic
        self.reset(np.zeros((3, 2)))

    def reset(self, x0) -> None:
        self.x = np.zeros(7)

    def step(self, u) -> None:
        self.x = self.A @ self.x + self.B @ np.asarray(u, dtype=float)
        if self.cubic:
            self.x[2] += self.cubic * self.x[0] ** 3

    def axis_states(self) -> np.ndarray:
        return self.x[:6].reshape(3, 2)

    def response(self, f: np.ndarray) -> np.ndarray:
        C = np.zeros((3, 7))
        C[0, 0] = C[1, 2] = C[2, 4] = 1.0
        out = np.empty((f.size, 3, 3), dtype=complex)
        for i, fi in enumerate(f):
            z = np.exp(2j * np.pi * fi * T)
            out[i] = C @ np.linalg.solve(z * np.eye(7) - self.A, self.B)
        return out


def test_lines_span_point_one_hz_to_below_nyquist():
    k = spectrum_lines(1000, T, 0.1, 8)
    f = k / (1000 * T)
    assert f[0] == pytest.approx(0.1) and f[-1] == pytest.approx(49.9)
    assert np.all(np.diff(k) > 0)


@pytest.mark.parametrize("amp", [1e-8, 1.0, 1e8])
def test_estimate_matches_the_known_coupling(amp):
    """Gain within 1e-6 relative and phase within 1e-4 deg of the closed form, at every
    line and every entry, at any amplitude (the estimator is linear; 1e-6 leaves room for
    the transient left after 200 settle samples: the slowest pole here is the low-pass at
    0.9, 0.9^200 ~ 7e-10, and the lightly damped Y axis' ~ exp(-20 * 2) ~ 4e-18)."""
    plant = CoupledLinear()
    s = SpectrumSettings(T=T, amplitude_mm=amp)
    out = coupling_spectrum(plant, s)
    f = np.asarray(out["freq_hz"])
    G = plant.response(f)
    gain = np.asarray(out["gain"])
    scale = np.max(np.abs(G))
    np.testing.assert_allclose(gain, np.abs(G), rtol=0, atol=1e-6 * scale)
    big = np.abs(G) > 1e-3 * scale  # phase is defined where the gain is resolved
    dphi = (np.asarray(out["phase_deg"]) - np.degrees(np.angle(G)) + 180.0) % 360.0 - 180.0
    assert np.max(np.abs(dphi[big])) < 1e-4
    # the only coupling is X -> Y: every other off-diagonal gain is zero
    rel = np.asarray(out["relative_pct"])
    assert np.max(rel[:, 1, 0]) > 10.0
    mask = ~np.eye(3, dtype=bool)
    mask[1, 0] = False
    assert np.max(rel[:, mask]) < 1e-6


def test_estimate_detects_a_wrong_coupling():
    """The check is not vacuous: the estimate of a plant with c = 0.3 is compared with the
    closed form of c = 0.33 (10% off) and fails the tolerance above."""
    out = coupling_spectrum(CoupledLinear(c=0.3), SpectrumSettings(T=T))
    f = np.asarray(out["freq_hz"])
    G = CoupledLinear(c=0.33).response(f)
    err = np.max(np.abs(np.asarray(out["gain"]) - np.abs(G)))
    assert err > 1e-3 * np.max(np.abs(G))


def test_sweep_is_flat_for_a_linear_plant_and_not_for_a_cubic_one():
    s = SweepSettings(T=T, amplitudes_mm=(0.1, 1.0, 2.0), reference_mm=1.0)
    lin = coupling_vs_amplitude(CoupledLinear(), s)
    assert lin["linear_within_pct"] < 1e-6
    cub = coupling_vs_amplitude(CoupledLinear(cubic=0.05), s)
    assert cub["linear_within_pct"] > 1.0
    assert cub["max_cross_pct"][2] > cub["max_cross_pct"][0]


def test_bad_settings_are_named_errors():
    from robq_sim.errors import InputError

    with pytest.raises(InputError, match="n_period"):
        spectrum_lines(4, T, 0.1, 8)
    with pytest.raises(InputError, match="f_lo_hz"):
        spectrum_lines(1000, T, 60.0, 8)
    with pytest.raises(InputError, match="reference_mm"):
        coupling_vs_amplitude(CoupledLinear(), SweepSettings(T=T, reference_mm=3.0))
