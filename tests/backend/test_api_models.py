"""The OpenAPI types what the API answers and takes (run summaries, scenario and schedule bodies with the worker's
own models, calibration results) and documents the live WebSocket: every message type LiveHub can send."""

from __future__ import annotations

import asyncio
import re
from pathlib import Path

import pytest
from fastapi.routing import APIWebSocketRoute

from backend.api.routes import live as live_routes
from backend.app import create_app
from backend.schemas import LIVE_MESSAGES, CalibrationResult, RunSummary
from backend.services.live import LiveHub, LiveSubscribe
from backend.settings import Settings
from rt_worker.scenario import Scenario, Schedules


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    return create_app(Settings(data_dir=tmp_path_factory.mktemp("til-data")))


@pytest.fixture(scope="module")
def doc(app):
    return app.openapi()


def ref(schema: dict) -> str:
    """The component a property refers to (directly, or as the one non-null choice)."""
    refs = [s["$ref"] for s in schema.get("anyOf", [schema]) if "$ref" in s]
    assert len(refs) == 1, schema
    return refs[0].rsplit("/", 1)[1]


def test_the_openapi_types_summaries_bodies_and_calibration_results(doc):
    schemas = doc["components"]["schemas"]
    for model in ("RunOut", "RunDetail", "RunWaited"):
        assert ref(schemas[model]["properties"]["summary"]) == "RunSummary"
    summary = schemas["RunSummary"]
    assert summary["additionalProperties"] is True  # keys the model does not name pass unchanged
    assert set(RunSummary.model_fields) <= set(summary["properties"])
    for key, unit in (("sim_time_s", "[s]"), ("distance_km", "[km]"), ("max_accel_mps2", "[m/s²]"),
                      ("energy_j", "[J]")):
        assert unit in summary["properties"][key]["description"], key
    assert ref(summary["properties"]["cycle"]) == "CycleValidity"
    assert ref(summary["properties"]["driveline"]) == "DrivelineValidity"
    assert ref(summary["properties"]["timing"]) == "Timing"
    assert "[km/h]" in schemas["CycleValidity"]["properties"]["max_speed_error_kmh"]["description"]
    # the bodies are the worker's models (rt_worker/scenario.py), not copies of them
    for model in ("ScenarioIn", "ScenarioOut"):
        assert ref(schemas[model]["properties"]["body"]) == "ScenarioBody"
    assert set(Scenario.model_fields) == set(schemas["ScenarioBody"]["properties"])
    assert {ref(s) for s in schemas["ScenarioBody"]["properties"]["profile"]["anyOf"] if "$ref" in s} == {"Profile"}
    for model in ("ScheduleIn", "ScheduleOut"):
        assert ref(schemas[model]["properties"]["body"]) == "Schedules"
    assert set(Schedules.model_fields) == set(schemas["Schedules"]["properties"])
    assert ref(schemas["CalibrationOut"]["properties"]["result"]) == "CalibrationResult"
    assert set(CalibrationResult.model_fields) <= set(schemas["CalibrationResult"]["properties"])
    assert ref(schemas["CalibrationResult"]["properties"]["cases"]["items"]) == "CalibrationCase"


def test_the_openapi_documents_the_live_websocket_and_each_message_it_sends(doc):
    ws = doc["x-websocket"]
    assert "x-websocket" in doc["info"]["description"]
    assert ws["url"] == "/api" + next(r.path for r in live_routes.router.routes if isinstance(r, APIWebSocketRoute))
    assert "?token=" in ws["auth"] and "Bearer" in ws["auth"] and "4401" in ws["close_codes"]
    assert set(ws["server_messages"]) == set(LIVE_MESSAGES)
    for kind, model in [*LIVE_MESSAGES.items(), ("subscribe", LiveSubscribe)]:
        schema = ws["$defs"][ref({**ws["server_messages"], **ws["client_messages"]}[kind])]
        assert schema["properties"]["type"]["const"] == kind
        assert {f.alias or name for name, f in model.model_fields.items()} <= set(schema["properties"]), kind
    assert "[s]" in ws["$defs"]["LiveTiming"]["properties"]["sim_time_s"]["description"]


def test_the_live_hub_sends_no_message_type_the_openapi_does_not_document():
    hub = LiveHub(asyncio.new_event_loop())
    with pytest.raises(ValueError, match="LIVE_MESSAGES"):
        hub.publish_message({"type": "brand-new"})
    hub.publish_message({"type": "estop", "latched": False})
    # and every type the backend's code builds for the live clients is one of them
    services = Path(__file__).resolve().parents[2] / "backend" / "services"
    built = set()
    for name in ("live.py", "runs.py"):
        built |= set(re.findall(r'(?:publish_message|reply)\(\{"type": "([\w-]+)"', (services / name).read_text()))
    assert built and built <= set(LIVE_MESSAGES), built - set(LIVE_MESSAGES)
