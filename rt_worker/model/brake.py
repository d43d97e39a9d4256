"""Friction brake after Margolis' fixed-causality stick-slip model (DESIGN 3.4).

Slipping, the brake is a nonlinear resistor T = T_cap w/(|w| + eps). Near zero speed it becomes a
spring and damper T = k phi + b w (dphi/dt = w), entered with phi chosen so the torque is continuous
and left when |T| exceeds the static limit. The causality never switches (torque is always a function
of the wheel's state), which is what keeps it cheap and stable at 250 us, and a braked car on a grade
holds with phi constant instead of creeping.
"""


from rt_worker.jit import helper
from rt_worker.params import Param, ParamSpec

SPEC = ParamSpec("brake", [
    Param("front_torque_max_nm", "N m", 0.0, 20000.0, "torque per front wheel at full brake demand"),
    Param("rear_torque_max_nm", "N m", 0.0, 20000.0, "torque of the lumped rear axle at full demand"),
    Param("static_to_dynamic", "-", 1.0, 2.0, "static / dynamic friction ratio"),
    Param("eps_rad_s", "rad/s", 1e-4, 1.0, "regularisation of the slipping resistor"),
    Param("stick_speed_rad_s", "rad/s", 1e-3, 5.0, "enter stick below this wheel speed"),
    Param("stick_stiffness_nm_rad", "N m/rad", 1e2, 1e7, "k of the stuck brake"),
    Param("stick_damping_nm_s_rad", "N m s/rad", 0.0, 1e5, "b of the stuck brake"),
    Param("pressure_lag_s", "s", 0.0, 0.5, "first-order lag of the brake capacity behind the demand (hydraulic "
          "build-up and release)"),
], __name__)

# per-wheel state layout
S_STUCK = 0
S_PHI = 1
S_CAP = 2       # capacity now [N m], lagging the demand
N_STATE = 3


@helper
def torque(p, x, w, cap_nm, dt):
    """Brake torque opposing wheel speed w [rad/s] at demanded capacity cap_nm; advances the pressure and
    stick states. The capacity follows the demand through the hydraulics' first-order lag: a brake torque
    that stepped in one tick (a safe stop's brake, a driver's stab) made a tire in ROLL, whose wheel inertia is
    lumped into the body, take the force step through its tread damper alone, a slip speed of
    dF/(F_z d) for a tick (slip 0.24 at an e-stop from 20 km/h); a real wheel's inertia and brake lines ramp it."""
    if p.pressure_lag_s > 0.0:
        c = x[S_CAP] + (cap_nm - x[S_CAP]) * min(dt / p.pressure_lag_s, 1.0)
        cap_nm = c if c > 1e-6 else 0.0   # flush the decay's subnormal tail (they cost ~100x per operation)
    x[S_CAP] = cap_nm
    if cap_nm <= 0.0:
        x[S_STUCK] = 0.0
        return 0.0
    if x[S_STUCK] > 0.5:
        x[S_PHI] += w * dt
        t = p.stick_stiffness_nm_rad * x[S_PHI] + p.stick_damping_nm_s_rad * w
        if abs(t) <= p.static_to_dynamic * cap_nm:
            return t
        x[S_STUCK] = 0.0   # breaks away: back to the resistor
    t = cap_nm * w / (abs(w) + p.eps_rad_s)
    if abs(w) < p.stick_speed_rad_s:
        x[S_STUCK] = 1.0
        x[S_PHI] = (t - p.stick_damping_nm_s_rad * w) / p.stick_stiffness_nm_rad
    return t
