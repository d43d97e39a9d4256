"""Clutch-to-clutch 6-speed automatic with reverse, open differential (DESIGN 4).

The driveline has four rotational degrees of freedom:
    q = [w_in (dyno rotor + converter pump), w_t (turbine + gear input), w_c (differential carrier,
         with the gear output reflected), w_d (half the side-gear speed difference)]
so the side gears turn at w_c + w_d (left) and w_c - w_d (right).

Every friction element (lock-up clutch, park pawl, one equivalent wet clutch per ratio path) is a
kinematic row `a` over q: its slip is a.q and it acts with -T a. Wet clutches carry
T = cap * mu(s)/mu_ref * tanh(s/eps): mu rises with slip speed (stable, no stick-slip limit cycle), and
the tanh regularisation makes a fully applied clutch a very stiff damper. That stiffness is treated
implicitly (linearised backward Euler over all elements together, a 4x4 solve), so a locked clutch
costs no mode logic, flare and tie-up come out of the same equations, and the step stays stable at
the drive's sub-step.
"""

import numpy as np

from rt_worker.jit import helper
from rt_worker.params import Param, ParamError, ParamSpec

N_DOF = 4
Q_IN, Q_T, Q_C, Q_D = 0, 1, 2, 3
# elements
E_LOCKUP = 0
E_PARK = 1
E_REVERSE = 2
E_GEAR1 = 3          # gear g uses element E_GEAR1 + g - 1
N_ELEMENTS = 9

SPEC = ParamSpec("gearbox", [
    Param("gear_ratios", "-", 0.3, 8.0, "forward ratios 1..6 (GM 6T40)", 6),
    Param("reverse_ratio", "-", 0.5, 8.0, "reverse ratio magnitude"),
    Param("final_drive", "-", 1.5, 8.0, "final drive ratio"),
    Param("clutch_capacity_nm", "N m", 10.0, 5000.0, "per ratio path at full pressure, input side: "
          "reverse then gears 1..6", 7),
    Param("lockup_capacity_nm", "N m", 10.0, 3000.0, "lock-up clutch at full pressure"),
    Param("park_capacity_nm", "N m", 10.0, 50000.0, "park pawl, at the carrier"),
    Param("mu_static", "-", 0.05, 0.3, "wet-clutch friction at zero slip"),
    Param("mu_sliding", "-", 0.05, 0.3, "wet-clutch friction at high slip"),
    Param("mu_slip_speed_rad_s", "rad/s", 0.1, 500.0, "slip speed over which mu rises"),
    Param("mu_ref", "-", 0.05, 0.3, "friction the capacities refer to (the TCU's model)"),
    Param("clutch_eps_rad_s", "rad/s", 1e-4, 10.0, "tanh regularisation of clutch stick"),
    Param("turbine_inertia_kg_m2", "kg m^2", 0.005, 1.0, "turbine, input shaft, gear-set input"),
    Param("carrier_inertia_kg_m2", "kg m^2", 0.01, 5.0, "diff carrier with the gear output reflected"),
    Param("side_gear_inertia_kg_m2", "kg m^2", 0.001, 1.0, "each side gear and inner half-shaft end"),
    Param("turbine_drag_nm_s_rad", "N m s/rad", 0.0, 1.0, "spin loss on the turbine shaft"),
    Param("carrier_drag_nm_s_rad", "N m s/rad", 0.0, 1.0, "spin loss on the output"),
    Param("mesh_efficiency", "-", 0.8, 1.0, "ratio path (gear set + final drive) efficiency at high load, "
          "reverse then gears 1..6 (bench/losses.py)", 7),
    Param("oil_pump_drag_nm", "N m", 0.0, 20.0, "oil pump drag, constant part a (on the input)"),
    Param("oil_pump_drag_nm_s_rad", "N m s/rad", 0.0, 0.1, "oil pump drag, viscous part b"),
], __name__)


def validate(p, source):
    if np.any(np.diff(p.gear_ratios) >= 0):
        raise ParamError(f"{source}: key 'gear_ratios' must fall from 1st to 6th gear")
    if p.mu_sliding < p.mu_static:
        raise ParamError(f"{source}: mu_sliding must not be below mu_static (falling mu chatters)")


def element_rows(p) -> np.ndarray:
    """Kinematic rows a (N_ELEMENTS x N_DOF): slip_k = a_k . q."""
    a = np.zeros((N_ELEMENTS, N_DOF))
    a[E_LOCKUP, Q_IN], a[E_LOCKUP, Q_T] = 1.0, -1.0
    a[E_PARK, Q_C] = 1.0
    a[E_REVERSE, Q_T], a[E_REVERSE, Q_C] = 1.0, p.reverse_ratio * p.final_drive
    for g in range(6):
        a[E_GEAR1 + g, Q_T], a[E_GEAR1 + g, Q_C] = 1.0, -p.gear_ratios[g] * p.final_drive
    return a


def element_capacity(p) -> np.ndarray:
    cap = np.zeros(N_ELEMENTS)
    cap[E_LOCKUP] = p.lockup_capacity_nm
    cap[E_PARK] = p.park_capacity_nm
    cap[E_REVERSE:] = p.clutch_capacity_nm
    return cap


def inertias(p, motor_inertia, pump_inertia) -> np.ndarray:
    j = np.zeros(N_DOF)
    j[Q_IN] = motor_inertia + pump_inertia
    j[Q_T] = p.turbine_inertia_kg_m2
    j[Q_C] = p.carrier_inertia_kg_m2 + 2.0 * p.side_gear_inertia_kg_m2
    j[Q_D] = 2.0 * p.side_gear_inertia_kg_m2
    return j


@helper
def _share(p, e):
    return (p.mu_sliding + (p.mu_static - p.mu_sliding) * e) / p.mu_ref


@helper
def friction_share(p, s):
    """mu(s)/mu_ref: the share of its capacity a wet clutch carries at slip s (the TCU knows this curve)."""
    return _share(p, np.exp(-abs(s) / p.mu_slip_speed_rad_s))


@helper
def clutch_torque(p, cap, s):
    """(torque, d torque/d slip) of a wet clutch at slip s with capacity cap [N m]."""
    e = np.exp(-abs(s) / p.mu_slip_speed_rad_s)
    m = _share(p, e)
    dm = (p.mu_sliding - p.mu_static) * e / (p.mu_slip_speed_rad_s * p.mu_ref)  # d m / d|s|
    th = np.tanh(s / p.clutch_eps_rad_s)
    t = cap * m * th
    d = cap * (m * (1.0 - th * th) / p.clutch_eps_rad_s + dm * abs(th))
    return t, d


@helper
def solve_step(p, q, j, rows, cap_now, q_ext, h, mat, rhs, lin, elem_torque):
    """Advance q by h with external generalised forces q_ext (explicit) and all friction elements
    implicit. mat (N_DOF x N_DOF), rhs (N_DOF) and lin (N_ELEMENTS x 3) are scratch; elem_torque
    receives the torque each element applied over the step (the linearised one the solve used, so the
    power bookkeeping closes exactly). Returns the friction power dissipated over the step [W]."""
    n = N_DOF
    for r in range(n):
        for c in range(n):
            mat[r, c] = 0.0
        mat[r, r] = j[r] / h
        rhs[r] = j[r] * q[r] / h + q_ext[r]
    for k in range(rows.shape[0]):
        if cap_now[k] <= 0.0:
            continue
        s = 0.0
        for r in range(n):
            s += rows[k, r] * q[r]
        t, d = clutch_torque(p, cap_now[k], s)
        lin[k, 0] = t
        lin[k, 1] = d
        lin[k, 2] = s
        for r in range(n):
            rhs[r] -= (t - d * s) * rows[k, r]
            for c in range(n):
                mat[r, c] += d * rows[k, r] * rows[k, c]
    # Gaussian elimination without pivoting: mat is symmetric positive definite
    for i in range(n):
        piv = mat[i, i]
        for r in range(i + 1, n):
            f = mat[r, i] / piv
            if f != 0.0:
                for c in range(i, n):
                    mat[r, c] -= f * mat[i, c]
                rhs[r] -= f * rhs[i]
    for i in range(n - 1, -1, -1):
        acc = rhs[i]
        for c in range(i + 1, n):
            acc -= mat[i, c] * q[c]
        q[i] = acc / mat[i, i]
    loss = 0.0
    for k in range(rows.shape[0]):
        elem_torque[k] = 0.0
        if cap_now[k] <= 0.0:
            continue
        s = 0.0
        for r in range(n):
            s += rows[k, r] * q[r]
        t = lin[k, 0] + lin[k, 1] * (s - lin[k, 2])
        elem_torque[k] = t
        loss += t * s
    return loss
