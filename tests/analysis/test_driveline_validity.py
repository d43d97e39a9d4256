"""Driveline validity check: synthetic traces through the same tick-rate block as the simulation (dv.replay),
each item able to fail at the right time; the limits file validated; the summary block JSON-clean and in
every run summary (closed loop, open loop, held outputs)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from rt_worker import scenario, sim
from rt_worker.analysis import driveline_validity as dv
from rt_worker.signals import CH, N_CHANNELS, as_records

LIM = dv.load_limits()
F_SHUFFLE = 4.6


def rows(duration_s=20.0, rate_hz=1000.0, torque=None):
    """A car cruising in D on a flat mu-1 road: constant inputs, half-shafts at 300 N m, from 2 s on (after the
    start-up window) slowly varying by 200 N m (quasi-static, 0.1 Hz) with a 2 N m, 60 Hz firing ripple."""
    t = np.arange(1, int(duration_s * rate_hz) + 1) / rate_hz
    r = np.zeros((t.size, N_CHANNELS))
    r[:, CH.time_s] = t
    r[:, CH.selector] = 3.0
    r[:, CH.mu_left] = r[:, CH.mu_right] = 1.0
    r[:, CH.vehicle_speed_kmh] = 50.0
    r[:, CH.schedule_speed_kmh] = np.nan  # open loop
    r[:, CH.wheel_slip_left] = r[:, CH.wheel_slip_right] = 0.02
    late = t > 2.0
    base = 300.0 + (100.0 * (1.0 - np.cos(2 * np.pi * 0.1 * (t - 2.0))) + 2.0 * np.sin(2 * np.pi * 60.0 * t)) * late
    r[:, CH.halfshaft_torque_left_nm] = base if torque is None else torque(t, base)
    r[:, CH.halfshaft_torque_right_nm] = base
    return r


def judge(r, shifts=(), closed_loop=False, output_hold=None):
    block = dv.replay(r, LIM)
    out = dv.check(block, 0, as_records(r), list(shifts), closed_loop, output_hold, LIM)
    json.dumps(out, allow_nan=False)
    return out, {it["name"]: it for it in out["items"]}


def burst(t0, t1, amp=150.0):
    return lambda t, base: base + amp * np.sin(2 * np.pi * F_SHUFFLE * (t - t0)) * ((t >= t0) & (t < t1))


def test_clean_trace_passes_every_item():
    out, it = judge(rows())
    assert out["verdict"] == "pass"
    assert it["shuffle_2_8hz"]["value"] < 5.0   # quasi-static swing and firing ripple are outside the band
    assert it["startup_transient"]["value"] < 0.01
    assert it["max_slip_mu1"]["verdict"] == "pass"
    assert it["rollback_flat"]["value"] == 0.0
    assert it["creep_at_stops"]["verdict"] == dv.NA     # no schedule
    assert it["shift_hunting"]["verdict"] == dv.NA      # open loop without shifts


def test_shuffle_burst_fails_at_its_time():
    out, it = judge(rows(torque=burst(10.0, 11.0)))
    sh = it["shuffle_2_8hz"]
    assert out["verdict"] == "fail" and sh["verdict"] == "fail"
    assert 125.0 < sh["value"] < 150.0            # 150 N m at 4.6 Hz through the 2-8 Hz band (gain ~0.93)
    assert 10.0 <= sh["t_s"] <= 11.2 and sh["shaft"] == "left"
    assert sh["after_startup_nm"] == sh["value"] and sh["after_startup_t_s"] == sh["t_s"]
    assert sh["unit"] == "N m" and sh["limit"] == LIM.shuffle_max_nm
    assert it["startup_transient"]["verdict"] == "pass"


def test_smaller_burst_passes():
    _, it = judge(rows(torque=burst(10.0, 11.0, amp=80.0)))
    assert it["shuffle_2_8hz"]["verdict"] == "pass" and it["shuffle_2_8hz"]["value"] > 60.0


def test_firing_pulse_aliases_into_the_band_at_100_hz_but_not_at_the_tick_rate():
    """95 Hz (2850 rpm, 4 cylinders) of 150 N m: at 4 kHz the band's low-pass removes it; point-sampled at
    100 Hz (the FTP-75 trace) it shows as 5 Hz, inside the band: why the band runs in the tick."""
    pulse = lambda t, base: base + 150.0 * np.sin(2 * np.pi * 95.0 * (t - t[0]))  # noqa: E731
    fine = rows(rate_hz=4000.0, torque=pulse)
    _, it_fine = judge(fine)
    _, it_coarse = judge(fine[39::40])
    assert it_fine["shuffle_2_8hz"]["value"] < 10.0    # (the pulse's onset; ~1 N m once running)
    assert it_coarse["shuffle_2_8hz"]["value"] > 140.0


def test_startup_transient_fails_when_the_shafts_wind_up():
    """Not at equilibrium: the half-shafts start at 0 and wind up to 100 N m with a damped shuffle."""
    def wind_up(t, base):
        return 100.0 * (1.0 - np.exp(-3.0 * t) * np.cos(2 * np.pi * F_SHUFFLE * t)) + 0.0 * base
    _, it = judge(rows(torque=wind_up))
    su = it["startup_transient"]
    assert su["verdict"] == "fail" and su["value"] > 90.0 and 0.0 < su["t_s"] <= 2.0


def test_startup_not_applicable_when_inputs_move():
    r = rows()
    r[r[:, CH.time_s] > 1.0, CH.pedal] = 0.3
    _, it = judge(r)
    assert it["startup_transient"]["verdict"] == dv.NA and it["startup_transient"]["value"] is None
    _, it = judge(rows(), output_hold=[[0.0, 10.0], [1.0, 20.0]])
    assert it["startup_transient"]["verdict"] == dv.NA


def _shift(kind, t, pedal=0.3):
    return {"kind": kind, "t_start_s": t, "pedal": pedal}


def test_shift_hunting():
    _, it = judge(rows(), [_shift("up", 5.0), _shift("down", 6.0), _shift("up", 12.0)])
    h = it["shift_hunting"]
    assert h["verdict"] == "fail" and h["value"] == 1 and h["t_s"] == 5.0
    # a kick-down reversal and a run of upshifts are not hunting
    _, it = judge(rows(), [_shift("up", 5.0), _shift("down", 6.0, pedal=0.9), _shift("up", 9.0, pedal=0.9),
                           _shift("up", 10.0)])
    assert it["shift_hunting"]["verdict"] == "pass" and it["shift_hunting"]["value"] == 0


def _stop_trace(creep_s):
    """Closed loop: the schedule is 0 from 5 s; the car rolls at 2 km/h for creep_s after that."""
    r = rows(duration_s=30.0, rate_hz=100.0)
    t = r[:, CH.time_s]
    r[:, CH.schedule_speed_kmh] = np.where(t < 5.0, 20.0, 0.0)
    r[:, CH.vehicle_speed_kmh] = np.where(t < 5.0, 20.0, np.where(t < 5.0 + creep_s, 2.0, 0.0))
    return r


def test_creep_at_stops():
    _, it = judge(_stop_trace(4.0), closed_loop=True)
    c = it["creep_at_stops"]
    assert c["verdict"] == "pass" and c["value"] == pytest.approx(4.0, abs=0.02)
    _, it = judge(_stop_trace(12.0), closed_loop=True)
    c = it["creep_at_stops"]
    assert c["verdict"] == "fail" and c["value"] == pytest.approx(12.0, abs=0.02)
    assert c["t_s"] == pytest.approx(5.0, abs=0.02)


def test_rollback_on_a_flat_road():
    r = rows(duration_s=10.0, rate_hz=100.0)
    t = r[:, CH.time_s]
    r[:, CH.vehicle_speed_kmh] = np.where((t > 4.0) & (t < 5.0), -0.72, 0.0)   # 0.2 m/s for 1 s
    _, it = judge(r)
    rb = it["rollback_flat"]
    assert rb["verdict"] == "fail" and rb["value"] == pytest.approx(0.2, rel=0.05)
    assert rb["t_s"] == pytest.approx(4.0, abs=0.02)
    r[:, CH.grade_pct] = 10.0            # on a hill it is the hill-hold's business, not this item's
    _, it = judge(r)
    assert it["rollback_flat"]["verdict"] == dv.NA


def test_slip_only_where_mu_is_one():
    r = rows(duration_s=10.0)
    t = r[:, CH.time_s]
    r[(t > 4.0) & (t < 4.1), CH.wheel_slip_right] = -0.2
    _, it = judge(r)
    s = it["max_slip_mu1"]
    assert s["verdict"] == "fail" and s["value"] == pytest.approx(0.2) and 4.0 < s["t_s"] < 4.1
    r[:, CH.mu_right] = 0.3
    _, it = judge(r)
    assert it["max_slip_mu1"]["verdict"] == "pass"
    r[:, CH.mu_left] = 0.3
    _, it = judge(r)
    assert it["max_slip_mu1"]["verdict"] == dv.NA


def test_nonfinite_torque_keeps_the_block_json_clean():
    r = rows(duration_s=5.0)
    r[100:200, CH.halfshaft_torque_left_nm] = np.nan
    r[:, CH.wheel_slip_left] = np.inf
    out, it = judge(r)
    assert all(v is None or math.isfinite(v) for i in out["items"] for v in (i["value"], i["t_s"]))


def test_limits_file_unknown_key_and_bad_band(tmp_path):
    good = dv.DEFAULT_LIMITS.read_text()
    (tmp_path / "a.yaml").write_text(good + "shuffle_max_n: 3\n")
    with pytest.raises(ValueError, match="shuffle_max_n"):
        dv.load_limits(tmp_path / "a.yaml")
    (tmp_path / "b.yaml").write_text(good.replace("[2.0, 8.0]", "[8.0, 2.0]"))
    with pytest.raises(ValueError, match="shuffle_band_hz"):
        dv.load_limits(tmp_path / "b.yaml")
    with pytest.raises(ValueError, match="Nyquist"):
        dv.init_block(np.zeros(dv.N_SLOTS), 0, 0.1, LIM)


@pytest.mark.parametrize("name, na", [
    ("ftp75", set()),
    ("shift-quality", {"startup_transient", "shift_hunting", "creep_at_stops"}),   # pedal step at 1 s, open loop
    ("locked-gear", {"shift_hunting", "creep_at_stops", "rollback_flat", "max_slip_mu1"}),   # held outputs
])
def test_every_run_summary_has_the_block(name, na):
    """Closed loop, open loop, held outputs: all six items, the right ones not applicable, JSON-clean."""
    res = sim.simulate(scenario.load(name), duration_s=3.0)
    block = res.summary["driveline"]
    json.dumps(res.summary, allow_nan=False)
    items = {it["name"]: it for it in block["items"]}
    assert set(items) == {"shuffle_2_8hz", "startup_transient", "shift_hunting", "creep_at_stops",
                          "rollback_flat", "max_slip_mu1"}
    assert {k for k, it in items.items() if it["verdict"] == dv.NA} == na
    assert block["verdict"] in ("pass", "fail")
