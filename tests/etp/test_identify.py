"""Identification of the ETP maps from the stand-in campaign: recovery, held-out validation, misfire maps,
bad files, the CLI (`til etp synth`, `til etp identify --json`) and the shipped map's reproducibility."""

import contextlib
import io
import json
import math
from dataclasses import replace

import numpy as np
import pytest

from rt_worker import cli
from rt_worker.analysis.orders import map_orders
from rt_worker.etp import identify, pipeline, rig
from rt_worker.etp import standin_engine as se
from rt_worker.etp.measurement import MeasurementError, load_measurement, write_csv, write_mf4
from rt_worker.model.torque_pulse import cylinder_phase_offsets_rad, load_etp_maps
from rt_worker.paramset import ETP_MAPS

THETA = np.arange(identify.N_POINTS) * (4 * math.pi / identify.N_POINTS)


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """The full default campaign, written through the CLI exactly as `make etp-maps` does."""
    out = tmp_path_factory.mktemp("etp") / "standin"
    assert cli.main(["etp", "synth", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def identified(campaign, tmp_path_factory):
    path = tmp_path_factory.mktemp("maps") / "etp.json"
    report = path.with_name("report.png")
    return pipeline.identify_directory(campaign), path, report


@pytest.fixture(scope="module")
def cli_json(campaign, identified):
    _, path, report = identified
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli.main(["etp", "identify", str(campaign), "--out", str(path), "--report", str(report), "--json"])
    assert rc == 0
    return json.loads(buf.getvalue())


def test_held_out_points_everywhere_on_the_grid_are_reconstructed(identified):
    res = identified[0]
    held = res.held_out
    speeds = [m["speed_rpm"] for m in held]
    assert len(held) == len(rig.HELD_OUT) and min(speeds) < 1000 and max(speeds) > 5500
    worst = max(m["nrmse"] for m in held)
    assert worst <= 0.10                                   # the bound
    assert worst <= 0.05                                   # the aim
    for o in (2, 4, 6):
        judged = [m["orders"][o] for m in held if m["orders"][o]["significant"]]
        assert len(judged) >= 8, o                         # the order check is not vacuous
        assert max(abs(j["amp_err"]) for j in judged) <= 0.05, o
        assert max(abs(j["phase_err_deg"]) for j in judged) <= 5.0, o
    # the fit points themselves are reproduced at least as well
    assert res.provenance["residuals"]["fit_points"]["nrmse_max"] <= 0.05


@pytest.mark.parametrize("speed, pedal", [(750, 0.1), (3000, 0.6), (6000, 1.0)])
def test_identified_combustion_pulse_is_the_true_one(identified, speed, pedal):
    """Sensor low-pass undone, mean and inertia taken off: what is left is the stand-in's gas torque pulse
    (noise-free, unfiltered) within noise and cycle-to-cycle variation."""
    res = identified[0]
    p = next(q for q in res.points if q.role == "fit" and q.misfire_cylinder == 0
             and round(q.speed_rpm) == speed and q.pedal == pedal)
    true = se.crank_torque(THETA, speed, pedal, include_inertia=False)
    true -= true.mean()
    assert np.sqrt(np.mean((p.combustion - true) ** 2)) / np.std(true) < 0.03


def test_sensor_bandwidth_is_undone_where_it_matters():
    """At 6000 rpm the 5 kHz sensor lags the 6th order by ~10 deg: with the compensation the identified
    phase is right, without it (bandwidth unknown) it is not, so the compensation is doing the work."""
    m = rig.synth_point(6000, 1.0)
    g_in = pipeline.engine_inertia_map()[0]
    true = se.crank_torque(THETA, 6000, 1.0, include_inertia=False)
    want = map_orders(true - true.mean(), (6,))[6][1]
    with_comp = identify.reduce_point(m, g_in)
    without = identify.reduce_point(replace(m, torque_sensor_bandwidth_hz=None), g_in)
    assert abs(map_orders(with_comp.combustion, (6,))[6][1] - want) < 1.0
    assert abs(map_orders(without.combustion, (6,))[6][1] - want) > 5.0


def test_misfire_maps_remove_each_cylinders_own_combustion(identified):
    res = identified[0]
    maps = res.maps
    assert maps.g_c_misfire.shape == (4, maps.g_c.shape[0], identify.N_POINTS)
    tdc = np.degrees(cylinder_phase_offsets_rad(4, (1, 3, 4, 2)))
    deg = np.degrees(THETA)
    k = identify.factors_at(maps, 3000, 0.6)
    normal = k @ maps.g_c
    for c in range(1, 5):
        removed = normal - k @ maps.g_c_misfire[c - 1]
        stroke = [removed[(deg - t) % 720 < 180].sum() for t in tdc]
        assert int(np.argmax(stroke)) == c - 1
        assert map_orders(k @ maps.g_c_misfire[c - 1], (0.5,))[0.5][0] > 0.1 * map_orders(normal, (2,))[2][0]
    # held-out misfire recordings (every cylinder, off the fit points) are reconstructed too
    assert len(res.misfire_held_out) == 4
    assert max(m["nrmse"] for m in res.misfire_held_out) <= 0.10


def test_cli_json_has_the_figures_and_writes_a_loadable_map_and_report(cli_json, identified):
    _, path, report = identified
    j = cli_json
    assert j["points_fit"] == len(rig.FIT_SPEEDS_RPM) * len(rig.FIT_PEDALS)
    assert j["points_held_out"] == len(rig.HELD_OUT)
    assert 0 < j["nrmse_held_out"]["mean"] <= j["nrmse_held_out"]["max"] <= 0.10
    for key in ("order_amplitude_error", "order_phase_error_deg"):
        assert set(j[key]) == {"2", "4", "6"} and all("max" in v for v in j[key].values())
    assert j["wall_time_s"] > 0
    m = load_etp_maps(path)
    assert m.provenance["generator"].startswith("til etp identify")
    assert len(m.provenance["inputs"]) == j["points_fit"] + j["points_held_out"] + j["points_misfire"]
    assert all(len(i["sha256"]) == 64 for i in m.provenance["inputs"])
    assert report.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_shipped_map_is_what_the_pipeline_identifies(identified):
    """maps/etp/etp_maps.json is reproducible: `make etp-maps` (same seeded campaign) gives the same maps."""
    res = identified[0]
    shipped = load_etp_maps(ETP_MAPS)
    assert shipped.provenance["generator"].startswith("til etp identify")
    np.testing.assert_allclose(shipped.g_c, res.maps.g_c, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(shipped.kc_table, res.maps.kc_table, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(shipped.g_c_misfire, res.maps.g_c_misfire, rtol=1e-5, atol=1e-5)


def _small_campaign(out, fmt="mf4", misfire_cyls=(1, 2, 3, 4)):
    pts = [p for p in rig.plan(speeds=(1000, 3000), pedals=(0.3, 0.9), held_out=((2000, 0.6),),
                               misfire=((2000, 0.6),), misfire_held_out=())
           if p[3] == 0 or p[3] in misfire_cyls]
    return rig.synth_campaign(out, fmt, rig.RigSettings(cycles=3), points=pts)


def test_csv_campaign_identifies_like_mf4(tmp_path):
    _small_campaign(tmp_path / "mf4")
    _small_campaign(tmp_path / "csv", "csv")
    a = pipeline.identify_directory(tmp_path / "mf4")
    b = pipeline.identify_directory(tmp_path / "csv")
    np.testing.assert_allclose(a.maps.kc_table, b.maps.kc_table, rtol=1e-3, atol=0.05)


def test_cylinders_without_misfire_data_are_rotated_from_a_recorded_one(tmp_path):
    _small_campaign(tmp_path, misfire_cyls=(1,))
    res = pipeline.identify_directory(tmp_path)
    notes = res.fit_summary["misfire_maps"]
    assert notes["1"] == "from 1 recording(s)" and "rotated from cylinder 1" in notes["3"]
    k = identify.factors_at(res.maps, 2000, 0.6)
    true = se.crank_torque(THETA, 2000, 0.6, misfire_cyl=3, include_inertia=False)
    rec = k @ res.maps.g_c_misfire[2]
    assert np.std(rec - (true - true.mean())) / np.std(true) < 0.05


def _cli(args, capsys):
    rc = cli.main(args)
    return rc, capsys.readouterr()



@pytest.mark.parametrize("defect, reason", [
    ("short", "engine cycles"),
    ("slow", "deg per sample"),
    ("gap", "gap of"),
])
def test_bad_recording_is_rejected_with_its_reason_and_nothing_is_written(tmp_path, capsys, defect, reason):
    _small_campaign(tmp_path / "data")
    m = rig.synth_point(2500, 0.5, settings=rig.RigSettings(cycles=3))
    if defect == "short":
        keep = m.theta_rad < m.theta_rad[0] + 1.5 * 4 * math.pi
        m = replace(m, time_s=m.time_s[keep], theta_rad=m.theta_rad[keep], torque_nm=m.torque_nm[keep],
                    speed_rpm=m.speed_rpm[keep])
    elif defect == "slow":
        s = slice(None, None, 20)  # 5 kHz
        m = replace(m, time_s=m.time_s[s], theta_rad=m.theta_rad[s], torque_nm=m.torque_nm[s],
                    speed_rpm=m.speed_rpm[s])
    else:
        keep = np.ones(m.time_s.size, bool)
        keep[5000:5100] = False
        m = replace(m, time_s=m.time_s[keep], theta_rad=m.theta_rad[keep], torque_nm=m.torque_nm[keep],
                    speed_rpm=m.speed_rpm[keep])
    bad = tmp_path / "data" / "bad_point.mf4"
    write_mf4(bad, m)
    with pytest.raises(MeasurementError, match=reason):
        load_measurement(bad)
    out = tmp_path / "maps.json"
    report = tmp_path / "r.png"
    rc, out_err = _cli(["etp", "identify", str(tmp_path / "data"), "--out", str(out), "--report", str(report)], capsys)
    assert rc == 2
    assert "bad_point.mf4" in out_err.err and reason in out_err.err
    assert not out.exists() and not report.exists() and not list(tmp_path.glob("*.tmp*"))
    # leaving it out on purpose works, and the provenance says what was left out
    rc, out_err = _cli(["etp", "identify", str(tmp_path / "data"), "--out", str(out), "--skip-bad"], capsys)
    assert rc == 0 and out.exists()
    assert any("bad_point.mf4" in r for r in load_etp_maps(out).provenance["rejected"])


def test_incomplete_grid_and_missing_misfire_data_are_errors(tmp_path, capsys):
    _small_campaign(tmp_path / "a")
    (tmp_path / "a" / "fit_3000rpm_p030.mf4").unlink()
    rc, out_err = _cli(["etp", "identify", str(tmp_path / "a"), "--out", str(tmp_path / "m.json")], capsys)
    assert rc == 2 and "missing: 3000 rpm/pedal 0.3" in out_err.err
    _small_campaign(tmp_path / "b", misfire_cyls=())
    rc, out_err = _cli(["etp", "identify", str(tmp_path / "b"), "--out", str(tmp_path / "m.json")], capsys)
    assert rc == 2 and "no misfire recordings" in out_err.err
    assert not (tmp_path / "m.json").exists()


def test_csv_writer_used_by_synth_round_trips_one_point(tmp_path):
    m = rig.synth_point(2000, 0.4, role="validate", settings=rig.RigSettings(cycles=2))
    write_csv(tmp_path / "p.csv", m)
    back = load_measurement(tmp_path / "p.csv")
    assert back.role == "validate" and back.torque_sensor_bandwidth_hz == 5000.0
    assert back.n_cycles >= 2 and abs(back.mean_speed_rpm - 2000) < 1
