"""Issue 13, observations 1 and 2, reproduced with today's plant: the damping ratio of the ~4.7 Hz
driveline shuffle mode, fitted (rt_worker/analysis/damping.py) from the half-shaft torque sum after a
pedal step.

Bench (observation 1): 3rd gear held (force_gear), output dynos held at a constant speed (output_hold) so
the engine sits at the chosen speed, lock-up closed. The TCU closes the lock-up by itself in D from
lockup_min_gear (3) above lockup_min_turbine_rpm (1100 rpm); the 1150 rpm point sits 50 rpm above that,
so the threshold is overridden to 800 rpm for every run, a margin only: without it 1150 and 1250 rpm give
the same figures (the output is held, so the engine moves by tens of rpm at most; every run checks that
the lock-up state reads locked over the whole fitted window).
Three runs per speed: pulse off, pulse on, pulse on with the input dyno inertia = the engine's
(J_motor = J_e, eq. 2's compensation term then vanishes, so its delay cannot act).

Road (observation 2, --road): the same pedal step at 27 km/h in 3rd on the road (no output hold), the
tires in ROLL; the fit is of the same half-shaft torque sum.

    nice -n 10 .venv/bin/python benchmarks/driveline_damping.py [--road] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from rt_worker import scenario, sim
from rt_worker.analysis.damping import bandpass, fit_mode
from rt_worker.params import MAPS_DIR

RATE_HZ = 1000.0
T_STEP_S = 3.0        # lock-up ramp (0.5 s) and start transients are over by then
FIT_FROM_S = 0.15     # after the step: the engine's torque lag (8 Hz, zeta 0.9) has settled
FIT_LEN_S = 3.0
SPEEDS_RPM = (1150.0, 1250.0, 1600.0, 3000.0)
GEAR = 3
PEDAL = (0.15, 0.30)  # before / after the step


def _ref(component: str, key: str) -> float:
    return json.loads((MAPS_DIR / "params" / "reference" / f"{component}.json").read_text())[key]


def _overall_ratio() -> float:
    return _ref("gearbox", "gear_ratios")[GEAR - 1] * _ref("gearbox", "final_drive")


def bench_scenario(engine_rpm: float, pulse: bool, j_motor_eq_je: bool) -> dict:
    w_out = engine_rpm * math.pi / 30.0 / _overall_ratio()
    v_kmh = w_out * _ref("vehicle", "wheel_radius_m") * 3.6
    overrides = {"tcu.lockup_min_turbine_rpm": 800.0}
    if j_motor_eq_je:
        overrides["input_dyno.rotor_inertia_kg_m2"] = _ref("engine", "inertia_kg_m2")
    end = T_STEP_S + FIT_FROM_S + FIT_LEN_S
    return {
        "name": f"damping-{engine_rpm:.0f}", "overrides": overrides,
        "profile": {"pedal": [[0, PEDAL[0]], [T_STEP_S, PEDAL[0]], [T_STEP_S + 1e-3, PEDAL[1]], [end, PEDAL[1]]]},
        "output_hold": [[0, w_out]],
        "events": [{"t_s": 0, "force_gear": GEAR}, {"t_s": 0, "torque_pulse": pulse}],
        "initial": {"speed_kmh": v_kmh, "gear": GEAR}, "duration_s": end, "recording": {"rate_hz": RATE_HZ},
    }


def road_scenario(pulse: bool, v_kmh: float = 27.0) -> dict:
    end = T_STEP_S + FIT_FROM_S + FIT_LEN_S
    # pedal low enough that 27 km/h does not run away over the 3 s before the step; the car accelerates
    # slowly after it, which the fit's quadratic baseline takes up
    return {
        "name": "damping-road", "overrides": {"tcu.lockup_min_turbine_rpm": 800.0},
        "profile": {"pedal": [[0, PEDAL[0]], [T_STEP_S, PEDAL[0]], [T_STEP_S + 1e-3, PEDAL[1]], [end, PEDAL[1]]]},
        "events": [{"t_s": 0, "force_gear": GEAR}, {"t_s": 0, "torque_pulse": pulse}],
        "initial": {"speed_kmh": v_kmh, "gear": GEAR}, "duration_s": end, "recording": {"rate_hz": RATE_HZ},
    }


def measure(data: dict) -> dict:
    tr = sim.simulate(scenario.parse(data)).trace
    t = tr["time_s"]
    w = (t >= T_STEP_S + FIT_FROM_S) & (t < T_STEP_S + FIT_FROM_S + FIT_LEN_S)
    y = tr["halfshaft_torque_left_nm"][w] + tr["halfshaft_torque_right_nm"][w]
    fit = fit_mode(t[w], y)
    rpm = tr["engine_speed_rpm"][w]
    # what is left of the mode in the window's last second (a sustained limit cycle shows here), band-passed
    # so the firing-order ripple and the drift stay out
    last = t[w] >= t[w][-1] - 1.0
    yb, rb = bandpass(y, 1.0 / RATE_HZ)[last], bandpass(rpm, 1.0 / RATE_HZ)[last]
    return {**fit._asdict(), "engine_rpm_mean": float(rpm.mean()), "engine_rpm_pp": float(np.ptp(rb)),
            "torque_pp_nm": float(np.ptp(yb)), "locked": bool(np.all(tr["lockup_state"][w] == 2.0)),
            "gear": float(np.median(tr["gear"][w])), "tire_mode": float(np.max(tr["tire_mode_left"][w]))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--road", action="store_true", help="also the ROLL-mode point at 27 km/h")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    rows = []
    for rpm in SPEEDS_RPM:
        runs = {k: measure(bench_scenario(rpm, p, j)) for k, p, j in
                (("off", False, False), ("on", True, False), ("jm_je", True, True))}
        rows.append({"speed_rpm": rpm, **runs})
        print(f"[damping] {rpm:.0f} rpm done", file=sys.stderr)
    road = {k: measure(road_scenario(p)) for k, p in (("off", False), ("on", True))} if a.road else None
    if a.json:
        print(json.dumps({"bench": rows, "road": road}, indent=1))
        return 0
    print("| engine speed | zeta pulse off | zeta pulse on | zeta pulse on, J_m = J_e | f (Hz) off / on / J_m = J_e | "
          "pulse on, last 1 s, 2-8 Hz: engine p-p, half-shaft sum p-p | lock-up locked |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        off, on, je = r["off"], r["on"], r["jm_je"]
        print(f"| {on['engine_rpm_mean']:.0f} rpm | {off['zeta']:.4f} | {on['zeta']:.4f} | {je['zeta']:.4f} | "
              f"{off['f_hz']:.2f} / {on['f_hz']:.2f} / {je['f_hz']:.2f} | {on['engine_rpm_pp']:.1f} rpm, "
              f"{on['torque_pp_nm']:.0f} N m | {off['locked'] and on['locked'] and je['locked']} |")
    print("\nlog-decrement cross-check (off / on / J_m = J_e): " + "; ".join(
        f"{r['speed_rpm']:.0f}: {r['off']['zeta_logdec']:.4f} / {r['on']['zeta_logdec']:.4f} / "
        f"{r['jm_je']['zeta_logdec']:.4f}" for r in rows))
    print("fit r2 (off / on / J_m = J_e): " + "; ".join(
        f"{r['speed_rpm']:.0f}: {r['off']['r2']:.3f} / {r['on']['r2']:.3f} / {r['jm_je']['r2']:.3f}" for r in rows))
    for k, r in (road or {}).items():
        print(f"road, 27 km/h, 3rd, pulse {k}: zeta {r['zeta']:.4f} (log-dec {r['zeta_logdec']:.4f}), "
              f"f {r['f_hz']:.2f} Hz, r2 {r['r2']:.3f}, {r['engine_rpm_mean']:.0f} rpm, tires "
              f"{'ROLL' if r['tire_mode'] == 0.0 else 'SLIP at times'}, lock-up locked {r['locked']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
