"""fit_mode on synthetic damped sinusoids with noise, an offset, a slow drift and a firing-order pulse:
the known zeta and f must come back (tolerances stated per test)."""

import math

import numpy as np
import pytest

from rt_worker.analysis.damping import bandpass, fit_mode, log_decrement

DT = 1.0 / 400.0


def _mode(zeta, f_hz, dur_s, amp=100.0, noise=2.0, seed=0, t0=3.0):
    """A shuffle-like segment: mode + settled value 350 + drift 20/s + white noise + a 41 Hz pulse."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, dur_s, DT)
    wn = 2.0 * math.pi * f_hz
    wd = wn * math.sqrt(1.0 - zeta * zeta)
    y = (amp * np.exp(-zeta * wn * t) * np.cos(wd * t + 0.7) + 350.0 + 20.0 * t
         + rng.normal(0.0, noise, t.size) + 5.0 * np.sin(2.0 * math.pi * 41.0 * t))
    return t + t0, y


def _dur(zeta, f_hz):
    # long enough to see the decay (about 4 time constants), at most 4 s, at least 1.5 s
    return min(4.0, max(1.5, 4.0 / (abs(zeta) * 2.0 * math.pi * f_hz)))


@pytest.mark.parametrize("f_hz", [3.0, 4.5, 6.0])
@pytest.mark.parametrize("zeta", [0.0005, 0.003, 0.03, 0.1, 0.2])
def test_recovers_zeta_and_f(zeta, f_hz):
    fit = fit_mode(*_mode(zeta, f_hz, _dur(zeta, f_hz), seed=int(zeta * 1e4 + f_hz)))
    # stated tolerance: 5 % of zeta or 2e-4 absolute, whichever is larger; f within 0.5 %
    assert fit.zeta == pytest.approx(zeta, rel=0.05, abs=2e-4)
    assert fit.f_hz == pytest.approx(f_hz, rel=0.005)
    assert fit.amplitude == pytest.approx(100.0, rel=0.05)
    assert fit.r2 > 0.9


@pytest.mark.parametrize("zeta", [0.003, 0.03, 0.1])
def test_log_decrement_cross_check(zeta):
    fit = fit_mode(*_mode(zeta, 4.5, _dur(zeta, 4.5), seed=7))
    # the peak-based estimate is coarser: 15 % or 5e-4
    assert fit.zeta_logdec == pytest.approx(zeta, rel=0.15, abs=5e-4)


def test_a_decade_off_is_told_apart():
    """0.03 must not come back as 0.003 (nor 0.3): the figures issue 13 compares are a decade apart."""
    a = fit_mode(*_mode(0.03, 4.7, 3.0, seed=1))
    b = fit_mode(*_mode(0.003, 4.7, 3.0, seed=1))
    assert 0.027 < a.zeta < 0.033
    assert 0.0025 < b.zeta < 0.0035


def test_growing_oscillation_gives_negative_zeta():
    fit = fit_mode(*_mode(-0.003, 4.7, 3.0, seed=2))
    assert fit.zeta == pytest.approx(-0.003, abs=2e-4)
    assert fit.zeta_logdec < 0.0


def test_pure_noise_fits_badly():
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 3.0, DT)
    fit = fit_mode(t, 350.0 + rng.normal(0.0, 2.0, t.size))
    assert fit.r2 < 0.2   # the quality figure says there is no mode to trust


def test_mode_outside_band_is_not_taken():
    """A 41 Hz pulse much larger than the mode: the fit still finds the in-band mode."""
    t, y = _mode(0.03, 4.7, 3.0, seed=4)
    y = y + 200.0 * np.sin(2.0 * math.pi * 41.0 * (t - t[0]))
    fit = fit_mode(t, y)
    assert fit.f_hz == pytest.approx(4.7, rel=0.01)
    assert fit.zeta == pytest.approx(0.03, rel=0.1)


def test_bandpass_removes_offset_and_drift():
    t = np.arange(0.0, 4.0, DT)
    yb = bandpass(350.0 + 20.0 * t, DT)
    assert np.max(np.abs(yb[400:-400])) < 1.0


def test_log_decrement_needs_peaks():
    assert math.isnan(log_decrement(np.zeros(1000), DT))


def test_rejects_non_uniform_time():
    t = np.cumsum(np.random.default_rng(5).uniform(0.5, 1.5, 400)) * DT
    with pytest.raises(ValueError, match="uniform"):
        fit_mode(t, np.sin(t))
