"""Output dynos as a real speed loop (torque meter filter, loop delay), half-shaft lash, and the input drive's
peak rating with its clipped-time count (issue 13, obs. 5, 11)."""

import numpy as np

from rt_worker import paramset
from rt_worker.bench import dynos


def test_loop_delay_shift_register():
    x = np.zeros(2 + dynos.N_DELAY)
    out = [dynos.delayed(x, 2, 2, float(v)) for v in range(1, 6)]
    assert out == [0.0, 0.0, 1.0, 2.0, 3.0]
    assert dynos.delayed(x, 2, 0, 7.0) == 7.0


def test_lash_twist():
    assert dynos.lash_twist(0.004, 0.01) == 0.0
    assert np.isclose(dynos.lash_twist(0.02, 0.01), 0.015)
    assert np.isclose(dynos.lash_twist(-0.02, 0.01), -0.015)
    assert dynos.lash_twist(0.02, 0.0) == 0.02


def test_input_drive_peak_rating_and_clipped_time(run):
    """Red line on ice: mean + inertia pulse exceed the continuous 1200 N m; the peak rating carries it.
    With the peak set to the continuous rating the clipping comes back and the summary counts it."""
    ip = paramset.load().bench.input_dyno
    r = run("wheel-spin", 8.0)
    assert r.trace["engine_speed_rpm"].max() > 6000.0
    assert np.max(np.abs(r.trace["input_torque_airgap_nm"])) > ip.torque_max_nm   # the pulse passes
    assert r.summary["input_drive"]["peak_clipped_s"] == 0.0     # the 1200 N m-only drive clipped ~4.3 s
    clipped = run("wheel-spin", 8.0, (("input_dyno.torque_peak_nm", ip.torque_max_nm),))
    assert clipped.summary["input_drive"]["peak_clipped_s"] > 1.0
    assert r.summary["input_drive"]["warning"] is None
    assert "clipped" in clipped.summary["input_drive"]["warning"]
    assert np.max(np.abs(clipped.trace["input_torque_airgap_nm"])) <= ip.torque_max_nm + 1e-9


def test_dyno_loop_delay_reaches_the_halfshafts(run):
    """A tick of loop delay in the output dynos changes the half-shaft torque in the misfire's transients
    (the bench predicts the real loop's effect), not its mean."""
    base = run("misfire").trace["halfshaft_torque_left_nm"]
    delayed = run("misfire", None, (("output_dyno.loop_delay_s", 250e-6),)).trace["halfshaft_torque_left_nm"]
    assert abs(np.mean(delayed) - np.mean(base)) < 0.01 * abs(np.mean(base))
    assert np.max(np.abs(delayed - base)) > 0.5
