"""Torque-cut calibration through the API: start, progress, result, apply (admin) as an overlay in DATA; a
stale or cancelled job is not applied. Runs on a copy of the reference parameter set (removed afterwards),
never on the shipped one, and the copy itself is never written by the backend."""

from __future__ import annotations

import hashlib
import json
import shutil
import time
import uuid

import pytest

from rt_worker.calibration import read_provenance
from rt_worker.params import PARAMS_DIR

# the hand-set stand-in, so the comparison does not depend on whether a calibrated table is shipped
STAND_IN = {"_comment": "hand-set stand-in (rows 1-2..5-6)", "pedal": [0.2, 0.4, 0.6, 0.8, 1.0],
            "depth_frac": [[0.3] * 5] * 5, "start_s": [[0.0] * 5] * 5, "ramp_out_s": [[0.1] * 5] * 5}


@pytest.fixture
def param_set():
    name = f"test-cal-{uuid.uuid4().hex[:8]}"
    shutil.copytree(PARAMS_DIR / "reference", PARAMS_DIR / name)
    (PARAMS_DIR / name / "torque_cut.json").write_text(json.dumps(STAND_IN, indent=2) + "\n")
    try:
        yield name
    finally:
        shutil.rmtree(PARAMS_DIR / name, ignore_errors=True)


def _wait(c, job_id, states=("finished", "failed", "cancelled"), timeout_s=600):
    deadline = time.monotonic() + timeout_s
    seen = []
    while time.monotonic() < deadline:
        job = c.get(f"/api/calibrations/{job_id}").json()
        seen.append(job["progress"])
        if job["state"] in states:
            return job, seen
        time.sleep(0.2)
    raise TimeoutError(job)


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_calibration_runs_reports_and_applies_as_an_overlay(backend, param_set):
    c = backend.client()
    table = PARAMS_DIR / param_set / "torque_cut.json"
    overlay = backend.settings.data_dir / "params" / param_set / "torque_cut.json"
    before = table.read_bytes()
    sha_before = c.get(f"/api/parameter-sets/{param_set}").json()["sha256"]
    r = c.post("/api/calibrations/torque-cut", json={"pedals": [0.6], "shifts": ["1-2", "2-3"],
                                                     "parameter_set": param_set, "search": "reduced"})
    assert r.status_code == 201, r.text
    job_id = r.json()["id"]
    assert c.post("/api/calibrations/torque-cut", json={"parameter_set": param_set}).status_code == 409
    for role in ("viewer", "operator"):  # a result becomes what the ECU reads: the admin's decision
        r = backend.client(backend.token(role)).post(f"/api/calibrations/{job_id}/apply")
        assert r.status_code == 403 and "admin" in r.text, r.text
    job, seen = _wait(c, job_id)
    assert job["state"] == "finished", job["error"]
    assert job["progress"] == {"done": 2, "total": 2}
    assert job["result"]["base_table_sha256"] == hashlib.sha256(before).hexdigest()
    cases = job["result"]["cases"]
    assert {(k["shift"], k["pedal"]) for k in cases} == {("1-2", 0.6), ("2-3", 0.6)}
    for k in cases:
        assert k["cost_calibrated"] < k["cost_no_cut"] and k["cost_calibrated"] <= k["cost_standin"], k
    assert table.read_bytes() == before and not overlay.exists()  # nothing written until apply
    # the base table changed since the job ran: its result is stale
    table.write_text(json.dumps({**STAND_IN, "depth_frac": [[0.25] * 5] * 5}, indent=2) + "\n")
    r = c.post(f"/api/calibrations/{job_id}/apply")
    assert r.status_code == 409 and "stale" in r.text, r.text
    assert not overlay.exists()
    table.write_bytes(before)
    r = c.post(f"/api/calibrations/{job_id}/apply")
    assert r.status_code == 200, r.text
    assert r.json()["applied"] is True and r.json()["applied_by"] == "admin"
    assert table.read_bytes() == before  # the source tree is never written
    assert read_provenance(overlay)["base_table_sha256"] == _sha(table)
    ps = c.get(f"/api/parameter-sets/{param_set}").json()
    assert ps["overlaid"] == ["torque_cut"] and ps["sha256"] != sha_before
    assert ps["values"]["torque_cut"]["depth_frac"] == job["result"]["table"]["depth_frac"]
    # applied once, the set's table is the result itself: applying it again would apply a stale result
    assert c.post(f"/api/calibrations/{job_id}/apply").status_code == 409


def test_the_worker_reads_overlays_validated_as_the_set_is(backend, param_set):
    """A file of DATA/params/<set>/ replaces the set's own for the backend and for its worker: a heavier
    vehicle in the overlay moves less far on the same pedal."""
    c = backend.client()
    body = {"name": "launch", "parameter_set": param_set, "duration_s": 3.0,
            "profile": {"pedal": [[0, 0.5], [3, 0.5]]}}

    def run():
        r = c.post("/api/runs", json={"scenario": body, "clock": "batch"})
        assert r.status_code == 201, r.text
        done = backend.wait_run(r.json()["id"])
        assert done["state"] == "finished", done["reason"]
        return done

    plain = run()
    folder = backend.settings.data_dir / "params" / param_set
    folder.mkdir(parents=True, exist_ok=True)
    vehicle = json.loads((PARAMS_DIR / param_set / "vehicle.json").read_text())
    try:
        (folder / "vehicle.json").write_text(json.dumps({**vehicle, "mass_kg": 3 * vehicle["mass_kg"]}))
        heavy = run()
        assert heavy["parameter_set_sha256"] != plain["parameter_set_sha256"]
        assert heavy["parameter_set_sha256"] == c.get(f"/api/parameter-sets/{param_set}").json()["sha256"]
        assert 0 < heavy["summary"]["distance_km"] < 0.8 * plain["summary"]["distance_km"]
        (folder / "vehicle.json").write_text(json.dumps({**vehicle, "mass_kg": -1.0}))
        r = c.post("/api/runs", json={"scenario": body, "clock": "batch"})
        assert r.status_code == 422 and "mass_kg" in r.text and str(folder) in r.text, r.text
    finally:
        (folder / "vehicle.json").unlink(missing_ok=True)


def test_a_cancelled_calibration_leaves_the_table_and_cannot_be_applied(backend, param_set):
    c = backend.client()
    table = PARAMS_DIR / param_set / "torque_cut.json"
    before = table.read_bytes()
    r = c.post("/api/calibrations/torque-cut", json={"parameter_set": param_set, "search": "reduced"})
    assert r.status_code == 201, r.text
    job_id = r.json()["id"]
    assert c.post(f"/api/calibrations/{job_id}/cancel").status_code == 200
    job, _ = _wait(c, job_id)
    assert job["state"] == "cancelled" and job["applied"] is False
    assert c.post(f"/api/calibrations/{job_id}/apply").status_code == 409
    assert table.read_bytes() == before


@pytest.mark.parametrize("body", [{"pedals": [1.5]}, {"shifts": ["6-7"]}, {"parameter_set": "../etc"},
                                  {"parameter_set": "no-such-set"}, {"search": "thorough"}, {"extra": 1}])
def test_bad_calibration_requests_are_422(backend, body):
    r = backend.client().post("/api/calibrations/torque-cut", json=body)
    assert r.status_code == 422, r.text


def test_the_cli_writes_the_table_only_where_out_says(param_set, tmp_path, capsys):
    from rt_worker import cli

    table = PARAMS_DIR / param_set / "torque_cut.json"
    before = table.read_bytes()
    args = ["calibrate", "torque-cut", "--pedals", "0.6", "--shifts", "2-3", "--workers", "1", "--search", "reduced",
            "--params", param_set]
    assert cli.main(args) == 0
    assert "not written (give --out PATH" in capsys.readouterr().out
    assert table.read_bytes() == before and sorted(p.name for p in table.parent.glob(".*")) == []
    out = tmp_path / "torque_cut.json"
    assert cli.main([*args, "--out", str(out)]) == 0
    assert f"table: {out}" in capsys.readouterr().out
    assert read_provenance(out)["base_table_sha256"] == _sha(table) and table.read_bytes() == before
