import math
import re

import numpy as np
import pytest
from asammdf import MDF, Signal

from rt_worker.etp.measurement import (
    MAX_DEG_PER_SAMPLE,
    Measurement,
    MeasurementError,
    load_directory,
    load_measurement,
    write_csv,
    write_mf4,
)

FS_HZ = 100e3
RPM = 2000.0
THETA0_DEG = 347.0  # starts mid-cycle, so the file's angle wraps at 720 within the record


def signals(duration_s=0.31, fs_hz=FS_HZ, rpm=RPM, seed=0):
    """Crank-resolved torque as a rig records it: slight 2nd-order speed ripple, 2nd-order torque pulse."""
    t = np.arange(round(duration_s * fs_hz)) / fs_hz
    omega = rpm * math.pi / 30.0
    ripple_rad = 0.002
    theta = math.radians(THETA0_DEG) + omega * t + ripple_rad * np.sin(2.0 * omega * t)
    speed_rpm = (omega + 2.0 * omega * ripple_rad * np.cos(2.0 * omega * t)) * 30.0 / math.pi
    torque = 50.0 + 40.0 * np.sin(2.0 * theta) + np.random.default_rng(seed).normal(0.0, 0.5, t.size)
    return t, theta, torque, speed_rpm


def measurement(**kw):
    t, theta, torque, speed = signals()
    args = dict(source="synthetic", time_s=t, theta_rad=theta, torque_nm=torque, speed_rpm=speed, pedal=0.45)
    return Measurement(**(args | kw))


def write_raw(path, meta, cols):
    """A user's CSV, written at full precision; the columns are written in the dict's order."""
    with open(path, "w") as f:
        f.writelines(f"# {k}: {v}\n" for k, v in meta.items())
        f.write(",".join(cols) + "\n")
        np.savetxt(f, np.column_stack(list(cols.values())), fmt="%.12g", delimiter=",")
    return path


def good_raw(duration_s=0.31, fs_hz=FS_HZ):
    t, theta, torque, speed = signals(duration_s, fs_hz)
    cols = {"time_s": t, "crank_angle_deg": np.mod(np.degrees(theta), 720.0), "torque_nm": torque, "speed_rpm": speed}
    return {"pedal": "0.45"}, cols


def rejected(path, pattern):
    with pytest.raises(MeasurementError, match=pattern) as info:
        load_measurement(path)
    assert info.value.path == str(path)
    assert str(info.value) == f"{path}: {info.value.reason}"
    return info.value


def assert_same(loaded, m, *, theta_deg, torque_nm, speed_rpm):
    np.testing.assert_allclose(loaded.time_s, m.time_s, rtol=0, atol=1e-8)
    np.testing.assert_allclose(np.degrees(loaded.theta_rad), np.degrees(m.theta_rad), rtol=0, atol=theta_deg)
    np.testing.assert_allclose(loaded.torque_nm, m.torque_nm, rtol=0, atol=torque_nm)
    np.testing.assert_allclose(loaded.speed_rpm, m.speed_rpm, rtol=0, atol=speed_rpm)
    assert np.all(np.diff(loaded.theta_rad) > 0)
    for name in ("pedal", "role", "misfire_cylinder", "torque_sensor_bandwidth_hz", "extra"):
        assert getattr(loaded, name) == getattr(m, name), name
    for a in (loaded.time_s, loaded.theta_rad, loaded.torque_nm, loaded.speed_rpm):
        assert a.dtype == np.float64


META = dict(role="validate", misfire_cylinder=3, torque_sensor_bandwidth_hz=2500.0)


def test_csv_round_trip(tmp_path):
    m = measurement(extra={"engine": "EA888 #2", "operator": "a:b <c>"}, **META)
    path = tmp_path / "point.csv"
    write_csv(path, m)
    lines = path.read_text().splitlines()
    angle = np.loadtxt(lines[sum(line.startswith("#") for line in lines) + 1 :], delimiter=",", usecols=1)
    assert angle.max() < 720.0 and np.any(np.diff(angle) < -700.0)  # the file holds the wrapped angle
    loaded = load_measurement(path)
    assert loaded.source == str(path)
    assert_same(loaded, m, theta_deg=1e-4, torque_nm=5e-4, speed_rpm=5e-3)
    assert loaded.sample_rate_hz == pytest.approx(FS_HZ)
    assert loaded.mean_speed_rpm == pytest.approx(RPM, rel=1e-3)
    assert loaded.n_cycles == 5  # 0.31 s at 2000 rpm = 5.17 cycles


def test_mf4_round_trip(tmp_path):
    m = measurement(extra={"note": 'quotes " and <xml> & such'}, **META)
    path = tmp_path / "point.mf4"
    write_mf4(path, m)
    with MDF(path) as mdf:  # stored as asammdf does it: float32 channels, float64 master, XML-wrapped comment
        assert mdf.get("torque_nm").samples.dtype == np.float32
        assert mdf.get("torque_nm").timestamps.dtype == np.float64
        assert mdf.get("crank_angle_deg").samples.max() < 720.0
        assert mdf.header.comment.startswith("<HDcomment>")
    loaded = load_measurement(path)
    assert_same(loaded, m, theta_deg=1e-4, torque_nm=1e-4, speed_rpm=1e-3)


def test_mf4_upper_case_suffix_is_written_where_asked(tmp_path):
    path = tmp_path / "POINT.MF4"
    write_mf4(path, measurement())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["POINT.MF4"]  # asammdf alone would write POINT.mf4
    assert load_measurement(path).pedal == 0.45


def test_mf4_written_by_the_user_with_bare_names_and_unit_fields(tmp_path):
    t, theta, torque, speed = signals()
    path = tmp_path / "user.mf4"
    mdf = MDF(version="4.10")
    mdf.append(
        [
            Signal(np.mod(theta, 4 * math.pi), t, name="Crank_Angle", unit="rad"),
            Signal(torque, t, name="torque", unit="N·m"),
            Signal(speed * math.pi / 30, t, name="speed", unit="rad/s"),
            Signal(np.full(t.size, 0.3), t, name="pedal"),
        ]
    )
    mdf.header.comment = '{"role": "validate", "test_bench": 4}'
    mdf.save(path)
    mdf.close()
    loaded = load_measurement(path)
    np.testing.assert_allclose(loaded.theta_rad, theta, atol=1e-9)
    np.testing.assert_allclose(loaded.speed_rpm, speed, atol=1e-6)
    assert (loaded.pedal, loaded.role, loaded.extra) == (pytest.approx(0.3), "validate", {"test_bench": "4"})


def test_crank_angle_offset_applied(tmp_path):
    meta, cols = good_raw()
    cols["crank_angle_deg"] = np.mod(cols["crank_angle_deg"] - 30.0, 720.0)  # sensor zero 30 deg after TDC 1
    loaded = load_measurement(write_raw(tmp_path / "a.csv", meta | {"crank_angle_offset_deg": "30"}, cols))
    np.testing.assert_allclose(loaded.theta_rad, signals()[1], atol=1e-9)
    assert "crank_angle_offset_deg" not in loaded.extra


def test_unwrapped_angle_in_rad_is_taken_as_is_and_starts_in_the_first_cycle(tmp_path):
    meta, cols = good_raw()
    theta = signals()[1]
    del cols["crank_angle_deg"]
    cols["crank_angle_rad"] = theta + 3 * 4 * math.pi  # already unwrapped, three cycles further on
    loaded = load_measurement(write_raw(tmp_path / "a.csv", meta, cols))
    np.testing.assert_allclose(loaded.theta_rad, theta, atol=1e-9)


def test_encoder_count_gives_the_same_theta(tmp_path):
    meta, cols = good_raw()
    theta = signals()[1]
    del cols["crank_angle_deg"]
    cols["encoder_count"] = np.degrees(theta) / 360.0 * 3600
    loaded = load_measurement(write_raw(tmp_path / "a.csv", meta | {"pulses_per_rev": "3600"}, cols))
    np.testing.assert_allclose(loaded.theta_rad, theta, atol=1e-9)
    assert "pulses_per_rev" not in loaded.extra


def test_quantized_encoder_count_is_interpolated(tmp_path):
    # 1 count per degree ticks every ~8 samples at 2000 rpm and 100 kHz
    meta, cols = good_raw()
    t, theta = cols["time_s"], signals()[1]
    del cols["crank_angle_deg"]
    cols["encoder_count"] = np.floor(np.degrees(theta))
    loaded = load_measurement(write_raw(tmp_path / "a.csv", meta | {"pulses_per_rev": "360"}, cols))
    assert np.all(np.diff(loaded.theta_rad) > 0)
    assert t.size - 20 < loaded.time_s.size < t.size  # only the samples outside the first and last tick go
    true_deg = np.degrees(np.interp(loaded.time_s, t, theta))
    # tick time known to half a sample: 0.06 deg at 2000 rpm (the raw count is up to 1 deg off)
    assert np.max(np.abs(np.degrees(loaded.theta_rad) - true_deg)) < 0.07


def test_speed_derived_from_the_angle_when_absent(tmp_path):
    meta, cols = good_raw()
    speed = cols.pop("speed_rpm")
    loaded = load_measurement(write_raw(tmp_path / "a.csv", meta, cols))
    np.testing.assert_allclose(loaded.speed_rpm, speed, atol=0.01)


def test_speed_rad_s_pedal_pct_and_case_insensitive_names(tmp_path):
    meta, cols = good_raw()
    speed = cols.pop("speed_rpm")
    cols = {name.upper(): v for name, v in cols.items()} | {"Speed_Rad_S": speed * math.pi / 30}
    loaded = load_measurement(write_raw(tmp_path / "a.CSV", {"Pedal_Pct": "45", "ROLE": "Validate"}, cols))
    assert (loaded.pedal, loaded.role) == (pytest.approx(0.45), "validate")
    np.testing.assert_allclose(loaded.speed_rpm, speed, atol=1e-6)


def test_pedal_column(tmp_path):
    _, cols = good_raw()
    cols["pedal"] = np.full(cols["time_s"].size, 0.62)
    assert load_measurement(write_raw(tmp_path / "a.csv", {}, cols)).pedal == pytest.approx(0.62)


def _set(name, values):
    def edit(meta, cols):
        cols[name] = values(cols)

    return edit


def _drop(name):
    return lambda meta, cols: cols.pop(name)


def _meta(**kw):
    return lambda meta, cols: meta.update(kw)


def _at(name, index, value):
    def edit(meta, cols):
        cols[name] = cols[name].copy()
        cols[name][index] = value

    return edit


def _encoder_without_ppr(meta, cols):
    cols["encoder_count"] = np.unwrap(cols.pop("crank_angle_deg"), period=720.0)


def _time_gap(meta, cols):
    for name in cols:  # 5 samples lost at 0.1 s
        cols[name] = np.delete(cols[name], np.s_[10000:10005])


def _pedal_twice(meta, cols):
    meta["pedal_pct"] = "45"


REJECTIONS = [
    ("missing_time", _drop("time_s"), "no time_s column"),
    ("missing_torque", _drop("torque_nm"), "no torque_nm column"),
    ("no_angle", _drop("crank_angle_deg"), "no crank angle: need crank_angle_deg, crank_angle_rad or encoder_count"),
    ("encoder_no_ppr", _encoder_without_ppr, "encoder_count needs metadata pulses_per_rev"),
    ("ppr_zero", _meta(pulses_per_rev="0"), "pulses_per_rev = 0 must be positive"),
    (
        "nan_torque",
        _at("torque_nm", 1234, np.nan),
        r"non-finite value nan in torque_nm at index 1234 \(t = 0.01234 s\)",
    ),
    ("inf_time", _at("time_s", 7, np.inf), "non-finite value inf in time_s at index 7"),
    ("time_back", _at("time_s", 500, 0.004), r"time not strictly increasing at index 500 \(t = 0.00499 s"),
    ("gap", _time_gap, r"gap of 0.06 ms at t = 0.09999 s"),
    ("wrap_360", _set("crank_angle_deg", lambda c: np.mod(c["crank_angle_deg"], 360.0)), "wraps at 360 deg"),
    ("backwards", _at("crank_angle_deg", 3000, 100.0), "crank angle decreases by .* deg at t = 0.03001 s: engine"),
    ("stalled", _set("crank_angle_deg", lambda c: np.full(c["time_s"].size, 5.0)), "does not advance"),
    ("pedal_missing", _meta(pedal=None), "no pedal: need metadata pedal"),
    ("pedal_range", _meta(pedal="45"), r"pedal = 45 outside 0..1 \(a percentage goes in pedal_pct\)"),
    ("pedal_pct_range", _meta(pedal=None, pedal_pct="150"), "pedal_pct = 150 outside 0..100"),
    ("pedal_twice", _pedal_twice, r"pedal given more than once \(pedal, pedal_pct\)"),
    ("pedal_varies", _set("pedal", lambda c: np.linspace(0.2, 0.3, c["time_s"].size)), "pedal column varies"),
    ("pedal_text", _meta(pedal="half"), "pedal = 'half' is not a number"),
    ("role", _meta(role="train"), "role 'train' must be fit or validate"),
    ("misfire_negative", _meta(misfire_cylinder="-1"), "misfire_cylinder = -1 must be 0"),
    ("misfire_text", _meta(misfire_cylinder="2.5"), "misfire_cylinder = '2.5' is not an integer"),
    ("bandwidth", _meta(torque_sensor_bandwidth_hz="0"), "torque_sensor_bandwidth_hz = 0.0 must be positive"),
    (
        "speed_units",
        _set("speed_rpm", lambda c: c["speed_rpm"] * math.pi / 30),
        r"speed_rpm mean 209.4 disagrees with the crank angle's 2000 rpm: wrong units\?",
    ),
    ("speed_zero", _at("speed_rpm", 2000, 0.0), r"speed_rpm not positive \(0\) at t = 0.02 s: engine not running"),
]


@pytest.mark.parametrize("edit, reason", [r[1:] for r in REJECTIONS], ids=[r[0] for r in REJECTIONS])
def test_rejects(tmp_path, edit, reason):
    meta, cols = good_raw()
    edit(meta, cols)
    meta = {k: v for k, v in meta.items() if v is not None}
    rejected(write_raw(tmp_path / "bad.csv", meta, cols), reason)


def test_rejects_low_sample_rate(tmp_path):
    meta, cols = good_raw(fs_hz=5e3)  # 2000 rpm = 12000 deg/s: 2.4 deg per sample
    e = rejected(write_raw(tmp_path / "a.csv", meta, cols), "sample rate 5000 Hz too low for 2000 rpm: 2.40 crank deg")
    assert f"need <= {MAX_DEG_PER_SAMPLE}" in e.reason and "6000 Hz" in e.reason


def test_rejects_fewer_than_two_cycles(tmp_path):
    meta, cols = good_raw(duration_s=0.1)
    rejected(write_raw(tmp_path / "a.csv", meta, cols), r"only 1.67 engine cycles \(720 deg each\) recorded")


def test_rejects_unknown_suffix_missing_file_and_unreadable_files(tmp_path):
    rejected(tmp_path / "a.txt", "unknown file type '.txt': need .csv or .mf4")
    rejected(tmp_path / "missing.csv", "file not found")
    (tmp_path / "binary.csv").write_bytes(b"\xff\xfe\x00\x81" * 100)
    rejected(tmp_path / "binary.csv", "not a text file")
    (tmp_path / "garbage.mf4").write_bytes(b"not an mdf file" * 10)
    rejected(tmp_path / "garbage.mf4", "not a readable MF4 file")


@pytest.mark.parametrize(
    "text, reason",
    [
        ("# pedal: 0.5\ntime_s,crank_angle_deg,torque_nm\n0,0,1\n1e-5,0.1,abc\n", "line 4: 'abc' in column torque_nm"),
        ("time_s,crank_angle_deg,torque_nm\n0,0,1\n\n1e-5,0.1\n", "line 4: 2 values, but the header has 3 columns"),
        ("# pedal: 0.5\n# only metadata\n", "no header row"),
        ("time_s,crank_angle_deg,torque_nm\n\n", "no data rows"),
        ("time_s;crank_angle_deg;torque_nm\n0;0;1\n", "header row 'time_s;crank_angle_deg;torque_nm' is not comma"),
        ("time_s,torque_nm,TORQUE_NM\n0,1,1\n", "column torque_nm appears more than once"),
    ],
    ids=["bad_number", "short_row", "no_header", "no_rows", "semicolons", "duplicate_column"],
)
def test_rejects_csv_parse_errors(tmp_path, text, reason):
    (tmp_path / "a.csv").write_text(text)
    rejected(tmp_path / "a.csv", reason)


def _user_mf4(path, channels, comment='{"pedal": 0.5}'):
    mdf = MDF(version="4.10")
    for ch in channels:
        mdf.append([ch])  # one data group each, so each keeps its own time raster
    mdf.header.comment = comment
    mdf.save(path)
    mdf.close()
    return path


def test_rejects_mf4_defects(tmp_path):
    t, theta, torque, _ = signals()
    angle = Signal(np.degrees(theta), t, name="crank_angle_deg")
    rejected(_user_mf4(tmp_path / "a.mf4", [angle]), "no torque channel: need torque_nm")
    kilo = Signal(torque / 1e3, t, name="torque", unit="kNm")
    rejected(_user_mf4(tmp_path / "b.mf4", [angle, kilo]), "channel torque has unit 'kNm': need Nm")
    slow = Signal(torque[::2], t[::2], name="torque_nm")
    rejected(_user_mf4(tmp_path / "c.mf4", [angle, slow]), "channel crank_angle_deg is not on the torque channel's")
    ok = Signal(torque, t, name="torque_nm")
    rejected(_user_mf4(tmp_path / "d.mf4", [angle, ok], comment="{pedal: 0.5}"), "header comment is not valid JSON")
    rejected(_user_mf4(tmp_path / "e.mf4", [angle, ok], comment="rig 3, operator A"), "no pedal")
    text = Signal(np.array([b"n/a"] * t.size), t, name="torque_nm", encoding="utf-8")
    rejected(_user_mf4(tmp_path / "f.mf4", [angle, text]), "channel torque_nm is not numeric")


def test_load_directory(tmp_path):
    write_mf4(tmp_path / "b_good.mf4", measurement())
    write_csv(tmp_path / "a_good.csv", measurement(role="validate"))
    meta, cols = good_raw()
    del cols["torque_nm"]
    write_raw(tmp_path / "c_bad.CSV", meta, cols)
    (tmp_path / "notes.txt").write_text("not a measurement")
    (tmp_path / "d_dir.csv").mkdir()
    good, bad = load_directory(tmp_path)
    assert [m.source for m in good] == [str(tmp_path / "a_good.csv"), str(tmp_path / "b_good.mf4")]
    assert [m.role for m in good] == ["validate", "fit"]
    assert [(e.path, e.reason) for e in bad] == [(str(tmp_path / "c_bad.CSV"), "no torque_nm column")]


def test_load_directory_missing_or_empty(tmp_path):
    with pytest.raises(MeasurementError, match=re.escape(f"{tmp_path / 'nope'}: directory not found")):
        load_directory(tmp_path / "nope")
    (tmp_path / "readme.txt").write_text("")
    with pytest.raises(MeasurementError, match="no .csv or .mf4 files"):
        load_directory(tmp_path)


def test_error_pickles_for_process_pools():
    import pickle

    e = pickle.loads(pickle.dumps(MeasurementError("x.csv", "no time_s column")))
    assert (e.path, e.reason, str(e)) == ("x.csv", "no time_s column", "x.csv: no time_s column")
