"""Physics stand-in for a real engine on a torque sensor (DESIGN 3.2): the crank torque that the rig
stand-in (etp/rig.py) records, and the maps are identified from.  Never used inside the RT model.

Single-zone closed-cycle model per cylinder with a Wiebe burn and constant gamma.  With constant gamma the
pressure ODE dp/dth = [(g-1) Q xb' - g p V']/V is linear in (p_ivc, Q); its exact solution is
    p V^g = p_ivc V_ivc^g + (g-1) Q * integral(xb' V^(g-1) dth)
so one cumulative integral on a fine crank grid gives the whole cycle, and the torque is affine in Q.
That makes the full-load calibration a linear solve and cycle-to-cycle variation a cheap rescale.

Local cylinder angle psi (deg): 0 = its firing TDC, -180..0 compression, 0..180 expansion, 180..360
exhaust, -360..-180 intake.  Crank angle theta = psi + phase of that cylinder (firing order).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from rt_worker.model.torque_pulse import FOUR_PI, cylinder_phase_offsets_rad, slider_crank


@dataclass(frozen=True)
class StandinParams:
    bore_m: float = 0.088
    stroke_m: float = 0.098
    conrod_m: float = 0.150
    compression_ratio: float = 10.0
    m_rec_kg: float = 0.60  # piston + pin + rings + small-end share of the con-rod
    n_cyl: int = 4
    firing_order: tuple[int, ...] = (1, 3, 4, 2)
    gamma: float = 1.30  # one gamma for compression and expansion keeps the ODE linear
    p_amb_pa: float = 1.0e5
    p_crankcase_pa: float = 1.0e5
    p_int_closed_pa: float = 0.25e5  # manifold pressure at closed throttle (idle-bypass air only)
    ivc_deg: float = -140.0  # 40 deg after BDC
    evo_deg: float = 130.0  # 50 deg before BDC
    blowdown_deg: float = 70.0  # cylinder pressure falls to exhaust back pressure over this span
    overlap_deg: float = 40.0  # exhaust -> intake pressure hand-over around gas-exchange TDC
    wiebe_a: float = 5.0
    wiebe_m: float = 2.0
    grid_step_deg: float = 0.1
    # engine's full-load curve: the fuel heat at full pedal is calibrated so mean gas torque follows it
    full_load_rpm: tuple[float, ...] = (1000, 2000, 3000, 4000, 4900, 5500, 6000, 6500)
    full_load_nm: tuple[float, ...] = (170, 210, 220, 228, 233, 225, 215, 200)
    t_ivc_k: float = 330.0  # only for the fuel-energy plausibility figure in the provenance
    afr: float = 14.7
    lhv_j_kg: float = 43.0e6

    @property
    def piston_area_m2(self) -> float:
        return math.pi / 4.0 * self.bore_m**2

    @property
    def v_clearance_m3(self) -> float:
        return self.piston_area_m2 * self.stroke_m / (self.compression_ratio - 1.0)


DEFAULT_PARAMS = StandinParams()
N_SPEED_REF = 6500.0


def _psi_grid(p: StandinParams) -> np.ndarray:
    n = int(round(720.0 / p.grid_step_deg))
    return -360.0 + np.arange(n) * (720.0 / n)


def operating_conditions(p: StandinParams, speed_rpm: float, pedal: float) -> dict:
    """Intake/exhaust pressure and burn timing; pedal sets throttle and, linearly, the fuel heat.

    Closed pedal is overrun fuel cut-off (Q = 0, motored, pumping loss only).  Part load burns slower and
    is advanced; full load at low speed is knock-retarded; the burn takes more crank degrees at speed.
    """
    pedal = float(np.clip(pedal, 0.0, 1.0))
    ns = speed_rpm / N_SPEED_REF
    p_int_full = p.p_amb_pa * (1.0 - 0.04 * ns**2)  # intake losses grow with flow
    return {
        "p_int": p.p_int_closed_pa + (p_int_full - p.p_int_closed_pa) * pedal,
        "p_exh": p.p_amb_pa * (1.03 + 0.20 * ns**2 * (0.3 + 0.7 * pedal)),
        "theta0_deg": -(12.0 + 6.0 * ns + 12.0 * (1.0 - pedal)),
        "dtheta_deg": 45.0 + 15.0 * ns + 10.0 * (1.0 - pedal),
        "pedal": pedal,
    }


def _cylinder_parts(p: StandinParams, oc: dict):
    """Single-cylinder torque on the psi grid as tau = tau0 + Q * tauq [N m], plus (p0, pq) pressures."""
    psi = _psi_grid(p)
    rad = np.radians(psi)
    x, dx, _ = slider_crank(rad, p.stroke_m, p.conrod_m)
    area = p.piston_area_m2
    vol = p.v_clearance_m3 + area * x
    g = p.gamma
    closed = (psi >= p.ivc_deg) & (psi <= p.evo_deg + p.blowdown_deg)
    i_ivc = int(np.argmax(closed))
    v_ivc = vol[i_ivc]
    # Wiebe burn rate per rad
    dth = math.radians(oc["dtheta_deg"])
    u = np.clip((rad - math.radians(oc["theta0_deg"])) / dth, 0.0, None)
    m1 = p.wiebe_m + 1.0
    dxb = p.wiebe_a * m1 / dth * u**p.wiebe_m * np.exp(-p.wiebe_a * u**m1)
    f = dxb * vol ** (g - 1.0)
    step = math.radians(720.0 / psi.size)
    integral = np.concatenate(([0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * step)))
    integral -= integral[i_ivc]
    pc_motored = oc["p_int"] * (v_ivc / vol) ** g
    pc_unit_q = (g - 1.0) * integral / vol**g
    # blend weights: closed cycle -> blowdown -> exhaust -> overlap -> intake (all linear in pressures)
    w = np.where(closed, 1.0, 0.0)
    bd = (psi > p.evo_deg) & closed
    w[bd] = 0.5 * (1.0 + np.cos(math.pi * (psi[bd] - p.evo_deg) / p.blowdown_deg))
    s_ov = np.clip((psi + 360.0) / p.overlap_deg, 0.0, 1.0)  # 0 at gas-exchange TDC, 1 after overlap
    p_open = np.where(psi > 0.0, oc["p_exh"], oc["p_exh"] + (oc["p_int"] - oc["p_exh"]) * s_ov)
    p0 = w * pc_motored + (1.0 - w) * p_open
    pq = w * pc_unit_q
    lever = area * dx  # dV/dtheta: force times dx/dtheta is the crank torque
    return (p0 - p.p_crankcase_pa) * lever, pq * lever, p0, pq, lever


@functools.lru_cache(maxsize=512)
def _q_full(p: StandinParams, speed_rpm: float) -> float:
    """Fuel heat per cylinder and cycle [J] at full pedal so mean gas torque meets the full-load curve."""
    target = float(np.interp(speed_rpm, p.full_load_rpm, p.full_load_nm))
    tau0, tauq, *_ = _cylinder_parts(p, operating_conditions(p, speed_rpm, 1.0))
    return (target / p.n_cyl - tau0.mean()) / tauq.mean()


@functools.lru_cache(maxsize=512)
def cylinder_cycle(p: StandinParams, speed_rpm: float, pedal: float):
    """(psi_deg, tau0, tauq, pq, lever, Q): one cylinder's torque over its cycle is tau0 + Q*tauq,
    tauq = pq*lever (pressure per J of heat times dV/dtheta), Q in J."""
    oc = operating_conditions(p, speed_rpm, pedal)
    tau0, tauq, _, pq, lever = _cylinder_parts(p, oc)
    for a in (tau0, tauq, pq, lever):
        a.setflags(write=False)  # cached: callers must not modify
    return _psi_grid(p), tau0, tauq, pq, lever, _q_full(p, speed_rpm) * oc["pedal"]


def cylinder_pressure(speed_rpm: float, pedal: float, fired: bool = True, p: StandinParams = DEFAULT_PARAMS):
    """(psi_deg, p_pa) of one cylinder over its cycle; for checks and plots."""
    oc = operating_conditions(p, speed_rpm, pedal)
    _, _, p0, pq, _ = _cylinder_parts(p, oc)
    return _psi_grid(p), p0 + (_q_full(p, speed_rpm) * oc["pedal"] if fired else 0.0) * pq


def _periodic_interp(psi_deg, table, psi0: float, period: float = 720.0):
    """Interpolate a table sampled at psi0 + k*step (covering one period) at any psi."""
    n = table.size
    pos = np.mod(psi_deg - psi0, period) * (n / period)
    i = np.minimum(pos.astype(np.int64), n - 1)
    frac = pos - i
    j = np.where(i + 1 >= n, 0, i + 1)
    return table[i] + frac * (table[j] - table[i])


def crank_torque(
    theta_rad,
    speed_rpm: float,
    pedal: float,
    misfire_cyl: int | None = None,
    *,
    include_inertia: bool = True,
    cov_q: float = 0.0,
    sigma_phase_deg: float = 0.0,
    noise_nm: float = 0.0,
    seed: int = 0,
    params: StandinParams = DEFAULT_PARAMS,
) -> np.ndarray:
    """Crank torque [N m] at crank angles theta (rad, 0 = TDC firing of cylinder 1) at a steady point.

    cov_q: relative std of each cylinder-cycle's heat release; sigma_phase_deg: std of its combustion
    phasing; both drawn per (absolute cycle number, cylinder) from the seed, so a long trace computed in
    chunks gets the same variation.  noise_nm: white sensor noise (one stream from the seed per call).
    """
    th = np.asarray(theta_rad, dtype=float)
    psi0_grid, tau0, tauq, pq, lever, q = cylinder_cycle(params, float(speed_rpm), float(pedal))
    psi0 = psi0_grid[0]
    offsets = cylinder_phase_offsets_rad(params.n_cyl, params.firing_order)
    out = np.zeros_like(th)
    vary = (cov_q > 0 or sigma_phase_deg > 0) and th.size > 0
    if vary:
        # cycle number of cylinder j at theta: combustion of cycle c is centred on its firing TDC
        c_lo = int(math.floor((th.min() - FOUR_PI) / FOUR_PI)) - 1
        c_hi = int(math.floor((th.max() + FOUR_PI) / FOUR_PI)) + 1
        eps = np.array(
            [
                np.random.default_rng([seed, c + (1 << 40)]).standard_normal((2, params.n_cyl))
                for c in range(c_lo, c_hi + 1)
            ]
        )  # (n_cycles, 2, n_cyl)
    for j, ph in enumerate(offsets):
        psi = np.degrees(th - ph)
        base = _periodic_interp(psi, tau0, psi0)
        qj = 0.0 if misfire_cyl == j + 1 else q
        if qj == 0.0:
            out += base
            continue
        if vary:
            cyc = np.floor((psi + 360.0) / 720.0).astype(np.int64) - c_lo
            q_eff = qj * (1.0 + cov_q * eps[cyc, 0, j])
            shift = sigma_phase_deg * eps[cyc, 1, j]
            # phasing jitter moves the heat-release pressure rise, not the kinematics
            p_shift = _periodic_interp(psi - shift, pq, psi0)
            out += base + q_eff * p_shift * _periodic_interp(psi, lever, psi0)
        else:
            out += base + qj * _periodic_interp(psi, tauq, psi0)
    if include_inertia:
        omega = speed_rpm * math.pi / 30.0
        for ph in offsets:
            _, dx, d2x = slider_crank(th - ph, params.stroke_m, params.conrod_m)
            out -= params.m_rec_kg * omega**2 * d2x * dx
    if noise_nm > 0:
        out += noise_nm * np.random.default_rng([seed, 7]).standard_normal(th.shape)
    return out


def crank_angle_trace(speed_rpm: float, duration_s: float, rate_hz: float = 100e3, theta0_rad: float = 0.0):
    """(t_s, theta_rad) at constant speed, as a 100 kHz torque-sensor recording would see it."""
    t = np.arange(int(round(duration_s * rate_hz))) / rate_hz
    return t, theta0_rad + speed_rpm * math.pi / 30.0 * t


def mean_gas_torque(speed_rpm: float, pedal: float, misfire_cyl=None, p: StandinParams = DEFAULT_PARAMS):
    theta = np.arange(7200) * (FOUR_PI / 7200)
    return float(crank_torque(theta, speed_rpm, pedal, misfire_cyl, include_inertia=False, params=p).mean())


def heat_release_over_fuel_energy(speed_rpm: float, p: StandinParams = DEFAULT_PARAMS) -> float:
    """Calibrated full-pedal heat release over the fuel energy of the trapped stoichiometric charge: a
    plausibility figure for the calibration (a real SI engine releases ~0.8-0.95 of it as heat)."""
    v_ivc = p.v_clearance_m3 + p.piston_area_m2 * slider_crank(math.radians(p.ivc_deg), p.stroke_m, p.conrod_m)[0]
    m_air = operating_conditions(p, speed_rpm, 1.0)["p_int"] * v_ivc / (287.0 * p.t_ivc_k)
    return _q_full(p, float(speed_rpm)) / (m_air / p.afr * p.lhv_j_kg)
