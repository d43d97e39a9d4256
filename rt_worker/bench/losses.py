"""Transmission losses besides the clutches and the converter (issue 13, obs. 7).

Mesh losses: each ratio path (gear set and final drive) passes its torque with an efficiency eta, so the
path loses (1 - eta) |T_out| at the output, T_out being the path's torque at the carrier. With the
load-independent spin drags (gearbox turbine/carrier drag) the path's overall efficiency rises with torque,
towards eta at high load, as measured gearbox efficiency maps do.

Oil pump: driven by the converter hub at engine speed, drag a sgn(w) + b w (the pressure it delivers is
nearly constant, the viscous share grows with speed).

Both are evaluated once per tick, from the tick's first speeds and last tick's element torques, for the
driveline's one step per tick: they change on the time scale of the driveline's modes, not of the drive's
map playback. Their power goes into the plant's loss bookkeeping with the step's new speeds, as the other
torques', so the energy balance still closes. The sign is smoothed over SIGN_SPEED_RAD_S, so a loss never drives
a shaft through zero speed (at rest it fades: no stiction in a mesh).
"""

import numpy as np

from rt_worker.bench import gearbox as gb
from rt_worker.jit import helper

SIGN_SPEED_RAD_S = 1.0


@helper
def smooth_sign(w):
    return w / (abs(w) + SIGN_SPEED_RAD_S)


@helper
def pump_drag(gp, w_in):
    """Oil-pump drag torque on the input [N m], opposing w_in."""
    return gp.oil_pump_drag_nm * smooth_sign(w_in) + gp.oil_pump_drag_nm_s_rad * w_in


@helper
def mesh_loss(gp, rows, elem_torque, w_c):
    """Mesh-loss torque at the carrier [N m], opposing w_c: every ratio path carrying torque (both in a
    shift) loses (1 - eta) of its output torque |T_k a_k,c|."""
    t = 0.0
    for k in range(gb.E_REVERSE, gb.N_ELEMENTS):
        t += (1.0 - gp.mesh_efficiency[k - gb.E_REVERSE]) * abs(elem_torque[k] * rows[k, gb.Q_C])
    return t * smooth_sign(w_c)


def spin_loss_at_wheels_n(gp, wheel_radius_m, v_mps):
    """The transmission's loss in neutral at road speed v, as a force at the wheels [N]: what a coastdown
    in neutral puts into the car's A + B v + C v^2 (carrier drag; the open clutches carry nothing)."""
    w_c = np.asarray(v_mps) / wheel_radius_m
    return gp.carrier_drag_nm_s_rad * w_c / wheel_radius_m


def corrected_road_load(vehicle_p, gp, v_max_mps=40.0, loss_n=None):
    """Coastdown coefficients with the transmission's own losses taken out (issue 13, obs. 11).

    A coastdown on the road measures the whole car, its transmission included; on the bench the real
    transmission is present and loses its share again, so the vehicle model should apply the rest only.
    loss_n(v) [N at the wheels]: the transmission's measured loss (defaults to this model's neutral spin
    loss). Returns scenario overrides {"vehicle.coastdown_a_n": ..., ...} (least squares on 0..v_max)."""
    v = np.linspace(0.5, v_max_mps, 80)
    f = vehicle_p.coastdown_a_n + vehicle_p.coastdown_b_n_per_mps * v + vehicle_p.coastdown_c_n_per_mps2 * v * v
    f = f - (spin_loss_at_wheels_n(gp, vehicle_p.wheel_radius_m, v) if loss_n is None else loss_n(v))
    c, b, a = np.polyfit(v, f, 2)
    return {"vehicle.coastdown_a_n": float(a), "vehicle.coastdown_b_n_per_mps": float(b),
            "vehicle.coastdown_c_n_per_mps2": float(c)}
