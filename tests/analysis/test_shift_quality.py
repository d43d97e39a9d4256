import json
import math

import numpy as np
import pytest

from rt_worker import paramset, scenario, sim
from rt_worker.analysis import shift_quality as sq

GB = paramset.load_components("reference")[1]["gearbox"]
R, FD = GB["gear_ratios"], GB["final_drive"]
RPM = 30.0 / math.pi
FS = 1000.0


def _synthetic(flare_rpm=80.0, tie_nm=100.0, hump_nm=150.0, trough_nm=120.0, jerk_amp=0.5, jerk_hz=5.0):
    """A 2-3 upshift at 1 kHz: fill 1.0-1.1, torque 1.1-1.3, inertia 1.3-1.8, end 1.8-2.0 s; carrier at
    20 rad/s; flat-topped features (wider than the 25 ms smoothing) of known size, a 1.5-period acceleration sine."""
    t = np.arange(0.0, 3.0, 1.0 / FS) + 1.0 / FS
    n = t.size
    ph = np.zeros(n)
    ph[(t >= 1.0) & (t < 1.1)] = 1
    ph[(t >= 1.1) & (t < 1.3)] = 2
    ph[(t >= 1.3) & (t < 1.8)] = 3
    ph[(t >= 1.8) & (t < 2.0)] = 4
    gear = np.where(t < 2.0, 2.0, 3.0)
    w_c = np.full(n, 20.0)
    sync2, sync3 = R[1] * FD * 20.0 * RPM, R[2] * FD * 20.0 * RPM
    turb = np.where(t < 1.3, sync2, np.where(t < 1.8, sync2 + (sync3 - sync2) * (t - 1.3) / 0.5, sync3))
    turb = turb + np.where((t >= 1.18) & (t < 1.22), flare_rpm, 0.0)          # flare above the old gear
    pre, floor = 800.0, 800.0 * R[2] / R[1]
    tq = np.where(t < 1.1, pre, np.where(t < 1.3, pre + (floor - pre) * (t - 1.1) / 0.2, floor))
    if tie_nm:
        tq[(t >= 1.23) & (t < 1.29)] = floor - tie_nm    # torque-phase hole below the hand-over floor
    if hump_nm:
        tq[(t >= 1.45) & (t < 1.55)] = pre + hump_nm     # inertia-phase hump above the pre-shift level
    if trough_nm:
        tq[(t >= 2.05) & (t < 2.11)] = floor - trough_nm  # hole after the shift, below the post level
    acc = np.ones(n) + np.where((t >= 1.4) & (t < 1.4 + 1.5 / jerk_hz),
                                jerk_amp * np.sin(2 * np.pi * jerk_hz * (t - 1.4)), 0.0)
    return {"time_s": t, "shift_phase": ph, "gear": gear, "gear_request": np.where(t < 1.0, 2.0, 3.0),
            "turbine_speed_rpm": turb, "output_speed_rad_s": w_c, "halfshaft_torque_left_nm": tq / 2,
            "halfshaft_torque_right_nm": tq / 2, "acceleration_mps2": acc, "torque_cut_nm": np.zeros(n),
            "torque_reduction_request": (ph == 3).astype(float), "pedal": np.full(n, 0.5)}


def test_synthetic_upshift_known_features():
    (m,) = sq.shift_metrics(_synthetic(), R, FD)
    assert (m["kind"], m["from"], m["to"], m["complete"]) == ("up", 2, 3, True)
    assert m["t_start_s"] == pytest.approx(1.0, abs=2e-3)
    assert m["torque_phase_s"] == pytest.approx(0.2, abs=2e-3)
    assert m["inertia_phase_s"] == pytest.approx(0.5, abs=2e-3)
    assert m["duration_s"] == pytest.approx(1.0, abs=2e-3)
    assert m["pre_torque_nm"] == pytest.approx(800.0)
    assert m["post_torque_nm"] == pytest.approx(800.0 * R[2] / R[1])
    assert m["flare_rpm"] == pytest.approx(80.0, abs=0.5)
    assert m["tie_up_nm"] == pytest.approx(100.0, abs=1.0)
    assert m["tie_up"] is False     # 100 N m < 25 % of 800 N m
    assert m["overshoot_nm"] == pytest.approx(150.0, abs=1.0)
    assert m["dip_nm"] == pytest.approx(120.0, abs=1.0)
    # 1.5 periods of a 5 Hz sine of 0.5 m/s^2: d/dt peaks at +-2 pi f A inside; the 25 ms moving average keeps
    # sin(pi f T) / (pi f T) of a sine
    want = 2 * (2 * np.pi * 5.0 * 0.5) * np.sinc(5.0 * 0.025)
    assert m["jerk_pp_mps3"] == pytest.approx(want, rel=0.03)
    assert m["torque_reduction"] is True


def test_synthetic_clean_shift_has_no_flare_or_tie_up_and_deep_hole_is_flagged():
    (clean,) = sq.shift_metrics(_synthetic(flare_rpm=0.0, tie_nm=0.0, hump_nm=0.0, trough_nm=0.0), R, FD)
    assert clean["flare_rpm"] == pytest.approx(0.0, abs=1e-6)
    assert clean["tie_up_nm"] == pytest.approx(0.0, abs=1.0)
    assert clean["overshoot_nm"] == pytest.approx(0.0, abs=1e-6)
    assert clean["dip_nm"] == pytest.approx(0.0, abs=1.0)
    (deep,) = sq.shift_metrics(_synthetic(tie_nm=300.0), R, FD)
    assert deep["tie_up_nm"] == pytest.approx(300.0, abs=1.0) and deep["tie_up"] is True


def test_clutch_energy_of_an_analytic_shift():
    """Torque phase: output falls linearly to the new ratio's level at constant input torque, the off-going
    locked: the on-coming's torque rises 0 -> T_in at slip w (1 - r3/r2). Inertia phase: the on-coming carries
    the output / (fd r3) while its slip falls linearly to 0. E = T_in w_s t_tp / 2 + T_on w_s0 t_ip / 2."""
    tr = _synthetic(flare_rpm=0.0, tie_nm=0.0, hump_nm=0.0, trough_nm=0.0)
    (m,) = sq.shift_metrics(tr, R, FD)
    t_in = 800.0 / (FD * R[1])
    slip = (R[1] - R[2]) * FD * 20.0
    t_on = 800.0 * R[2] / R[1] / (FD * R[2])
    want = t_in * slip * 0.2 / 2 + t_on * slip * 0.5 / 2
    assert m["clutch_energy_j"] == pytest.approx(want, rel=0.02)


def test_trace_ending_inside_a_shift_and_empty_traces():
    tr = {k: v[:1500] for k, v in _synthetic().items()}    # ends at 1.5 s, in the inertia phase
    (m,) = sq.shift_metrics(tr, R, FD)
    assert m["complete"] is False and m["to"] == 3
    json.dumps(m, allow_nan=False)
    assert sq.shift_metrics({k: v[:1] for k, v in tr.items()}, R, FD) == []
    assert sq.shift_metrics({k: v[:900] for k, v in tr.items()}, R, FD) == []


@pytest.fixture(scope="module")
def real_shift():
    sc = scenario.parse({"name": "sq-test", "profile": {"pedal": [[0, 0.6], [1, 0.6]]}, "duration_s": 3.0,
                         "initial": {"speed_kmh": 40.0, "gear": 2}, "recording": {"rate_hz": 1000},
                         "events": [{"t_s": 0.0, "force_gear": 2}, {"t_s": 1.0, "force_gear": 3}]})
    return sim.simulate(sc)


def test_real_power_on_upshift(real_shift):
    tcu = paramset.load_components("reference")[1]["tcu"]
    shifts = sq.shifts_detail(real_shift.trace, paramset.load("reference"))
    assert len(shifts) == 1
    m = shifts[0]
    assert (m["kind"], m["from"], m["to"], m["complete"]) == ("up", 2, 3, True)
    assert m["t_start_s"] == pytest.approx(1.0, abs=0.01)
    assert m["fill_phase_s"] == pytest.approx(tcu["fill_time_s"], abs=2e-3)
    assert m["torque_phase_s"] == pytest.approx(tcu["torque_phase_s"], abs=2e-3)
    assert 0.1 < m["inertia_phase_s"] < tcu["inertia_phase_timeout_s"]
    parts = m["fill_phase_s"] + m["torque_phase_s"] + m["inertia_phase_s"] + m["end_phase_s"]
    assert m["duration_s"] == pytest.approx(parts, abs=2e-3)
    assert m["torque_reduction"] and m["torque_cut_max_nm"] > 0.0
    assert 0.0 <= m["flare_rpm"] < 10.0          # the old gear's clutch holds until the hand-over
    assert m["pre_torque_nm"] > m["post_torque_nm"] > 0.0   # an upshift lowers the output torque
    # the energy is of the order of the input torque over half the slip swept in the inertia phase
    tr = real_shift.trace
    i0 = int(np.searchsorted(tr["time_s"], m["t_start_s"]))
    slip0 = (R[1] - R[2]) * FD * tr["output_speed_rad_s"][i0]
    rough = m["post_torque_nm"] / (FD * R[2]) * slip0 / 2 * m["inertia_phase_s"]
    assert 0.5 * rough < m["clutch_energy_j"] < 2.0 * rough
    json.dumps(shifts, allow_nan=False)


def test_library_run_one_record_per_gear_change(run):
    r = run("shift-quality")
    shifts = sq.shifts_detail(r.trace, paramset.load("reference").values)
    assert len(shifts) == r.summary["shifts"]
    assert sum(s["kind"] == "up" for s in shifts) == r.summary["upshifts"]
    for s in shifts:
        assert s["flare_rpm"] >= 0.0 and s["tie_up_nm"] >= 0.0 and s["clutch_energy_j"] >= 0.0
    json.dumps(shifts, allow_nan=False)


def test_back_to_back_shifts_are_split():
    """A 100 Hz recording can miss the one phase-0 tick between two shifts: split at the gear change."""
    tr = _synthetic()
    t = tr["time_s"]
    second = (t >= 2.0) & (t < 2.4)
    tr["shift_phase"][second] = np.where(t[second] < 2.1, 1, np.where(t[second] < 2.3, 2, 4))
    tr["gear"][t >= 2.4] = 4.0
    shifts = sq.shift_metrics(tr, R, FD)
    assert [(s["from"], s["to"]) for s in shifts] == [(2, 3), (3, 4)]
    assert shifts[0]["t_end_s"] == pytest.approx(2.0, abs=2e-3)
    assert shifts[1]["t_start_s"] == pytest.approx(2.0, abs=2e-3)
    assert shifts[1]["torque_phase_s"] == pytest.approx(0.2, abs=2e-3)
