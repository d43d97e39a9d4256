"""Grey-box identification of the engine torque pulse maps from crank-resolved torque (paper section C).

Per recording: resample onto a uniform crank-angle grid, average over the whole cycles, undo the
torque sensor's low-pass where its bandwidth is known, take the mean torque off, take the inertia pulse
of the engine geometry off (g_in * omega^2); what is left is the zero-mean combustion pulse.

Across the grid: the pulses of the fit points are stacked and an SVD gives the few basis maps g_c,j
that represent every pulse (a single shape cannot follow the burn phasing moving with speed and load);
the least-squares coefficients at each grid node are the modulation factors k_c,j(speed, pedal), which
the RT model interpolates bilinearly exactly as here (torque_pulse.kc_lookup). Misfire recordings give
one set of basis maps per cylinder with that cylinder's combustion removed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal

from rt_worker.etp.measurement import Measurement
from rt_worker.model.torque_pulse import FOUR_PI, N_KC_MAX, EtpMaps, cylinder_phase_offsets_rad, kc_lookup

N_POINTS = 720                 # map resolution: 1 crank degree
FIT_RESIDUAL_TARGET = 0.02     # basis size: the fewest maps that leave <= 2 % rms of every fit pulse
SENSOR_MIN_GAIN = 0.5          # above this attenuation the sensor is not inverted (it would amplify noise)
SPEED_DECIMALS, PEDAL_DECIMALS = 0, 3   # grid nodes are compared at this rounding


class IdentificationError(ValueError):
    pass


@dataclass
class PointPulse:
    """One recording reduced to one averaged 720-deg cycle (sample k at theta = k * 4 pi / N_POINTS)."""
    source: str
    speed_rpm: float
    pedal: float
    role: str
    misfire_cylinder: int
    n_cycles: int
    measured: np.ndarray        # averaged torque as the sensor saw it [N m]
    mean_nm: float
    inertia: np.ndarray         # g_in * omega^2 [N m]
    combustion: np.ndarray      # zero-mean, sensor low-pass undone [N m]
    cycle_spread_nm: float      # rms deviation of single cycles from the average (CCV + noise)
    sensor_gain: np.ndarray     # complex H at each rfft harmonic of the cycle (1 without a sensor model)


def sensor_response(m: Measurement, n_harmonics: int) -> np.ndarray:
    """Complex response of the torque sensor at the harmonics of the 720-deg cycle (harmonic k = order k/2)."""
    if m.torque_sensor_bandwidth_hz is None:
        return np.ones(n_harmonics, dtype=complex)
    f = np.arange(n_harmonics) * m.mean_speed_rpm / 120.0
    b, a = signal.butter(2, m.torque_sensor_bandwidth_hz, fs=m.sample_rate_hz)
    return signal.freqz(b, a, worN=f, fs=m.sample_rate_hz)[1]


def reduce_point(m: Measurement, g_in: np.ndarray) -> PointPulse:
    step = FOUR_PI / N_POINTS
    k0 = math.ceil(m.theta_rad[0] / step)
    n_cyc = int((m.theta_rad[-1] / step - k0) // N_POINTS)
    if n_cyc < 2:
        raise IdentificationError(f"{m.source}: fewer than two whole cycles after alignment")
    grid = (k0 + np.arange(n_cyc * N_POINTS)) * step
    cycles = np.interp(grid, m.theta_rad, m.torque_nm).reshape(n_cyc, N_POINTS)
    # align: grid sample i sits at map index (k0 + i) mod N_POINTS
    cycles = np.roll(cycles, k0 % N_POINTS, axis=1)
    avg = cycles.mean(axis=0)
    spread = float(np.sqrt(np.mean((cycles - avg) ** 2)))
    h = sensor_response(m, N_POINTS // 2 + 1)
    spec = np.fft.rfft(avg)
    invert = np.abs(h) >= SENSOR_MIN_GAIN
    spec[invert] /= h[invert]
    true = np.fft.irfft(spec, N_POINTS)
    omega = m.mean_speed_rpm * math.pi / 30.0
    inertia = g_in * omega**2
    mean = float(avg.mean())
    comb = true - mean - inertia
    return PointPulse(m.source, m.mean_speed_rpm, m.pedal, m.role, m.misfire_cylinder, n_cyc, avg, mean,
                      inertia, comb - comb.mean(), spread, h)


def _nodes(values, decimals) -> np.ndarray:
    return np.unique(np.round(np.asarray(values, dtype=float), decimals))


def fit_basis(pulses: np.ndarray, n_basis: int | None = None):
    """(basis (K, N), coefficients (P, K), singular values, relative residual per pulse) for K chosen as the
    fewest maps meeting FIT_RESIDUAL_TARGET (at most N_KC_MAX), or as given."""
    _, sv, vt = np.linalg.svd(pulses, full_matrices=False)
    rms = np.maximum(np.sqrt(np.mean(pulses**2, axis=1)), 1e-9)
    for k in range(1, N_KC_MAX + 1) if n_basis is None else (n_basis,):
        b = vt[:k]
        resid = np.sqrt(np.mean((pulses - pulses @ b.T @ b) ** 2, axis=1)) / rms
        if n_basis is not None or resid.max() <= FIT_RESIDUAL_TARGET:
            break
    # scale each map to max |g| = 1 with its largest excursion positive, so k_c,j are in N m
    peak = b[np.arange(b.shape[0]), np.argmax(np.abs(b), axis=1)]
    basis = b / peak[:, None]
    coef = pulses @ np.linalg.pinv(basis)
    return basis, coef, sv, resid


def factors_at(maps: EtpMaps, speed_rpm: float, pedal: float) -> np.ndarray:
    return np.array([kc_lookup(speed_rpm, pedal, maps.kc_speed_rpm, maps.kc_pedal, t) for t in maps.kc_table])


def _misfire_maps(basis, kc_grid_maps, mis_points, n_cyl, phases):
    """Per cylinder c: basis maps G_c with sum_j k_c,j G_c,j = the pulse with c misfiring, least squares
    over that cylinder's recordings as a correction of the normal basis (minimum norm where the
    recordings do not pin every map). A cylinder without recordings is the nearest recorded cylinder's
    removed combustion rotated to its own firing angle (noted in the provenance)."""
    removed = {}
    notes = {}
    for c in range(1, n_cyl + 1):
        pts = [p for p in mis_points if p.misfire_cylinder == c]
        if not pts:
            continue
        a = np.array([factors_at(kc_grid_maps, p.speed_rpm, p.pedal) for p in pts])
        y = np.array([p.combustion for p in pts]) - a @ basis
        delta = np.linalg.lstsq(a, y, rcond=None)[0]
        removed[c] = -delta
        notes[str(c)] = f"from {len(pts)} recording(s)"
    if not removed:
        raise IdentificationError("no misfire recordings (misfire_cylinder > 0): the misfire maps need at "
                                  "least one recording of one cylinder misfiring")
    out = np.empty((n_cyl, *basis.shape))
    recorded = sorted(removed)
    for c in range(1, n_cyl + 1):
        if c not in removed:
            src = min(recorded, key=lambda r: abs(r - c))
            shift = int(round((phases[c - 1] - phases[src - 1]) / FOUR_PI * N_POINTS))
            removed[c] = np.roll(removed[src], shift, axis=1)
            notes[str(c)] = f"rotated from cylinder {src} (no recordings)"
        out[c - 1] = basis - removed[c]
    return out - out.mean(axis=2, keepdims=True), notes


def fit_maps(points: list[PointPulse], n_cyl: int = 4, firing_order=(1, 3, 4, 2), n_basis: int | None = None):
    """EtpMaps and a fit summary from the reduced recordings (fit role only)."""
    fit = [p for p in points if p.role == "fit" and p.misfire_cylinder == 0]
    if not fit:
        raise IdentificationError("no fit recordings without misfire (role fit, misfire_cylinder 0): the maps "
                                  "need a speed x pedal grid of at least 2 x 2")
    speeds = _nodes([p.speed_rpm for p in fit], SPEED_DECIMALS)
    pedals = _nodes([p.pedal for p in fit], PEDAL_DECIMALS)
    index = {}
    for i, p in enumerate(fit):
        key = (round(p.speed_rpm, SPEED_DECIMALS), round(p.pedal, PEDAL_DECIMALS))
        if key in index:
            raise IdentificationError(f"two fit recordings at {key[0]:g} rpm, pedal {key[1]:g}: "
                                      f"{fit[index[key]].source} and {p.source}")
        index[key] = i
    missing = [f"{n:g} rpm/pedal {q:g}" for n in speeds for q in pedals if (n, q) not in index]
    if missing or speeds.size < 2 or pedals.size < 2:
        raise IdentificationError(f"the fit recordings do not fill a speed x pedal grid ({speeds.size} speeds x "
                                  f"{pedals.size} pedals, at least 2 x 2); missing: {', '.join(missing[:8]) or '-'}"
                                  + (" ..." if len(missing) > 8 else ""))
    pulses = np.array([p.combustion for p in fit])
    basis, coef, sv, resid = fit_basis(pulses, n_basis)
    table = np.empty((basis.shape[0], speeds.size, pedals.size))
    for (n, q), i in index.items():
        table[:, np.searchsorted(speeds, n), np.searchsorted(pedals, q)] = coef[i]
    phases = cylinder_phase_offsets_rad(n_cyl, tuple(firing_order))
    normal = EtpMaps(basis, np.repeat(basis[None], n_cyl, axis=0), speeds, pedals, table, {})
    mis, notes = _misfire_maps(basis, normal, [p for p in points if p.misfire_cylinder > 0 and p.role == "fit"],
                               n_cyl, phases)
    summary = {
        "n_basis": int(basis.shape[0]),
        "singular_values_relative": [round(float(v / sv[0]), 6) for v in sv[:8]],
        "fit_residual_relative_rms": {"max": round(float(resid.max()), 5), "mean": round(float(resid.mean()), 5)},
        "misfire_maps": notes,
    }
    return normal._replace(g_c_misfire=mis), summary
