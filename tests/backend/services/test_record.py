"""`til sim --out FILE.mcap`: the batch run through the worker's loop, archived in the backend's format."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from backend.services import archive
from backend.services.record import record
from rt_worker import scenario, sim


def test_sim_out_archives_the_same_run_as_til_sim(tmp_path):
    sc = scenario.load("shift-quality")
    summary, result = record(sc, tmp_path / "sq.mcap", duration_s=3.0, rrd_path=tmp_path / "sq.rrd")
    ref = sim.simulate(sc, duration_s=3.0)
    for key in ("distance_km", "shifts", "gears_used", "max_slip", "energy_balance_error"):
        assert summary[key] == ref.summary[key], key
    got = archive.read_topics(tmp_path / "sq.mcap")
    # til sim's recording and the archive's 4 kHz topic agree sample for sample at every recorded time
    fast = got["input_dyno"]
    common, i_ref, i_got = np.intersect1d(ref.trace["time_s"], fast["time_s"], return_indices=True)
    assert len(common) == len(ref.trace)
    for name in ("input_torque_airgap_nm", "input_shaft_torque_nm", "crank_angle_rad"):
        np.testing.assert_array_equal(fast[name][i_got], ref.trace[name][i_ref])
    assert len(got["input_dyno"]) == summary["timing"]["ticks"]  # every tick, teardown included
    meta = archive.read_metadata(tmp_path / "sq.mcap")
    assert meta["til.run"]["scenario_name"] == "shift-quality" and "til.summary" in meta
    # the scenario's own archive rates over the defaults (shift quality wants 1 kHz half-shaft torques)
    assert json.loads(meta["til.run"]["rates_hz"])["output_dyno"] == sc.recording.archive_hz["output_dyno"] == 1000
    assert len(got["output_dyno"]) == summary["timing"]["ticks"] // 4
    assert [e["to"] for e in archive.read_events(tmp_path / "sq.mcap") if e["type"] == "state"][-1] == "finished"
    assert (tmp_path / "sq.rrd").stat().st_size > 0
    assert not list(tmp_path.glob("*.partial"))


def test_sim_out_needs_an_mcap_name(tmp_path):
    p = subprocess.run([sys.executable, "-m", "til_cli", "sim", "coastdown", "--out", str(tmp_path / "x.txt")],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "MCAP" in p.stderr
    assert not (tmp_path / "x.txt").exists()
