"""Hydrodynamic torque converter (DESIGN 4): T_p = (N_p/K(SR))^2, T_t = TR(SR) T_p, with a coasting
branch for SR > 1. The table stores K; the code uses the capacity factor 1/K^2, which falls to 0 at
SR = 1 so drive and coast branches meet without a step.
"""


from rt_worker.jit import helper
from rt_worker.model.engine import RAD_S_PER_RPM, interp
from rt_worker.params import Param, ParamError, ParamSpec, require_increasing

SPEC = ParamSpec("torque_converter", [
    Param("speed_ratio", "-", 0.0, 0.999, "SR breakpoints (turbine/pump speed)", "n"),
    Param("torque_ratio", "-", 0.9, 4.0, "TR(SR)", "same:speed_ratio"),
    Param("k_factor_rpm_per_sqrt_nm", "rpm/sqrt(N m)", 50.0, 5000.0, "K(SR)", "same:speed_ratio"),
    Param("coast_capacity_share", "-", 0.1, 3.0, "coasting capacity relative to drive at 1/SR"),
    Param("pump_inertia_kg_m2", "kg m^2", 0.01, 1.0, "impeller, cover and flexplate (input side)"),
], __name__)


def validate(p, source):
    require_increasing(p, "speed_ratio", source)
    if p.speed_ratio[0] != 0.0:
        raise ParamError(f"{source}: key 'speed_ratio' must start at 0 (stall)")


@helper
def capacity(p, sr):
    """1/K^2 [N m/rpm^2], extended to 0 at SR = 1 (no torque at coupling-free equal speeds)."""
    n = p.speed_ratio.shape[0]
    last = p.speed_ratio[n - 1]
    c_last = 1.0 / p.k_factor_rpm_per_sqrt_nm[n - 1] ** 2
    if sr >= 1.0:
        return 0.0
    if sr > last:
        return c_last * (1.0 - sr) / (1.0 - last)
    k = interp(max(sr, 0.0), p.speed_ratio, p.k_factor_rpm_per_sqrt_nm)
    return 1.0 / (k * k)


@helper
def torques(p, w_pump, w_turbine):
    """(pump torque, turbine torque) [N m]: the pump's load and the turbine's drive."""
    n_p = w_pump / RAD_S_PER_RPM
    n_t = w_turbine / RAD_S_PER_RPM
    if abs(n_p) < 1e-6 and abs(n_t) < 1e-6:
        return 0.0, 0.0
    if n_t <= n_p:
        sr = n_t / n_p if n_p > 1e-6 else 0.0
        tp = capacity(p, sr) * n_p * abs(n_p)
        tr = interp(max(sr, 0.0), p.speed_ratio, p.torque_ratio)
        return tp, tr * tp
    # coasting: the turbine drives the pump; same capacity law seen from the turbine
    sr_inv = n_p / n_t if n_t > 1e-6 else 0.0
    tt = -p.coast_capacity_share * capacity(p, sr_inv) * n_t * abs(n_t)
    return tt, tt


@helper
def torque_ratio(p, w_pump, w_turbine):
    """TR at the present speed ratio (the TCU's estimate of turbine torque uses it)."""
    if w_pump <= 1e-6 or w_turbine >= w_pump:
        return 1.0
    return interp(max(w_turbine / w_pump, 0.0), p.speed_ratio, p.torque_ratio)
