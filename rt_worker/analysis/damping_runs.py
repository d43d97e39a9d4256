"""The runs that identify the driveline shuffle mode's damping (issue 13, observations 1 and 2): a pedal step
in a held gear, the mode fitted (damping.fit_mode) from the half-shaft torque sum. One copy for the benchmark
(benchmarks/driveline_damping.py) and the tests (tests/model/test_driveline_damping.py).

Bench: 3rd gear held (force_gear), output dynos held at a constant speed (output_hold) so the engine sits at
the chosen speed, lock-up closed. The TCU closes the lock-up by itself in D from lockup_min_gear (3) above
lockup_min_turbine_rpm (1100 rpm); the 1150 rpm point sits 50 rpm above that, so the threshold is set to
800 rpm for every run, a margin only (the output is held, so the engine moves by tens of rpm at most; every
run reports whether the lock-up read locked over the whole fitted window).

Road (no output hold, tires in ROLL): the same step in 3rd or 4th, the fit set against the linear chain model
(chain_model.shuffle_mode) of the same parameter set at the window's mean speed.
"""

from __future__ import annotations

import json
import math

import numpy as np

from rt_worker import paramset, scenario, sim
from rt_worker.analysis.chain_model import shuffle_mode
from rt_worker.analysis.damping import bandpass, fit_mode
from rt_worker.params import MAPS_DIR

RATE_HZ = 1000.0
T_STEP_S = 3.0        # lock-up ramp (0.5 s) and start transients are over by then
FIT_FROM_S = 0.15     # after the step: the engine's torque lag (8 Hz, zeta 0.9) has settled
FIT_LEN_S = 3.0
GEAR = 3
PEDAL = (0.15, 0.30)  # before / after the step
LOCKUP_MIN_TURBINE_RPM = 800.0


def _ref(component: str, key: str) -> float:
    return json.loads((MAPS_DIR / "params" / "reference" / f"{component}.json").read_text())[key]


def _overall_ratio() -> float:
    return _ref("gearbox", "gear_ratios")[GEAR - 1] * _ref("gearbox", "final_drive")


def _common(name: str, pulse: bool, v_kmh: float, overrides: dict, gear: int = GEAR) -> dict:
    end = T_STEP_S + FIT_FROM_S + FIT_LEN_S
    return {
        "name": name, "overrides": {"tcu.lockup_min_turbine_rpm": LOCKUP_MIN_TURBINE_RPM, **overrides},
        "profile": {"pedal": [[0, PEDAL[0]], [T_STEP_S, PEDAL[0]], [T_STEP_S + 1e-3, PEDAL[1]], [end, PEDAL[1]]]},
        "events": [{"t_s": 0, "force_gear": gear}, {"t_s": 0, "torque_pulse": pulse}],
        "initial": {"speed_kmh": v_kmh, "gear": gear}, "duration_s": end, "recording": {"rate_hz": RATE_HZ},
    }


def bench_scenario(engine_rpm: float, pulse: bool, j_motor_eq_je: bool) -> dict:
    """Outputs held; j_motor_eq_je: the input dyno's rotor inertia set to J_e (eq. 2's term vanishes)."""
    w_out = engine_rpm * math.pi / 30.0 / _overall_ratio()
    overrides = {"input_dyno.rotor_inertia_kg_m2": _ref("engine", "inertia_kg_m2")} if j_motor_eq_je else {}
    data = _common(f"damping-{engine_rpm:.0f}", pulse, w_out * _ref("vehicle", "wheel_radius_m") * 3.6, overrides)
    data["output_hold"] = [[0, w_out]]
    return data


def road_scenario(pulse: bool, v_kmh: float = 27.0, gear: int = GEAR) -> dict:
    """On the road (no output hold), tires in ROLL; the pedal is low enough that the car does not run away
    before the step, and the slow acceleration after it goes into the fit's quadratic baseline."""
    return _common(f"damping-road-{gear}-{v_kmh:.0f}", pulse, v_kmh, {}, gear)


def measure(data: dict) -> dict:
    """Run the scenario and fit the mode from the half-shaft torque sum over the window after the step."""
    tr = sim.simulate(scenario.parse(data)).trace
    t = tr["time_s"]
    w = (t >= T_STEP_S + FIT_FROM_S) & (t < T_STEP_S + FIT_FROM_S + FIT_LEN_S)
    y = tr["halfshaft_torque_left_nm"][w] + tr["halfshaft_torque_right_nm"][w]
    fit = fit_mode(t[w], y)
    rpm = tr["engine_speed_rpm"][w]
    v = tr["vehicle_speed_kmh"][w] / 3.6
    # what is left of the mode in the window's last second (a sustained limit cycle shows here), band-passed
    # so the firing-order ripple and the drift stay out
    last = t[w] >= t[w][-1] - 1.0
    yb, rb = bandpass(y, 1.0 / RATE_HZ)[last], bandpass(rpm, 1.0 / RATE_HZ)[last]
    modes = np.maximum(tr["tire_mode_left"][w], tr["tire_mode_right"][w])
    return {**fit._asdict(), "engine_rpm_mean": float(rpm.mean()), "engine_rpm_pp": float(np.ptp(rb)),
            "torque_pp_nm": float(np.ptp(yb)), "speed_mps_mean": float(v.mean()),
            "locked": bool(np.all(tr["lockup_state"][w] == 2.0)), "gear": float(np.median(tr["gear"][w])),
            "tire_mode": float(np.max(modes))}


def road_point(gear: int, v_kmh: float, pulse: bool = False) -> dict:
    """measure() of the road run plus the chain model's shuffle mode at its mean speed and the pedal held."""
    data = road_scenario(pulse, v_kmh, gear)
    m = measure(data)
    ref = shuffle_mode(paramset.load(overrides=data["overrides"]), gear, m["speed_mps_mean"], PEDAL[1])
    return {**m, "zeta_chain": ref.zeta, "f_hz_chain": ref.f_hz}
