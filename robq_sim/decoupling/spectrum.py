"""Cross-axis coupling as a 3 x 3 frequency response, and its amplitude dependence.

The plant is driven on one Cartesian command axis j at a time (the others held at 0) by a
multisine: cosines at DFT lines k / (N T) Hz of one period of N samples, Schroeder phases,
scaled to a peak of ``amplitude_mm``. The first ``settle`` samples (the start from rest) are
discarded; over the next N samples the command and every axis' position are periodic, so
each excited line is one DFT bin and

    G_ij(f_k) = X_i(f_k) / U_j(f_k)

is the frequency response from command j to position i (mm/mm) at f_k, exactly for a linear
plant in periodic steady state (the estimate's only errors are the transient left after
``settle`` samples and, on a nonlinear plant, the harmonics and intermodulation that fall on
the excited lines). ``gain`` = |G_ij|, ``phase_deg`` = arg G_ij in (-180, 180], and
``relative_pct`` = 100 |G_ij| / |G_jj| (the response of axis i in % of the excited axis'
own, the frequency-resolved counterpart of the map's time-domain peak ratio).

The lines: ``lines_per_decade`` log-spaced lines from ``f_lo_hz`` (0.1 Hz: the period is
N T >= 10 s) up to the last DFT line below the control loop's Nyquist frequency 1 / (2 T)
(49.9 Hz at T = 10 ms with N = 1000).

Amplitude sweep (:func:`coupling_vs_amplitude`): the same measurement at each amplitude on
a shorter period; per amplitude the largest off-diagonal ``relative_pct`` over the lines at
or below ``low_band_hz`` and over all lines, and the deviation of each amplitude's G from
the reference amplitude's, max over lines and entries of |G(a) - G(a_ref)| / max_j |G_jj(a_ref)|
in % (0 for a linear plant).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from robq_sim.arrays import Array
from robq_sim.errors import InputError

__all__ = [
    "SpectrumSettings",
    "SweepSettings",
    "coupling_spectrum",
    "coupling_vs_amplitude",
    "frequency_response",
    "spectrum_lines",
]



class StepPlant(Protocol):
    """What the measurement needs: reset to rest, one control period, the (3, 2) states."""

    def reset(self, x0: ArrayLike) -> None: ...

    def step(self, u_mm: ArrayLike) -> None: ...

    def axis_states(self) -> Array: ...


class SpectrumSettings(NamedTuple):
    """The frequency-response measurement: period ``n_period`` samples of ``T`` s, the
    first ``settle`` samples discarded, ``amplitude_mm`` peak per excited axis, lines from
    ``f_lo_hz`` with ``lines_per_decade``."""

    T: float = 0.01
    n_period: int = 1000
    settle: int = 200
    amplitude_mm: float = 1.0
    f_lo_hz: float = 0.1
    lines_per_decade: int = 8


class SweepSettings(NamedTuple):
    """The amplitude sweep: ``amplitudes_mm``, each measured like :class:`SpectrumSettings`
    with ``n_period``, ``settle``, ``f_lo_hz``, ``lines_per_decade``; ``reference_mm`` the
    amplitude the others are compared with; ``low_band_hz`` the low-speed band's top."""

    T: float = 0.01
    amplitudes_mm: tuple[float, ...] = (0.1, 0.2, 0.5, 1.0, 2.0)
    reference_mm: float = 1.0
    n_period: int = 250
    settle: int = 100
    f_lo_hz: float = 0.4
    lines_per_decade: int = 5
    low_band_hz: float = 2.0


def spectrum_lines(n_period: int, T: float, f_lo_hz: float, lines_per_decade: int) -> NDArray[np.int64]:
    """The excited lines' DFT bins: log spaced from ``f_lo_hz`` to the last bin below Nyquist.

    Parameters
    ----------
    n_period : int
        The period N in samples (>= 8).
    T : float
        The sample period in s.
    f_lo_hz : float
        The lowest line's frequency in Hz (the nearest bin, at least bin 1).
    lines_per_decade : int
        Lines per decade of frequency (>= 1; coinciding bins are merged).

    Returns
    -------
    numpy.ndarray
        Bin indices k (increasing, distinct), f_k = k / (N T), the last N/2 - 1.

    Raises
    ------
    InputError
        For a bad argument, named with what was expected.
    """
    if isinstance(n_period, bool) or not isinstance(n_period, int) or n_period < 8:
        raise InputError(f"n_period: expected a whole number >= 8, found {n_period!r}")
    if not (isinstance(T, float | int) and T > 0 and math.isfinite(T)):
        raise InputError(f"T: expected a positive period in s, found {T!r}")
    if isinstance(lines_per_decade, bool) or not isinstance(lines_per_decade, int) or lines_per_decade < 1:
        raise InputError(f"lines_per_decade: expected a whole number >= 1, found {lines_per_decade!r}")
    k_hi = n_period // 2 - 1
    k_lo = max(1, round(f_lo_hz * n_period * T))
    if not f_lo_hz > 0 or k_lo >= k_hi:
        top = k_hi / (n_period * T)
        raise InputError(f"f_lo_hz: expected 0 < f_lo_hz below {top:g} Hz, found {f_lo_hz!r}")
    n = max(2, math.ceil(lines_per_decade * math.log10(k_hi / k_lo)) + 1)
    k = np.unique(np.rint(np.geomspace(k_lo, k_hi, n)).astype(np.int64))
    return k


def _multisine(k: NDArray[np.int64], N: int, amp: float) -> Array:
    K = k.size
    phi = -math.pi * np.arange(1, K + 1) * np.arange(K) / K  # Schroeder: low crest factor
    n = np.arange(N)
    s = np.cos(2.0 * math.pi * np.outer(n, k) / N + phi).sum(axis=1)
    return np.asarray(s * (amp / float(np.max(np.abs(s)))), dtype=float)


def frequency_response(plant: StepPlant, k: NDArray[np.int64], n_period: int, settle: int,
                       amplitude_mm: float) -> tuple[Array, int]:
    """The 3 x 3 frequency response from command to position at the bins ``k``.

    Parameters
    ----------
    plant : StepPlant
        reset / step / axis_states; one step is one period.
    k : numpy.ndarray
        The excited DFT bins (:func:`spectrum_lines`).
    n_period : int
        The period N in samples.
    settle : int
        Samples discarded before the measured period (>= 0).
    amplitude_mm : float
        The multisine's peak per excited axis (mm, > 0).

    Returns
    -------
    G : numpy.ndarray
        (F, 3, 3) complex, row i the responding axis, column j the excited one (mm/mm).
    clips : int
        The plant's torque clip count over the three experiments (0 without ``clip_count``).

    Raises
    ------
    InputError
        For a bad amplitude or settle count.
    """
    if not (amplitude_mm > 0 and math.isfinite(amplitude_mm)):
        raise InputError(f"amplitude_mm: expected a positive amplitude, found {amplitude_mm!r}")
    if isinstance(settle, bool) or not isinstance(settle, int) or settle < 0:
        raise InputError(f"settle: expected a whole number >= 0, found {settle!r}")
    sig = _multisine(k, n_period, amplitude_mm)
    n_total = settle + n_period
    u = sig[np.arange(n_total) % n_period]  # periodic from n = 0: the window sees whole periods
    G = np.zeros((k.size, 3, 3), dtype=complex)
    clips = 0
    for j in range(3):
        plant.reset(np.zeros((3, 2)))
        X = np.empty((n_total + 1, 3))
        X[0] = plant.axis_states()[:, 0]
        cmd = np.zeros(3)
        for n in range(n_total):
            cmd[j] = u[n]
            plant.step(cmd)
            X[n + 1] = plant.axis_states()[:, 0]
        clips += int(getattr(plant, "clip_count", 0))
        win = slice(settle, settle + n_period)
        Xf = np.fft.fft(X[win], axis=0)[k]  # (F, 3)
        Uf = np.fft.fft(u[win])[k]  # (F,)
        G[:, :, j] = Xf / Uf[:, None]
    return G, clips


def _describe(G: Array, f: Array) -> dict[str, Any]:
    gain = np.abs(G)
    diag = np.einsum("fjj->fj", gain)
    rel = 100.0 * gain / diag[:, None, :]
    return {"freq_hz": f.tolist(), "gain": gain.tolist(),
            "phase_deg": np.degrees(np.angle(G)).tolist(), "relative_pct": rel.tolist()}


def _offdiag(M: Array) -> Array:
    """The off-diagonal entries of (..., 3, 3) as (..., 6)."""
    mask = ~np.eye(3, dtype=bool)
    return M[..., mask]


def coupling_spectrum(plant: StepPlant, s: SpectrumSettings | None = None) -> dict[str, Any]:
    """The coupling spectrum of ``plant`` (module docstring).

    Parameters
    ----------
    plant : StepPlant
        The plant at its pose.
    s : SpectrumSettings, optional
        The measurement (default :class:`SpectrumSettings`).

    Returns
    -------
    dict
        JSON-ready: ``freq_hz`` (F,), ``gain``, ``phase_deg`` and ``relative_pct`` (F, 3, 3)
        (row i responding, column j excited), ``max_relative_pct`` (F,) the largest
        off-diagonal relative_pct per line, ``settings``, ``clip_count``.

    Raises
    ------
    InputError
        For bad settings.
    """
    s = s if s is not None else SpectrumSettings()
    k = spectrum_lines(s.n_period, s.T, s.f_lo_hz, s.lines_per_decade)
    G, clips = frequency_response(plant, k, s.n_period, s.settle, s.amplitude_mm)
    f = k / (s.n_period * s.T)
    out = _describe(G, f)
    out["max_relative_pct"] = np.max(_offdiag(np.asarray(out["relative_pct"])), axis=1).tolist()
    out["settings"] = s._asdict()
    out["clip_count"] = clips
    return out


def coupling_vs_amplitude(plant: StepPlant, s: SweepSettings | None = None) -> dict[str, Any]:
    """The coupling's amplitude sweep (module docstring).

    Parameters
    ----------
    plant : StepPlant
        The plant at its pose.
    s : SweepSettings, optional
        The sweep (default :class:`SweepSettings`).

    Returns
    -------
    dict
        ``amplitude_mm`` (A,), ``freq_hz`` (F,), per amplitude ``max_cross_pct_low_band`` and
        ``max_cross_pct`` (the largest off-diagonal relative_pct at f <= low_band_hz and over
        all lines) and ``deviation_from_reference_pct``; ``linear_within_pct`` the largest
        deviation; ``relative_pct`` (A, F, 3, 3); ``clip_count`` per amplitude.

    Raises
    ------
    InputError
        For a reference amplitude not in the sweep or bad settings.
    """
    s = s if s is not None else SweepSettings()
    if s.reference_mm not in s.amplitudes_mm:
        raise InputError(f"reference_mm: expected one of amplitudes_mm {list(s.amplitudes_mm)}, "
                         f"found {s.reference_mm!r}")
    k = spectrum_lines(s.n_period, s.T, s.f_lo_hz, s.lines_per_decade)
    f = k / (s.n_period * s.T)
    Gs, clips = [], []
    for a in s.amplitudes_mm:
        G, c = frequency_response(plant, k, s.n_period, s.settle, float(a))
        Gs.append(G)
        clips.append(c)
    Ga = np.stack(Gs)  # (A, F, 3, 3)
    gain = np.abs(Ga)
    rel = 100.0 * gain / np.einsum("afjj->afj", gain)[:, :, None, :]
    off = _offdiag(rel)  # (A, F, 6)
    low = f <= s.low_band_hz
    ref = Ga[s.amplitudes_mm.index(s.reference_mm)]
    scale = float(np.max(np.abs(np.einsum("fjj->fj", ref))))
    dev = 100.0 * np.max(np.abs(Ga - ref[None]), axis=(1, 2, 3)) / scale
    return {"amplitude_mm": list(s.amplitudes_mm), "freq_hz": f.tolist(),
            "max_cross_pct_low_band": (np.max(off[:, low], axis=(1, 2)) if low.any()
                                       else np.full(len(Gs), np.nan)).tolist(),
            "max_cross_pct": np.max(off, axis=(1, 2)).tolist(),
            "deviation_from_reference_pct": dev.tolist(),
            "linear_within_pct": float(np.max(dev)),
            "relative_pct": rel.tolist(), "clip_count": clips, "settings": s._asdict()}
