"""Issue 13, observations 1 and 2: the damping ratio of the ~4.5 Hz driveline shuffle mode, fitted
(rt_worker/analysis/damping.py) from the half-shaft torque sum after a pedal step; the runs are built by
rt_worker/analysis/damping_runs.py (shared with tests/model/test_driveline_damping.py).

Bench (observation 1): 3rd held, outputs held, lock-up closed. Three runs per speed: pulse off, pulse on,
pulse on with the input dyno inertia = the engine's (J_motor = J_e, eq. 2's compensation term then
vanishes, so its delay cannot act).

Road (observation 2, --road): the same pedal step on the road (no output hold), the tires in ROLL, in 3rd
and 4th at two speeds each, pulse off and on; the fit is of the same half-shaft torque sum, set against the
linear chain model (rt_worker/analysis/chain_model.py) of the same parameters.

    nice -n 10 .venv/bin/python benchmarks/driveline_damping.py [--road] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys

from rt_worker.analysis.damping_runs import bench_scenario, measure, road_point

SPEEDS_RPM = (1150.0, 1250.0, 1600.0, 3000.0)
ROAD_POINTS = ((3, 25.0), (3, 40.0), (4, 35.0), (4, 55.0))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--road", action="store_true", help="also the road points (tires in ROLL)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    rows = []
    for rpm in SPEEDS_RPM:
        runs = {k: measure(bench_scenario(rpm, p, j)) for k, p, j in
                (("off", False, False), ("on", True, False), ("jm_je", True, True))}
        rows.append({"speed_rpm": rpm, **runs})
        print(f"[damping] {rpm:.0f} rpm done", file=sys.stderr)
    road = [{"gear": g, "speed_kmh": v, **{k: road_point(g, v, p) for k, p in (("off", False), ("on", True))}}
            for g, v in ROAD_POINTS] if a.road else []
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
    if road:
        print("\n| gear | speed | zeta chain model | zeta pulse off | zeta pulse on | f (Hz) chain / off / on | "
              "engine speed | tires | lock-up locked |")
        print("|---|---|---|---|---|---|---|---|---|")
    for r in road:
        off, on = r["off"], r["on"]
        tires = "ROLL" if max(off["tire_mode"], on["tire_mode"]) == 0.0 else "SLIP at times"
        print(f"| {r['gear']} | {off['speed_mps_mean'] * 3.6:.1f} km/h | {off['zeta_chain']:.3f} | {off['zeta']:.3f} | "
              f"{on['zeta']:.3f} | {off['f_hz_chain']:.2f} / {off['f_hz']:.2f} / {on['f_hz']:.2f} | "
              f"{off['engine_rpm_mean']:.0f} rpm | {tires} | {off['locked'] and on['locked']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
