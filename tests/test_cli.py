"""`til sim` end to end, in a subprocess like a user runs it."""

import json
import subprocess
import sys


def til(*args):
    return subprocess.run([sys.executable, "-m", "til_cli", *args], capture_output=True, text=True,
                          timeout=600)


def test_sim_json_summary_fields():
    p = til("sim", "ftp75", "--duration", "30", "--json")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    for key in ("scenario", "sim_time_s", "wall_time_s", "real_time_factor", "steps", "distance_km", "shifts",
                "cycle", "max_slip", "energy_balance_error", "final_gear"):
        assert key in s
    assert s["steps"] == 120000
    for key in ("name", "violations", "violation_time_s", "max_speed_error_kmh", "rmsse_kmh"):
        assert key in s["cycle"]
    assert set(s["max_slip"]) == {"left", "right"}


def test_bad_scenario_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nprofile: {pedal: [[0, 2.0]]}\nduration_s: 1\n")
    p = til("sim", str(bad))
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "pedal" in p.stderr


def test_bad_cycle_is_one_line_exit_2(tmp_path):
    csv = tmp_path / "c.csv"
    csv.write_text("time_s,speed_kmh\n0,0\n1,10\n1,20\n")
    p = til("sim", "coastdown", "--cycle", str(csv))
    assert p.returncode == 2
    assert "Traceback" not in p.stderr and "line" in p.stderr


def test_unknown_scenario_exit_2():
    p = til("sim", "no-such-scenario")
    assert p.returncode == 2 and "not found" in p.stderr
