import math

import numpy as np
import pytest

from rt_worker.analysis.orders import map_orders, order_spectrum


def _trace(n_samples=40000, theta0=1.234, speed_wobble=0.0):
    # non-uniform angle steps (varying speed) so resampling onto a uniform crank grid is exercised
    steps = 0.004 * (1.0 + speed_wobble * np.sin(np.arange(n_samples) * 1e-3))
    return theta0 + np.cumsum(steps)


@pytest.mark.parametrize("wobble", [0.0, 0.3])
def test_recovers_known_sinusoids(wobble):
    th = _trace(speed_wobble=wobble)
    y = 7.0 + 5.0 * np.cos(2 * th + 0.5) + 2.0 * np.sin(0.5 * th) + 1.5 * np.cos(6 * th - 2.0)
    res = order_spectrum(th, y, orders=(0, 0.5, 1, 2, 4, 6))
    assert res[0.0][0] == pytest.approx(7.0, rel=1e-4)
    assert res[0.5] == pytest.approx((2.0, -90.0), rel=1e-3, abs=0.05)
    assert res[2.0] == pytest.approx((5.0, math.degrees(0.5)), rel=1e-3, abs=0.05)
    assert res[6.0] == pytest.approx((1.5, math.degrees(-2.0)), rel=1e-3, abs=0.05)
    assert res[1.0][0] < 1e-3 and res[4.0][0] < 1e-3


def test_uses_whole_cycles_only():
    # 3.6 cycles: a partial cycle would leak the 2nd order into neighbouring bins
    th = np.linspace(0.1, 3.6 * 4 * math.pi, 30000)
    res = order_spectrum(th, 3.0 * np.cos(2 * th), orders=(1.5, 2, 2.5))
    assert res[2.0][0] == pytest.approx(3.0, rel=1e-3)
    assert res[1.5][0] < 1e-3 and res[2.5][0] < 1e-3


def test_rejects_bad_input():
    th = np.linspace(0, 10 * math.pi, 1000)
    with pytest.raises(ValueError):
        order_spectrum(th, np.zeros(999))
    with pytest.raises(ValueError):
        order_spectrum(th[::-1], np.zeros(1000))
    with pytest.raises(ValueError):
        order_spectrum(th, np.zeros(1000), orders=(0.3,))
    with pytest.raises(ValueError):
        order_spectrum(th[:100], np.zeros(100))  # < one 720-deg cycle


def test_map_orders_of_a_720_point_map():
    th = np.arange(720) * 4 * math.pi / 720
    table = 4.0 * np.cos(0.5 * th + 1.0) - 3.0 * np.sin(4 * th)
    res = map_orders(table, (0.5, 1, 4))
    assert res[0.5] == pytest.approx((4.0, math.degrees(1.0)), abs=1e-9)
    assert res[4.0] == pytest.approx((3.0, 90.0), abs=1e-9)
    assert res[1.0][0] < 1e-12
