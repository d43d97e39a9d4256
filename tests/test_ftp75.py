"""FTP-75 end to end (DESIGN 3.4, 4): the whole bench in pure simulation over the 1874 s cycle."""

import numpy as np

from rt_worker import scenario, sim


def test_ftp75_valid_idle_gears_energy(run):
    r = run("ftp75")
    s = r.summary
    assert s["sim_time_s"] == 1874.0
    assert s["cycle"]["violations"] == 0
    assert s["cycle"]["violation_time_s"] == 0.0
    assert 17.0 < s["distance_km"] < 18.5
    # idle held at every stop
    assert s["idle"]["stops"] >= 10
    assert 650 <= s["idle"]["min_rpm"] and s["idle"]["max_rpm"] <= 750
    # upshifts and downshifts through all six gears
    assert s["gears_used"] == [1, 2, 3, 4, 5, 6]
    g = r.trace["gear"]
    ups = {int(a) for a, b in zip(g[:-1], g[1:], strict=True) if b == a + 1}
    downs = {int(b) for a, b in zip(g[:-1], g[1:], strict=True) if b == a - 1}
    assert ups == {1, 2, 3, 4, 5} and downs == {1, 2, 3, 4, 5}
    assert abs(s["energy_balance_error"]) < 0.01
    assert s["energy_j"]["input_shaft"] > 1e6
    assert not s["nonfinite"]


def test_determinism_identical_traces():
    sc = scenario.load("shift-quality")
    a = sim.simulate(sc, duration_s=12.0).trace
    b = sim.simulate(sc, duration_s=12.0).trace
    assert a.tobytes() == b.tobytes()
    assert np.ptp(a["gear"]) > 0   # something happened


def test_ftp75_driveline_block_passes_with_shift_transients_in_the_band(run):
    """Issue 13's must-show: every item of the driveline validity block passes on FTP-75, in particular the
    half-shafts' 2-8 Hz band peak <= 100 N m anywhere (the shifts were its 77 events above 80 N m: 233 N m at
    the 5->4 coast downshifts, 146 at 1->2), and the cycle still has no EPA violation."""
    s = run("ftp75").summary
    items = {i["name"]: i for i in s["driveline"]["items"]}
    assert items["shuffle_2_8hz"]["value"] <= items["shuffle_2_8hz"]["limit"] == 100.0
    assert all(i["verdict"] == "pass" for i in items.values()), [i for i in items.values() if i["verdict"] != "pass"]
    assert s["driveline"]["verdict"] == "pass"
    assert s["cycle"]["violations"] == 0
