"""Drive-cycle library and CSV import (rt_worker.cycles)."""

import numpy as np
import pytest

from rt_worker.cycles import LIBRARY, CycleError, DriveCycle, import_csv, load_cycle


def test_ftp75_shape_and_distance():
    c = load_cycle("ftp75")
    assert c.time_s.size == 1875
    assert c.duration_s == 1874.0
    assert np.trapezoid(c.speed_mps, c.time_s) / 1000 == pytest.approx(17.77, abs=0.005)
    assert c.distance_m == pytest.approx(17769, abs=5)
    assert c.speed_mps.max() * 3.6 == pytest.approx(91.2, abs=0.1)


def test_ftp75_is_udds_then_first_505_s_again():
    ftp, udds = load_cycle("ftp75"), load_cycle("udds")
    np.testing.assert_allclose(ftp.speed_mps[:1370], udds.speed_mps, atol=5e-4)  # mph rounding
    np.testing.assert_allclose(ftp.speed_mps[1369:], udds.speed_mps[:506], atol=5e-4)


@pytest.mark.parametrize(
    "name,duration_s,distance_km",
    [
        ("ftp75", 1874, 17.769),
        ("udds", 1369, 11.990),
        ("hwfet", 765, 16.507),
        ("nedc", 1179, 11.022),
        ("wltc3a", 1800, 23.194),
    ],
)
def test_every_library_cycle_loads(name, duration_s, distance_km):
    c = load_cycle(name)
    assert name in LIBRARY and c.name == name
    assert c.duration_s == duration_s
    assert np.all(np.diff(c.time_s) == 1.0) and np.all(c.speed_mps >= 0)
    assert c.distance_m / 1000 == pytest.approx(distance_km, abs=0.001)
    assert c.speed_mps[0] == 0 and c.speed_mps[-1] == 0


def test_speed_at_interpolates_and_is_zero_after_end():
    c = DriveCycle("x", np.array([0.0, 10.0]), np.array([0.0, 10.0]), "test")
    assert c.speed_at(2.5) == pytest.approx(2.5)
    np.testing.assert_allclose(c.speed_at(np.array([5.0, 10.0, 10.5, 99.0])), [5.0, 10.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        DriveCycle("x", np.array([0.0, 0.0]), np.array([0.0, 1.0]))
    with pytest.raises(ValueError):
        c.time_s[0] = 1.0  # frozen arrays


@pytest.mark.parametrize(
    "text,unit",
    [
        ("time_s,speed_kmh\n0,0\n1,36\n2,72\n", None),
        ("t_s,speed_mps\n0,0\n1,10\n2,20\n", None),
        ("time;speed_mph\n0;0\n1;22.369362920544\n2;44.738725841088\n", None),
        ("time_s\tspeed\n0\t0\n1\t36\n2\t72\n", "km/h"),
        ("time_s,speed\n0,0\n1,10\n2,20\n", "mps"),
        ("\ufeffcycSecs,cycMps,cycGrade,cycRoadType\r\n0,0,0,0\r\n1,10,0,0\r\n2,20,0,0", None),
    ],
)
def test_import_units_give_same_mps(text, unit):
    c = import_csv(text, speed_unit=unit)
    np.testing.assert_allclose(c.speed_mps, [0.0, 10.0, 20.0], rtol=1e-12)
    np.testing.assert_array_equal(c.time_s, [0.0, 1.0, 2.0])


def test_import_from_file_and_load_by_path(tmp_path):
    p = tmp_path / "mine.csv"
    p.write_text("# my cycle\ntime_s,speed_kmh\n0,0\n\n1,3.6\n", encoding="utf-8")
    c = load_cycle(p)
    assert c.name == "mine" and str(p) in c.source
    np.testing.assert_allclose(c.speed_mps, [0.0, 1.0])


@pytest.mark.parametrize(
    "text,unit,line,words",
    [
        ("time_s,speed_kmh\n0,0\n1,5\n1,6\n", None, 4, "not after"),
        ("time_s,speed_kmh\n0,0\n2,5\n1,6\n", None, 4, "not after"),
        ("time_s,speed_kmh\n0,0\n1,nan\n", None, 3, "not finite"),
        ("time_s,speed_kmh\n0,0\n1,abc\n", None, 3, "not a number"),
        ("time_s,speed_kmh\n0,0\n1,-1\n", None, 3, "negative"),
        ("time_s,speed_kmh\n0,0\n", None, 2, "at least 2"),
        ("time_s,speed\n0,0\n1,1\n", "furlong/fortnight", 1, "unknown speed unit"),
        ("time_s,speed\n0,0\n1,1\n", None, 1, "needs speed_unit"),
        ("time_s,velocity\n0,0\n1,1\n", None, 1, "no speed column"),
        ("seconds,speed_kmh\n0,0\n1,1\n", None, 1, "no time column"),
        ("time_s,speed_kmh\n0,0\n1\n", None, 3, "columns"),
        ("time_s,speed_kmh\n5,0\n6,1\n", None, 2, "start at 0"),
        ("time_s,speed_kmh\n0,0\n1,1\n", "mph", 1, "speed_unit"),
    ],
)
def test_bad_files_are_rejected_with_line_number(tmp_path, text, unit, line, words):
    p = tmp_path / "bad.csv"
    p.write_text(text, encoding="utf-8")
    with pytest.raises(CycleError) as e:
        import_csv(p, speed_unit=unit)
    msg = str(e.value)
    assert "bad.csv" in msg and f"line {line}:" in msg and words in msg
    assert isinstance(e.value, ValueError)


def test_unknown_cycle_name():
    with pytest.raises(CycleError, match="no such library cycle"):
        load_cycle("ftp76")
