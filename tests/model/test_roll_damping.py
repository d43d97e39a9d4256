"""Issue 13, observation 2: on the road, tires in ROLL, the shuffle mode is damped by the tires' slip as the
linear chain model of the same parameters says (half-shafts alone, a wheel locked to the body: 0.034)."""

from functools import cache

import pytest

from rt_worker.analysis.damping_runs import road_point
from rt_worker.model import vehicle

POINTS = [(3, 25.0), (3, 40.0), (4, 35.0), (4, 55.0)]


@cache
def _point(gear: int, v_kmh: float) -> dict:
    m = road_point(gear, v_kmh)
    assert m["locked"] and m["gear"] == gear          # the operating point the figure is meant for
    assert m["tire_mode"] == vehicle.ROLL             # both tires in ROLL over the whole window
    assert m["r2"] > 0.9                               # a mode was there to fit
    return m


@pytest.mark.parametrize("gear, v_kmh", POINTS)
def test_road_shuffle_damping_matches_the_chain_model(gear, v_kmh):
    m = _point(gear, v_kmh)
    assert m["zeta"] == pytest.approx(m["zeta_chain"], rel=0.15), m
    assert m["f_hz"] == pytest.approx(m["f_hz_chain"], rel=0.05), m
    assert m["zeta"] >= 0.05                          # a car's shuffle damping above 20 km/h


def test_road_shuffle_damping_rises_with_speed():
    """The slip damper C_x/|v| softens with speed and takes more of the mode's energy (chain model: 0.08 at
    27 km/h, 0.16 at 72 km/h in 3rd); within a gear the simulated damping must rise too."""
    for gear in (3, 4):
        lo, hi = (_point(g, v)["zeta"] for g, v in POINTS if g == gear)
        assert hi > lo + 0.01, (gear, lo, hi)
