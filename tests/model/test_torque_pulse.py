import json
import math

import numpy as np
import pytest

from rt_worker.analysis.orders import map_orders
from rt_worker.model.torque_pulse import (
    EtpMaps,
    combustion_pulse,
    cylinder_phase_offsets_rad,
    inertia_map,
    kc_lookup,
    load_etp_maps,
    map_value,
    save_etp_maps,
    slider_crank,
)

BORE, STROKE, CONROD, M_REC = 0.088, 0.098, 0.150, 0.6
R = STROKE / 2
LAM = R / CONROD


def test_slider_crank_derivatives_match_finite_differences():
    th = np.linspace(-7, 7, 2001)
    h = 1e-5
    x, dx, d2x = slider_crank(th, STROKE, CONROD)
    xp, _, _ = slider_crank(th + h, STROKE, CONROD)
    xm, _, _ = slider_crank(th - h, STROKE, CONROD)
    np.testing.assert_allclose(dx, (xp - xm) / (2 * h), atol=1e-8)
    np.testing.assert_allclose(d2x, (xp - 2 * x + xm) / h**2, atol=2e-5)
    assert x.min() >= -1e-15 and x.max() <= STROKE + 1e-15
    np.testing.assert_allclose(
        slider_crank(np.array([0.0, math.pi]), STROKE, CONROD)[0], [0, STROKE], atol=1e-15
    )


def test_phase_offsets_follow_firing_order():
    np.testing.assert_allclose(np.degrees(cylinder_phase_offsets_rad(4, (1, 3, 4, 2))), [0, 540, 180, 360])
    with pytest.raises(ValueError):
        cylinder_phase_offsets_rad(4, (1, 2, 3, 3))


def test_inertia_map_orders_match_analytic_series():
    g = inertia_map(BORE, STROKE, CONROD, M_REC)
    assert g.shape == (720,)
    assert abs(g.mean()) < 1e-9 * np.abs(g).max()
    orders = map_orders(g, (0.5, 1, 2, 3, 4))
    # x/r = const - cos - B2 cos 2th + B4 cos 4th; the 2nd order of x'x'' is 1/2 + 8 B2 B4 (~lam^4/32)
    b2, b4 = LAM / 4 + LAM**3 / 16, LAM**3 / 64
    a2 = 4 * M_REC * R**2 * (0.5 + 8 * b2 * b4)
    assert orders[2.0][0] == pytest.approx(a2, rel=2e-3)
    assert orders[2.0][0] == pytest.approx(2 * M_REC * R**2, rel=0.03)
    assert orders[2.0][1] == pytest.approx(90.0, abs=0.5)  # -sin(2 th) = cos(2 th + 90 deg)
    # 4th order: 4 cylinders x 4 B2^2 (leading lam^2 term), smaller than the 2nd by ~lam^2/2
    assert orders[4.0][0] == pytest.approx(4 * M_REC * R**2 * 4 * b2**2, rel=0.1)
    for o in (0.5, 1.0, 3.0):  # odd and half orders cancel in an evenly fired inline-4
        assert orders[o][0] < 1e-9


def test_single_cylinder_inertia_has_first_order():
    g = inertia_map(BORE, STROKE, CONROD, M_REC, n_cyl=1, firing_order=(1,))
    # single cylinder: x'x'' = r^2 [1/2 sin 2th + lam/4 (3 sin 3th - sin th) + ...], first order lam/4
    assert map_orders(g, (1,))[1.0][0] == pytest.approx(M_REC * R**2 * LAM / 4, rel=0.05)


def test_map_value_interpolates_and_is_periodic():
    table = np.arange(720.0)
    step = 4 * math.pi / 720
    assert map_value(table, 10.5 * step) == pytest.approx(10.5)
    assert map_value(table, 719.5 * step) == pytest.approx(359.5)  # wraps to table[0]
    for k in (-3, -1, 1, 1000):
        assert map_value(table, 10.25 * step + k * 4 * math.pi) == pytest.approx(10.25, abs=1e-6)
    assert map_value(table, -1e-17) == pytest.approx(0.0, abs=1e-6)
    assert map_value(table, -0.5 * step) == pytest.approx(359.5)


def test_combustion_pulse_sums_the_basis_maps_with_their_factors():
    th = np.arange(720) * 4 * math.pi / 720
    g_c = np.stack([np.cos(2 * th), np.sin(4 * th)])
    setp = np.array([9.0, 9.0, 50.0, -20.0, 9.0])  # factors at slots 2, 3; the rest must not be read
    got = combustion_pulse(0.3, setp, 2, g_c)
    assert got == pytest.approx(50.0 * math.cos(0.6) - 20.0 * math.sin(1.2), abs=0.01)  # 1-deg linear interp


def test_kc_lookup_bilinear_and_clamped():
    sp = np.array([1000.0, 2000.0, 4000.0])
    pe = np.array([0.0, 0.5, 1.0])
    tab = sp[:, None] * 0.01 + pe[None, :] * 100.0  # bilinear surface is reproduced exactly
    assert kc_lookup(1500.0, 0.25, sp, pe, tab) == pytest.approx(15.0 + 25.0)
    assert kc_lookup(3000.0, 0.75, sp, pe, tab) == pytest.approx(30.0 + 75.0)
    assert kc_lookup(2000.0, 0.5, sp, pe, tab) == pytest.approx(70.0)
    assert kc_lookup(100.0, -1.0, sp, pe, tab) == pytest.approx(tab[0, 0])
    assert kc_lookup(9000.0, 2.0, sp, pe, tab) == pytest.approx(tab[-1, -1])


def _maps():
    th = np.arange(720) * 4 * math.pi / 720
    g = np.stack([np.cos(2 * th), np.sin(2 * th)])
    return EtpMaps(
        g,
        np.stack([g] * 4),
        np.array([1000.0, 3000.0]),
        np.array([0.0, 1.0]),
        np.array([[[1.0, 2.0], [3.0, 4.0]], [[0.1, 0.2], [0.3, 0.4]]]),
        {},
    )


def test_save_load_roundtrip(tmp_path):
    p = tmp_path / "m.json"
    save_etp_maps(p, _maps(), {"generator": "test"})
    m = load_etp_maps(p)
    np.testing.assert_allclose(m.g_c, _maps().g_c, rtol=1e-5, atol=1e-6)
    assert m.g_c_misfire.shape == (4, 2, 720) and m.kc_table.shape == (2, 2, 2)
    assert m.provenance == {"generator": "test"}


@pytest.mark.parametrize(
    "key, value",
    [
        ("kc_table", [[[1.0, 2.0, 3.0], [3.0, 4.0, 5.0]]] * 2),
        ("kc_table", [[[1.0, 2.0], [3.0, 4.0]]]),
        ("kc_speed_rpm", [3000.0, 1000.0]),
        ("kc_pedal", [0.0, 1.5]),
        ("g_c_misfire", [[[0.0] * 10]]),
        ("g_c", None),
        ("kc_table", [[[1.0, "nan"], [3.0, 4.0]]] * 2),
    ],
)
def test_load_rejects_bad_file_naming_key(tmp_path, key, value):
    p = tmp_path / "bad.json"
    save_etp_maps(p, _maps(), {})
    doc = json.loads(p.read_text())
    if value is None:
        del doc[key]
    else:
        doc[key] = value
    p.write_text(json.dumps(doc).replace('"nan"', "NaN"))
    with pytest.raises(ValueError) as e:
        load_etp_maps(p)
    assert str(p) in str(e.value) and f"'{key}'" in str(e.value)


def test_load_rejects_nonzero_mean(tmp_path):
    p = tmp_path / "bad.json"
    save_etp_maps(p, _maps(), {})
    doc = json.loads(p.read_text())
    doc["g_c"][1] = [v + 0.5 for v in doc["g_c"][1]]
    p.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="'g_c'"):
        load_etp_maps(p)
