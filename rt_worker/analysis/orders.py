"""Order analysis of crank-angle-periodic signals (torque pulse checks, paper Fig. 4 style comparisons).

Orders are per crank revolution (order 2 = twice per revolution, the inline-4 firing order).  A 4-stroke
cycle spans 720 deg, so analysing whole 720-deg cycles makes the half orders (misfire, cylinder
imbalance) fall on exact FFT bins: the bin of order o over n_cycles cycles is k = 2*o*n_cycles.
Result per order: (amp, phase_deg) with signal = amp * cos(o*theta + phase), theta the absolute crank
angle (0 = TDC firing of cylinder 1); amp is the sinusoid's amplitude, not rms.  Order 0 gives
(|mean|, 0 or 180).
"""

from __future__ import annotations

import math

import numpy as np

FOUR_PI = 4.0 * math.pi


def _bins(orders, n_cycles: int) -> list[int]:
    ks = []
    for o in orders:
        k2 = 2.0 * o
        if o < 0 or abs(k2 - round(k2)) > 1e-9:
            raise ValueError(
                f"order {o}: only non-negative multiples of 0.5 are resolvable over 720-deg cycles"
            )
        ks.append(int(round(k2)) * n_cycles)
    return ks


def _pick(spec: np.ndarray, n: int, orders, ks, theta_start: float) -> dict[float, tuple[float, float]]:
    out = {}
    for o, k in zip(orders, ks, strict=True):
        if k > n // 2:
            raise ValueError(f"order {o} is above the Nyquist order of the resampled grid")
        c = spec[k] / n * (1.0 if k == 0 or 2 * k == n else 2.0)
        c *= np.exp(-1j * o * theta_start)  # FFT phase refers to the grid start; refer it to theta = 0
        out[float(o)] = (float(abs(c)), float(np.degrees(np.angle(c))))
    return out


def order_spectrum(theta_rad, torque, orders=(0.5, 1, 2, 4, 6), points_per_cycle: int | None = None):
    """Amplitude and phase of crank orders of a time-domain trace.

    theta_rad: unwrapped crank angle per sample (strictly increasing); the trace is resampled onto a
    uniform crank-angle grid over the largest whole number of 720-deg cycles starting at theta_rad[0]
    (speed may vary; uniform in angle, not time, is what makes the orders sharp).
    points_per_cycle: resampling density; default the trace's own mean density (at least 256).
    """
    th = np.asarray(theta_rad, dtype=float)
    y = np.asarray(torque, dtype=float)
    if th.shape != y.shape or th.ndim != 1:
        raise ValueError("theta_rad and torque must be 1-D arrays of the same length")
    if np.any(np.diff(th) <= 0):
        raise ValueError("theta_rad must be strictly increasing (unwrapped crank angle)")
    n_cycles = int(math.floor((th[-1] - th[0]) / FOUR_PI + 1e-9))
    if n_cycles < 1:
        raise ValueError("trace spans less than one 720-deg cycle")
    if points_per_cycle is None:
        dens = np.searchsorted(th, th[0] + n_cycles * FOUR_PI) / n_cycles
        points_per_cycle = max(256, int(round(dens)))
    n = n_cycles * points_per_cycle
    grid = th[0] + np.arange(n) * (n_cycles * FOUR_PI / n)  # endpoint excluded: periodic
    spec = np.fft.rfft(np.interp(grid, th, y))
    return _pick(spec, n, orders, _bins(orders, n_cycles), th[0])


def map_orders(table, orders=(0.5, 1, 2, 4, 6)) -> dict[float, tuple[float, float]]:
    """Orders of one 720-deg crank-angle map (sample k at theta = k*4*pi/len(table))."""
    t = np.asarray(table, dtype=float)
    if t.ndim != 1 or t.size < 4:
        raise ValueError("map must be a 1-D array of >= 4 points")
    return _pick(np.fft.rfft(t), t.size, orders, _bins(orders, 1), 0.0)
