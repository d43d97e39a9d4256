"""Damping ratio and natural frequency of the dominant mode in a signal segment (issue 13: the ~4.5 Hz
driveline shuffle mode, from half-shaft torque or engine speed after a step).

Two estimates of one mode y(t) = A exp(-zeta w_n t) cos(w_d t + phi) + baseline, w_d = w_n sqrt(1 - zeta^2):
- least squares (the reported zeta): a damped sinusoid plus a quadratic baseline (settled value and a slow
  drift) fitted to the raw segment; the two nonlinear parameters (decay rate, w_d) are searched, the
  linear ones (A cos phi, A sin phi, baseline) solved exactly for each (variable projection), so the fit
  has no amplitude/phase starting guess to get wrong. A fit of the raw signal rather than of a filtered
  one keeps a zero-phase filter's own ringing and its edge transients out of the decay rate.
- log decrement over successive peaks of the band-passed segment (zeta_logdec): independent of the
  model's shape, a cross-check; it needs a few cycles above the noise.
Both accept negative damping (a growing oscillation, e.g. a limit cycle starting).
The band-pass (2-8 Hz by default) also gives the starting frequency: the spectral peak inside the band,
so a firing-order pulse (tens of Hz) or the drift cannot be taken for the mode.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy import optimize, signal


class ModeFit(NamedTuple):
    zeta: float          # damping ratio (least squares); < 0: growing
    f_hz: float          # undamped natural frequency w_n / 2 pi
    amplitude: float     # of the mode at the segment's first sample (signal units)
    r2: float            # fit quality: 1 - residual variance / variance of the detrended segment
    zeta_logdec: float   # log decrement of the band-passed peaks (nan if under 3 peaks)


def _uniform(t, y):
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.ndim != 1 or t.shape != y.shape or t.size < 16:
        raise ValueError("t and y must be 1-D arrays of the same length (at least 16 samples)")
    dt = np.diff(t)
    if np.any(dt <= 0) or np.ptp(dt) > 1e-6 * dt.mean():
        raise ValueError("t must be uniformly sampled and increasing")
    return t - t[0], y, float(dt.mean())


def bandpass(y, dt: float, band_hz=(2.0, 8.0), order: int = 2) -> np.ndarray:
    """Zero-phase Butterworth band-pass (the mean and the drift go with it)."""
    sos = signal.butter(order, band_hz, btype="bandpass", fs=1.0 / dt, output="sos")
    return signal.sosfiltfilt(sos, y - np.mean(y))


def _design(t, sigma, wd, scale):
    tn = t / scale  # baseline in normalised time keeps the least-squares matrix well conditioned
    e = np.exp(-sigma * t)
    return np.column_stack([e * np.cos(wd * t), e * np.sin(wd * t), np.ones_like(t), tn, tn * tn])


def _solve(t, y, sigma, wd, scale):
    m = _design(t, sigma, wd, scale)
    coef, *_ = np.linalg.lstsq(m, y, rcond=None)
    return coef, y - m @ coef


def log_decrement(y_band, dt: float, edge_s: float = 0.25, floor: float = 0.1) -> float:
    """zeta from the slope of ln|extremum| over successive half cycles of a band-passed signal. Extrema
    within edge_s of either end are dropped (the zero-phase filter's edge transients bias them), and the
    run stops at the first extremum under `floor` x the largest (below that, noise sets the peaks)."""
    i = signal.argrelextrema(np.abs(y_band), np.greater)[0]
    edge = int(round(edge_s / dt))
    i = i[(i >= edge) & (i < y_band.size - edge)]
    if i.size:
        a = np.abs(y_band[i])
        low = np.nonzero(a < floor * a.max())[0]
        i = i[: low[0]] if low.size else i
    if i.size < 3:
        return math.nan
    n = np.arange(i.size)  # half cycles
    slope = np.polyfit(n, np.log(np.abs(y_band[i])), 1)[0]
    delta = -2.0 * slope   # per full cycle
    return float(delta / math.sqrt(4.0 * math.pi ** 2 + delta ** 2))


def fit_mode(t, y, band_hz=(2.0, 8.0)) -> ModeFit:
    """Fit the dominant mode in band_hz of the segment (t, y); t uniform, the segment starting after the
    excitation (e.g. 0.1 s after a step) and spanning a few cycles."""
    t, y, dt = _uniform(t, y)
    scale = max(t[-1], dt)
    yb = bandpass(y, dt, band_hz)
    f = np.fft.rfftfreq(8 * t.size, dt)   # zero-padded: a finer starting frequency
    spec = np.abs(np.fft.rfft(yb * np.hanning(t.size), 8 * t.size))
    inband = (f >= band_hz[0]) & (f <= band_hz[1])
    wd0 = 2.0 * math.pi * f[inband][np.argmax(spec[inband])]
    zl = log_decrement(yb, dt)

    def resid(p):
        return _solve(t, y, p[0], p[1], scale)[1]

    best = None
    # a few decay-rate starts (the cost has local minima between very light and heavy damping)
    for z0 in (0.0, 0.02, 0.1, 0.3) + ((zl,) if math.isfinite(zl) else ()):
        s0 = z0 * wd0
        r = optimize.least_squares(resid, [s0, wd0], x_scale=[max(wd0 * 0.05, 1.0 / scale), wd0 * 0.05],
                                   bounds=([-5.0 * wd0, 2.0 * math.pi * band_hz[0] * 0.5],
                                           [5.0 * wd0, 2.0 * math.pi * band_hz[1] * 1.5]))
        if best is None or r.cost < best.cost:
            best = r
    sigma, wd = best.x
    coef, res = _solve(t, y, sigma, wd, scale)
    wn = math.hypot(sigma, wd)
    base = _design(t, 0.0, 0.0, scale)[:, 2:] @ coef[2:]
    var = np.var(y - base)
    return ModeFit(zeta=float(sigma / wn), f_hz=float(wn / (2.0 * math.pi)), amplitude=float(math.hypot(*coef[:2])),
                   r2=float(1.0 - np.var(res) / var) if var > 0 else 0.0, zeta_logdec=zl)
