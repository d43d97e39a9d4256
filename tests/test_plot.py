"""The run overview PNG (rt_worker.plot)."""

from dataclasses import replace

import matplotlib.image as mpimg
import numpy as np
import pytest

from rt_worker import scenario
from rt_worker.cycles import load_cycle
from rt_worker.plot import DPI, FIGSIZE_IN, plot_run, tolerance_band, zoom_window
from rt_worker.sim import simulate

PIXELS = (round(FIGSIZE_IN[1] * DPI), round(FIGSIZE_IN[0] * DPI))  # rows, columns


@pytest.fixture(scope="module")
def ftp_run():
    return simulate(scenario.load("ftp75"), duration_s=40)


def _check_png(path):
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = mpimg.imread(path)
    assert img.shape[:2] == PIXELS
    assert img[..., :3].std() > 0.05  # not a blank canvas
    assert (img[..., :3].mean(axis=2) < 0.3).mean() > 0.005  # dark pixels: lines and text were drawn


def test_plot_cycle_run(ftp_run, tmp_path):
    out = plot_run(ftp_run, tmp_path / "ftp.png")
    _check_png(out)


def test_plot_profile_run_without_cycle(tmp_path):
    res = simulate(scenario.load("coastdown"), duration_s=5)
    assert res.cycle is None
    _check_png(plot_run(res, tmp_path / "coastdown.png", zoom_s=2.0))


def test_plot_marks_violations(ftp_run, tmp_path):
    cyc = dict(ftp_run.summary["cycle"], violations=1, violation_time_s=5.0,
               violation_list=[{"start_s": 25.0, "end_s": 30.0, "kind": "above", "worst_excess_kmh": 1.0}])
    res = replace(ftp_run, summary=dict(ftp_run.summary, cycle=cyc))
    _check_png(plot_run(res, tmp_path / "violation.png"))


def test_tolerance_band_is_2_mph_around_the_window_extremes():
    cyc = load_cycle("ftp75")
    t, lo, hi = tolerance_band(cyc, 0.0, 60.0)
    tol = 2.0 * 0.44704 * 3.6
    for tq in (10.0, 25.0, 33.5):
        i = np.argmin(np.abs(t - tq))
        pts = cyc.speed_at(np.linspace(tq - 1.0, tq + 1.0, 201)) * 3.6
        assert hi[i] == pytest.approx(pts.max() + tol, abs=1e-9)
        assert lo[i] == pytest.approx(max(pts.min() - tol, 0.0), abs=1e-9)
    assert np.all(hi - lo >= np.where(lo > 0.0, 2.0 * tol, tol) - 1e-9)


def test_zoom_window_picks_a_hot_steady_engine(ftp_run):
    tr = ftp_run.trace
    a, b = zoom_window(tr, None)
    assert b - a == pytest.approx(0.1)
    i = np.searchsorted(tr["time_s"], a)
    assert tr["engine_speed_rpm"][i] > 1500.0 and tr["shift_phase"][i] == 0
    assert zoom_window(tr, 12.0) == pytest.approx((12.0, 12.1))
