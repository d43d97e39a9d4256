"""Torque-cut calibration through the API: start, progress, result, apply; a cancelled job leaves the table
as it was. Runs on a copy of the reference parameter set (removed afterwards), never on the shipped one."""

from __future__ import annotations

import json
import shutil
import time
import uuid

import pytest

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


def test_calibration_runs_reports_and_applies_atomically(backend, param_set):
    c = backend.client()
    table = PARAMS_DIR / param_set / "torque_cut.json"
    before = table.read_bytes()
    r = c.post("/api/calibrations/torque-cut", json={"pedals": [0.6], "shifts": ["1-2", "2-3"],
                                                     "parameter_set": param_set, "search": "reduced"})
    assert r.status_code == 201, r.text
    job_id = r.json()["id"]
    assert c.post("/api/calibrations/torque-cut", json={"parameter_set": param_set}).status_code == 409
    viewer = backend.client(backend.token("viewer"))
    assert viewer.post(f"/api/calibrations/{job_id}/apply").status_code == 403
    job, seen = _wait(c, job_id)
    assert job["state"] == "finished", job["error"]
    assert job["progress"] == {"done": 2, "total": 2}
    cases = job["result"]["cases"]
    assert {(k["shift"], k["pedal"]) for k in cases} == {("1-2", 0.6), ("2-3", 0.6)}
    for k in cases:
        assert k["cost_calibrated"] < k["cost_no_cut"] and k["cost_calibrated"] <= k["cost_standin"], k
    assert table.read_bytes() == before  # nothing written until apply
    r = c.post(f"/api/calibrations/{job_id}/apply")
    assert r.status_code == 200 and r.json()["applied"] is True and r.json()["applied_by"] == "admin"
    assert table.read_bytes() != before and b"_provenance" in table.read_bytes()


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
