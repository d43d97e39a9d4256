"""Bad input never gets a 500 and never leaves half a record: each is refused with a 4xx naming the field,
and the catalog is as it was."""

from __future__ import annotations

import json

import pytest

GOOD = {"description": "tip-in", "parameter_set": "reference", "duration_s": 5.0,
        "profile": {"pedal": [[0, 0], [1, 0.5]]}}


def _loc(r) -> list[str]:
    return [".".join(map(str, e["loc"])) for e in r.json()["detail"]]


@pytest.fixture(scope="module")
def c(backend):
    return backend.client()


@pytest.mark.parametrize("body, field", [
    ({**GOOD, "duration_s": -1}, "body.body.duration_s"),
    ({**GOOD, "profile": {"pedal": [[0, 0], [1, 1.5]]}}, "body.body.profile.pedal"),
    ({**GOOD, "typo_key": 1}, "body.body.typo_key"),
    ({**GOOD, "parameter_set": "../../etc"}, "body.body.parameter_set"),
    ({**GOOD, "overrides": {"engine.no_such_key": 1.0}}, "body.body.overrides"),
    ({**GOOD, "schedules": "no-such-schedule"}, "body.body.schedules"),
    ({k: v for k, v in GOOD.items() if k != "profile"} | {"cycle": "/etc/passwd"}, "body.body.cycle"),
    ({**GOOD, "schedules": {"mu_left": [[0, 5.0]]}}, "body.body.schedules.mu_left"),
])
def test_invalid_scenario_is_refused_naming_the_field_and_not_stored(c, body, field):
    before = c.get("/api/scenarios").json()
    for r in (c.post("/api/scenarios", json={"name": "bad-one", "body": body}),
              c.post("/api/scenarios/validate", json={"name": "bad-one", "body": body}),
              c.post("/api/runs", json={"scenario": {**body, "name": "bad-one"}})):
        assert r.status_code == 422, r.text
        locs = _loc(r)
        assert any(loc.endswith(field.split("body.body.")[1]) for loc in locs), (locs, field)
    assert c.get("/api/scenarios").json() == before


def test_scenario_crud_and_references(c):
    r = c.post("/api/schedules", json={"name": "hill", "body": {"basis": "time", "grade_pct": [[0, 0], [2, 8]],
                                                                "mu_left": [[0, 1.0]], "mu_right": [[0, 0.3]]}})
    assert r.status_code == 201, r.text
    sched_id = r.json()["id"]
    r = c.post("/api/scenarios", json={"name": "hill-launch", "body": {**GOOD, "schedules": "hill"}})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    assert r.json()["body"]["schedules"] == "hill"  # stored as a reference
    v = c.post("/api/scenarios/validate", json={"name": "x", "body": {**GOOD, "schedules": "hill"}}).json()
    assert v["resolved"]["schedules"]["grade_pct"] == [[0, 0], [2, 8]]  # resolved for the run
    assert c.post("/api/scenarios", json={"name": "hill-launch", "body": GOOD}).status_code == 409
    assert c.post("/api/scenarios", json={"name": "ftp75", "body": GOOD}).status_code == 409  # library name
    r = c.put(f"/api/scenarios/{sid}", json={"name": "hill-launch", "body": {**GOOD, "duration_s": 0}})
    assert r.status_code == 422
    assert c.get(f"/api/scenarios/{sid}").json()["body"]["duration_s"] == 5.0  # unchanged by the failed update
    r = c.put(f"/api/scenarios/{sid}", json={"name": "hill-launch", "body": {**GOOD, "duration_s": 7.0}})
    assert r.status_code == 200 and r.json()["body"]["duration_s"] == 7.0
    r = c.put(f"/api/schedules/{sched_id}", json={"name": "hill", "body": {"grade_pct": [[0, 50]]}})
    assert r.status_code == 422 and "grade_pct" in _loc(r)[0]
    assert c.get("/api/scenarios/ftp75").json()["source"] == "library"
    assert c.delete(f"/api/scenarios/{sid}").status_code == 204
    assert c.get(f"/api/scenarios/{sid}").status_code == 404
    assert c.delete("/api/scenarios/999999").status_code == 404


CSV_OK = "time_s,speed_kmh\n0,0\n1,5\n2,10\n3,0\n"


@pytest.mark.parametrize("content, ctype, status, reason", [
    (b"time_s,speed_kmh\n0,0\n1,abc\n", "text/csv", 422, "line 3"),
    (b"time_s,speed_kmh\n1,0\n2,5\n", "text/csv", 422, "start at 0"),
    (b"foo,bar\n0,0\n1,1\n", "text/csv", 422, "time column"),
    (b"\x89PNG\r\n\x1a\n\x00\x00", "image/png", 415, "text/csv"),
    (b"\xff\xfe\x00t\x00i", "text/csv", 422, "UTF-8"),
    (b"time_s,speed_kmh\n" + b"0,0\n" * 2_000_000, "text/csv", 413, "larger than"),
])
def test_bad_cycle_upload_gets_its_reason_and_stores_nothing(c, content, ctype, status, reason):
    before = c.get("/api/cycles").json()
    r = c.post("/api/cycles", files={"file": ("route.csv", content, ctype)})
    assert r.status_code == status, r.text
    assert reason in r.text
    assert c.get("/api/cycles").json() == before


def test_cycle_import_then_run_it_by_name(backend, c):
    r = c.post("/api/cycles", files={"file": ("my-route.csv", CSV_OK.encode(), "text/csv")})
    assert r.status_code == 201, r.text
    assert r.json()["name"] == "my-route" and r.json()["speed_kmh"] == [0, 5, 10, 0]
    assert c.post("/api/cycles", files={"file": ("my-route.csv", CSV_OK.encode(), "text/csv")}).status_code == 409
    assert c.get("/api/cycles/my-route").json()["duration_s"] == 3.0
    assert c.get("/api/cycles/ftp75").json()["source"] == "library"
    r = c.post("/api/runs", json={"scenario": {"name": "route", "cycle": "my-route"}, "clock": "batch"})
    assert r.status_code == 201, r.text
    done = backend.wait_run(r.json()["id"], timeout_s=300)
    assert done["state"] == "finished", done["reason"]
    assert done["scenario"]["cycle"]["speed_kmh"] == [0, 5, 10, 0]  # the run keeps the cycle it ran
    assert done["summary"]["cycle"]["name"] == "my-route"
    assert c.delete("/api/cycles/ftp75").status_code == 403


@pytest.mark.parametrize("payload", [
    {"scenario": "no-such-scenario"},
    {"scenario": 123456},
    {"scenario": "ftp75", "clock": "sometimes"},
    {"scenario": "ftp75", "duration_s": -5},
    {"scenario": "ftp75", "extra": 1},
    {"scenario": ["ftp75"]},
])
def test_bad_run_requests_are_4xx_and_leave_no_run(c, payload):
    before = len(c.get("/api/runs").json())
    r = c.post("/api/runs", json=payload)
    assert r.status_code == 422, r.text
    assert len(c.get("/api/runs").json()) == before


def test_malformed_json_and_oversized_bodies(c):
    r = c.post("/api/scenarios", content=b"{not json", headers={"Content-Type": "application/json"})
    assert r.status_code == 422
    r = c.post("/api/scenarios", content=b"x" * 21_000_000, headers={"Content-Type": "application/json"})
    assert r.status_code == 413
    r = c.post("/api/runs/nope/values", json={"name": "grade_pct", "value": 1.0})
    assert r.status_code == 404


# ------------------------------------------------------------------------ NaN, Infinity, huge numbers


def raw(body, token: str) -> bytes:
    """body as JSON with the string "BAD" written as the bare token (NaN, Infinity, 1e400: Python's json.loads
    takes all of them)."""
    return json.dumps(body).replace('"BAD"', token).encode()


SC = {"name": "x", **{k: v for k, v in GOOD.items() if k in ("profile", "duration_s")}}
NONFINITE = [  # (route, body, token, the loc of the bad value)
    ("/api/runs", {"scenario": {**SC, "output_hold": [[0, 0], [1, "BAD"]]}}, "NaN",
     ["body", "scenario", "output_hold", 1, 1]),
    ("/api/runs", {"scenario": {**SC, "output_hold": [[0, 0], [1, "BAD"]]}}, "Infinity",
     ["body", "scenario", "output_hold", 1, 1]),
    ("/api/runs", {"scenario": {**SC, "schedules": {"grade_pct": [[0, 0], [20, "BAD"]]}}}, "NaN",
     ["body", "scenario", "schedules", "grade_pct", 1, 1]),
    ("/api/runs", {"scenario": {**SC, "limits": [{"channel": "engine_speed_rpm", "level": "alarm", "high": "BAD"}]}},
     "NaN", ["body", "scenario", "limits", 0, "high"]),
    ("/api/runs", {"scenario": "ftp75", "duration_s": "BAD"}, "1e400", ["body", "duration_s"]),
    ("/api/runs/x/values", {"name": "grade_pct", "value": "BAD"}, "NaN", ["body", "value"]),
    ("/api/runs/x/values", {"name": "grade_pct", "value": "BAD"}, "-Infinity", ["body", "value"]),
    ("/api/runs/x/values", {"name": "mu_left", "value": "BAD"}, "1e400", ["body", "value"]),
    ("/api/runs/x/values", {"name": "mu_left", "value": "BAD"}, "1" + "0" * 400, ["body", "value"]),
    ("/api/scenarios", {"name": "n", "body": {**SC, "overrides": {"vehicle.mass_kg": "BAD"}}}, "NaN",
     ["body", "body", "overrides", "vehicle.mass_kg"]),
    ("/api/scenarios/validate", {"name": "n", "body": {**SC, "duration_s": "BAD"}}, "Infinity",
     ["body", "body", "duration_s"]),
    ("/api/schedules", {"name": "s", "body": {"grade_pct": [[0, 0], [2, "BAD"]]}}, "NaN",
     ["body", "body", "grade_pct", 1, 1]),
    ("/api/calibrations/torque-cut", {"pedals": [0.5, "BAD"]}, "NaN", ["body", "pedals", 1]),
]


@pytest.mark.parametrize("path, body, token, loc", NONFINITE)
def test_nonfinite_numbers_are_refused_at_parsing_naming_the_field(c, path, body, token, loc):
    before = [c.get(p).json() for p in ("/api/runs", "/api/scenarios", "/api/schedules")]
    r = c.post(path, content=raw(body, token), headers={"Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    errors = r.json()["detail"]
    assert [e["loc"] for e in errors] == [loc], errors
    assert "finite" in errors[0]["msg"]
    assert [c.get(p).json() for p in ("/api/runs", "/api/scenarios", "/api/schedules")] == before


def test_nonfinite_words_inside_strings_are_text(c):
    r = c.post("/api/schedules", json={"name": "NaN-Infinity-1e400", "body": {"grade_pct": [[0, 0], [2, 1]]}})
    assert r.status_code == 201, r.text
    assert c.delete(f"/api/schedules/{r.json()['id']}").status_code == 204


@pytest.mark.parametrize("method, path", [
    ("get", "/api/runs?offset=100000000000000000000"),
    ("get", "/api/runs?offset=1e20"),
    ("get", "/api/runs?limit=100000000000000000000"),
    ("get", "/api/schedules/100000000000000000000"),
    ("put", "/api/scenarios/100000000000000000000"),
    ("delete", "/api/tokens/100000000000000000000"),
])
def test_huge_query_and_path_numbers_are_422(c, method, path):
    kw = {"json": {"name": "v", "body": {}}} if method == "put" else {}
    r = getattr(c, method)(path, **kw)
    assert r.status_code == 422, r.text
    assert "less than or equal" in r.text or "valid integer" in r.text


def test_a_cycle_longer_than_the_duration_cap_is_refused(c):
    before = c.get("/api/cycles").json()
    r = c.post("/api/cycles", files={"file": ("long.csv", b"time_s,speed_kmh\n0,0\n1,5\n1000000000,5\n", "text/csv")})
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == ["body", "file"] and "line 4" in r.text and "36000 s" in r.text
    assert c.get("/api/cycles").json() == before
    r = c.post("/api/runs", json={"scenario": {"name": "long", "cycle": {"name": "long", "time_s": [0, 1e9],
                                                                         "speed_kmh": [0, 5]}}})
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"][:3] == ["body", "scenario", "cycle"] and "36000 s" in r.text
