"""Linear model of the driveline chain on the road (issue 13, observation 2): the reference for the shuffle
mode's damping ratio that the simulated road runs are checked against. Every number comes from the parameter
set (paramset.ParameterSet), none is copied.

Chain, lock-up closed, one forward gear engaged (overall ratio n = gear ratio x final drive), linearised about
a steady drive at speed v0 with the pedal held:

  input side   J1 w_c' = n T_e - c1 w_c - T_L - T_R, at the carrier: J1 = n^2 (J_e + J_pump + J_turbine)
               + J_carrier + 2 J_side (eq. 2 makes the input dyno's rotor an engine of inertia J_e),
               c1 = n^2 (C_e + c_turbine) + c_carrier (engine friction, turbine and carrier drag)
  engine       T_e'' = w_n^2 (s_e n w_c - T_e) - 2 zeta_e w_n T_e': the torque lag on the map's slope
               s_e = dT_map/dw at the pedal held (a rising full-load curve feeds speed back: anti-damping)
  differential J_D w_d' = T_R - T_L, J_D = 2 J_side; side gears turn at w_c +- w_d (open differential)
  half-shafts  T_L = k_L phi_L + c_L phi_L', phi_L' = w_c + w_d - w_L (and R with w_c - w_d)
  wheels       J_w w_L' = T_L - r F_L
  tires        elastic band: u' = r w - v - (|v0|/sigma) u, F = k_b u + c_b u' with k_b = C_x / sigma,
               C_x = F_z dmu/ds(0) (the tire's initial slope x static front wheel load), c_b = F_z d (tread
               damping). In steady rolling it is a spring k_b in series with the slip damper C_x / |v0|
               (Maxwell), plus c_b across the spring: the slip damping that takes the shuffle mode's energy.
  body         M v' = F_L + F_R - c_v v, M = m + J_rear / r^2 (the undriven rear axle rolls with the body),
               c_v = B + 2 C v0 (slope of the coastdown road load)

Neglected: the output dynos follow the model's wheel speed ideally here (their speed loop, the one-tick age of
the half-shaft torque they feed the model and the setpoint ramp add phase the simulated bench has); the
small steady slip in the band's relaxation rate; the load transfer's effect on F_z.
The shuffle mode is the least damped eigenvalue pair between 2 and 8 Hz.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from rt_worker.model import engine, tire
from rt_worker.model.vehicle import G

BAND_HZ = (2.0, 8.0)
# state order
W_C, W_D, PHI_L, PHI_R, W_L, W_R, U_L, U_R, V, T_E, T_E_DOT = range(11)


class Mode(NamedTuple):
    zeta: float
    f_hz: float      # undamped natural frequency |lambda| / 2 pi


def system_matrix(params, gear: int, v0_mps: float, pedal: float, mu_peak: float = 1.0) -> np.ndarray:
    """x' = A x for the chain's small deviations about the steady drive (state order W_C ... T_E_DOT)."""
    ep, mp, bp = params.model.engine, params.model, params.bench
    gp, od, vp, tp = bp.gearbox, bp.output_dyno, mp.vehicle, mp.tire
    n = gp.gear_ratios[gear - 1] * gp.final_drive
    r = vp.wheel_radius_m
    j1 = (n * n * (ep.inertia_kg_m2 + bp.converter.pump_inertia_kg_m2 + gp.turbine_inertia_kg_m2)
          + gp.carrier_inertia_kg_m2 + 2.0 * gp.side_gear_inertia_kg_m2)
    c1 = n * n * (ep.friction_nm_s_rad + gp.turbine_drag_nm_s_rad) + gp.carrier_drag_nm_s_rad
    j_d = 2.0 * gp.side_gear_inertia_kg_m2
    w_e0 = n * v0_mps / r
    dw = 1e-3 * w_e0
    s_e = (engine.map_torque(ep, w_e0 + dw, pedal) - engine.map_torque(ep, w_e0 - dw, pedal)) / (2.0 * dw)
    wn_e = 2.0 * math.pi * ep.lag_natural_freq_hz
    f_z = 0.5 * vp.front_static_share * vp.mass_kg * G
    c_x = f_z * tire.initial_slope(tp, mp.tire_peaks, mu_peak)
    k_b = c_x / tp.relaxation_length_m
    c_b = f_z * tp.damping_s_per_m
    relax = abs(v0_mps) / tp.relaxation_length_m
    m_body = vp.mass_kg + vp.rear_axle_inertia_kg_m2 / r ** 2
    c_v = vp.coastdown_b_n_per_mps + 2.0 * vp.coastdown_c_n_per_mps2 * abs(v0_mps)

    a = np.zeros((11, 11))
    # twist rates and band rates as rows over the state
    phi_dot = {PHI_L: _row({W_C: 1.0, W_D: 1.0, W_L: -1.0}), PHI_R: _row({W_C: 1.0, W_D: -1.0, W_R: -1.0})}
    u_dot = {U_L: _row({W_L: r, V: -1.0, U_L: -relax}), U_R: _row({W_R: r, V: -1.0, U_R: -relax})}
    shaft = {s: _row({s: k}) + c * phi_dot[s] for s, k, c in (
        (PHI_L, od.halfshaft_stiffness_left_nm_rad, od.halfshaft_damping_left_nm_s_rad),
        (PHI_R, od.halfshaft_stiffness_right_nm_rad, od.halfshaft_damping_right_nm_s_rad))}
    force = {u: _row({u: k_b}) + c_b * u_dot[u] for u in (U_L, U_R)}
    a[W_C] = (_row({T_E: n, W_C: -c1}) - shaft[PHI_L] - shaft[PHI_R]) / j1
    a[W_D] = (shaft[PHI_R] - shaft[PHI_L]) / j_d
    a[PHI_L], a[PHI_R] = phi_dot[PHI_L], phi_dot[PHI_R]
    a[W_L] = (shaft[PHI_L] - r * force[U_L]) / vp.front_wheel_inertia_kg_m2
    a[W_R] = (shaft[PHI_R] - r * force[U_R]) / vp.front_wheel_inertia_kg_m2
    a[U_L], a[U_R] = u_dot[U_L], u_dot[U_R]
    a[V] = (force[U_L] + force[U_R] - _row({V: c_v})) / m_body
    a[T_E, T_E_DOT] = 1.0
    a[T_E_DOT] = wn_e ** 2 * _row({W_C: s_e * n, T_E: -1.0}) - 2.0 * ep.lag_damping * wn_e * _row({T_E_DOT: 1.0})
    return a


def _row(entries: dict) -> np.ndarray:
    row = np.zeros(11)
    for k, val in entries.items():
        row[k] += val
    return row


def shuffle_mode(params, gear: int, v0_mps: float, pedal: float, mu_peak: float = 1.0) -> Mode:
    """Damping ratio and natural frequency of the shuffle mode at this operating point."""
    lam = np.linalg.eigvals(system_matrix(params, gear, v0_mps, pedal, mu_peak))
    lam = lam[(lam.imag > 0) & (np.abs(lam) > 2 * math.pi * BAND_HZ[0]) & (np.abs(lam) < 2 * math.pi * BAND_HZ[1])]
    if lam.size == 0:
        raise ValueError("no oscillating mode between 2 and 8 Hz")
    zeta = -lam.real / np.abs(lam)
    k = int(np.argmin(zeta))
    return Mode(float(zeta[k]), float(abs(lam[k]) / (2 * math.pi)))
