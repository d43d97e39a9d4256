"""GET /api/contract is rt_worker/worker/contract.py as JSON, for anyone (the console reads it before the login); the
API's own models take their states and settable names from it."""

import re

from rt_worker.worker import contract


def test_the_contract_endpoint_is_the_module(backend):
    r = backend.client(token=None).get("/api/contract")
    assert r.status_code == 200, r.text
    got = r.json()
    assert got == contract.describe().model_dump(mode="json")
    assert got["run_active"] == list(contract.RUN_ACTIVE) and got["tick_period_s"] == contract.TICK_PERIOD_S
    assert {s["name"]: (s["low"], s["high"], s["unit"]) for s in got["settable"]} == {
        n: (s.low, s.high, s.unit) for n, s in contract.SETTABLE.items()}


def test_the_api_documents_the_contract_s_states_and_settable_values(backend):
    schemas = backend.client(token=None).get("/openapi.json").json()["components"]["schemas"]
    assert schemas["RunState"] == {"type": "string", "enum": list(contract.RUN_STATES), "title": "RunState"}
    assert schemas["RunOut"]["properties"]["state"] == {"$ref": "#/components/schemas/RunState"}
    assert schemas["SetIn"]["properties"]["name"]["enum"] == list(contract.SETTABLE)


def test_a_value_outside_the_contract_is_refused_before_the_worker(backend):
    r = backend.client().post("/api/runs/no-such-run/values", json={"name": "gravity", "value": 1.0})
    assert r.status_code == 422 and "mu_left" in r.text


def test_operation_ids_read_well_in_a_generated_client(backend):
    doc = backend.client(token=None).get("/openapi.json").json()
    ids = {(method, path): op["operationId"] for path, ops in doc["paths"].items() for method, op in ops.items()}
    want = {("post", "/api/runs"): "start_run", ("get", "/api/runs"): "list_runs",
            ("get", "/api/runs/{run_id}"): "get_run", ("get", "/api/runs/{run_id}/wait"): "wait_run",
            ("post", "/api/runs/{run_id}/stop"): "stop_run", ("get", "/api/runs/{run_id}/{kind}"): "download_run_file",
            ("post", "/api/estop"): "press_estop", ("get", "/api/health"): "get_health",
            ("get", "/api/parameter-sets/{name}"): "get_parameter_set"}
    assert {k: ids.get(k) for k in want} == want
    assert len(set(ids.values())) == len(ids)  # unique, or a client generator renames some
    assert [i for i in ids.values() if not re.fullmatch(r"[a-z]+(_[a-z]+)*", i) or "_api_" in i] == []
    state = next(p for p in doc["paths"]["/api/runs"]["get"]["parameters"] if p["name"] == "state")
    assert {"$ref": "#/components/schemas/RunState"} in state["schema"]["anyOf"]  # the filter takes the same enum
