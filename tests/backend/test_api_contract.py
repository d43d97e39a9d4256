"""GET /api/contract is rt_worker/worker/contract.py as JSON, for anyone (the console reads it before the login); the
API's own models take their states and settable names from it."""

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
    assert schemas["RunOut"]["properties"]["state"]["enum"] == list(contract.RUN_STATES)
    assert schemas["SetIn"]["properties"]["name"]["enum"] == list(contract.SETTABLE)


def test_a_value_outside_the_contract_is_refused_before_the_worker(backend):
    r = backend.client().post("/api/runs/no-such-run/values", json={"name": "gravity", "value": 1.0})
    assert r.status_code == 422 and "mu_left" in r.text
