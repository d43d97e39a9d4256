import math

import numpy as np
import pytest

from rt_worker.analysis.orders import map_orders, order_spectrum
from rt_worker.etp import standin_engine as cs
from rt_worker.model.torque_pulse import inertia_map

FULL_LOAD = {1000: 170, 2000: 210, 3000: 220, 4000: 228, 4900: 233, 5500: 225, 6000: 215, 6500: 200}
THETA = np.arange(7200) * (4 * math.pi / 7200)


@pytest.mark.parametrize("speed", [2000, 3000, 4000, 4900, 6000])
def test_full_pedal_mean_gas_torque_follows_full_load_curve(speed):
    t = cs.mean_gas_torque(speed, 1.0)
    assert 200.0 <= t <= 235.0
    assert t == pytest.approx(FULL_LOAD[speed], abs=1.0)


def test_closed_pedal_is_near_zero_or_negative_and_torque_rises_with_pedal():
    assert -30.0 < cs.mean_gas_torque(2000, 0.0) <= 0.0
    means = [cs.mean_gas_torque(3000, p) for p in (0.0, 0.2, 0.5, 0.8, 1.0)]
    assert np.all(np.diff(means) > 0)


def test_cylinder_pressure_plausible():
    psi, p_fired = cs.cylinder_pressure(2000, 1.0)
    _, p_mot = cs.cylinder_pressure(2000, 1.0, fired=False)
    assert 12e5 < p_mot.max() < 25e5 and abs(psi[p_mot.argmax()]) < 1.0  # motored peak at TDC
    assert 35e5 < p_fired.max() < 90e5 and 5.0 < psi[p_fired.argmax()] < 25.0
    assert np.all(np.isfinite(p_fired)) and p_fired.min() > 0


def test_inertia_part_equals_inertia_map():
    p = cs.DEFAULT_PARAMS
    th = np.arange(720) * (4 * math.pi / 720)
    omega = 3000 * math.pi / 30
    inertia = cs.crank_torque(th, 3000, 0.5) - cs.crank_torque(th, 3000, 0.5, include_inertia=False)
    g = inertia_map(p.bore_m, p.stroke_m, p.conrod_m, p.m_rec_kg, p.n_cyl, p.firing_order)
    np.testing.assert_allclose(inertia, g * omega**2, atol=1e-8)


def test_misfire_removes_a_quarter_of_the_work_and_adds_half_order():
    normal = cs.crank_torque(THETA, 3000, 1.0, include_inertia=False)
    mis = cs.crank_torque(THETA, 3000, 1.0, misfire_cyl=3, include_inertia=False)
    assert mis.mean() < normal.mean() - 0.2 * 220
    o_n, o_m = map_orders(normal, (0.5, 2)), map_orders(mis, (0.5, 2))
    assert o_n[0.5][0] < 1e-6 * o_n[2.0][0]
    assert o_m[0.5][0] > 0.2 * o_m[2.0][0]


def test_variation_and_noise_deterministic_and_chunk_invariant():
    t, th = cs.crank_angle_trace(3000, 0.2, rate_hz=100e3)
    kw = dict(cov_q=0.03, sigma_phase_deg=1.5, seed=42)
    a = cs.crank_torque(th, 3000, 0.6, noise_nm=2.0, **kw)
    b = cs.crank_torque(th, 3000, 0.6, noise_nm=2.0, **kw)
    np.testing.assert_array_equal(a, b)
    c = cs.crank_torque(th, 3000, 0.6, noise_nm=2.0, cov_q=0.03, sigma_phase_deg=1.5, seed=43)
    assert not np.allclose(a, c)
    # cycle-to-cycle variation is keyed on the absolute cycle number: chunks agree with the whole
    whole = cs.crank_torque(th, 3000, 0.6, **kw)
    half = th.size // 2
    parts = np.concatenate(
        [cs.crank_torque(th[:half], 3000, 0.6, **kw), cs.crank_torque(th[half:], 3000, 0.6, **kw)]
    )
    np.testing.assert_allclose(whole, parts, atol=1e-9)
    # variation actually varies cycles: 0.5 order appears from cylinder imbalance per cycle
    steady = cs.crank_torque(th, 3000, 0.6)
    d = whole - steady
    assert np.std(d) > 1.0
    n_cyc = 4000  # samples per 720 deg at 3000 rpm and 100 kHz: consecutive cycles must differ
    assert np.std(d[n_cyc : 2 * n_cyc] - d[2 * n_cyc : 3 * n_cyc]) > 0.5 * np.std(d)
    assert order_spectrum(th, whole, (0.5,))[0.5][0] > order_spectrum(th, steady, (0.5,))[0.5][0]


@pytest.mark.parametrize("speed", [1000, 2000, 4000, 6000])
def test_calibrated_heat_release_is_a_plausible_share_of_the_fuel_energy(speed):
    assert 0.55 < cs.heat_release_over_fuel_energy(speed) < 1.0
