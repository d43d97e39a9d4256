"""A client generated from the served OpenAPI (openapi-python-client, --fail-on-warning: the spec must be one a
generator takes whole) drives a real server: start a short batch run, wait on it, read its report and summary."""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from backend.schemas import RunSummary
from rt_worker.worker.contract import RUN_ENDED


@pytest.fixture(scope="module")
def til_client(backend, tmp_path_factory):
    where = tmp_path_factory.mktemp("generated")
    spec = where / "spec.json"
    spec.write_text(json.dumps(backend.client(token=None).get("/openapi.json").json()))
    bin_dir = Path(sys.executable).parent  # the generator's post hooks (ruff) come from the same venv
    done = subprocess.run([bin_dir / "openapi-python-client", "generate", "--path", spec, "--output-path",
                           where / "til_client", "--meta", "none", "--fail-on-warning"],
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}"})
    assert done.returncode == 0, done.stdout + done.stderr
    sys.path.insert(0, str(where))
    try:
        yield importlib.import_module("til_client")
    finally:
        sys.path.remove(str(where))
        for name in [m for m in sys.modules if m == "til_client" or m.startswith("til_client.")]:
            del sys.modules[name]


def test_a_generated_client_runs_waits_and_reads_the_report_and_summary(backend, til_client):
    from til_client.api.runs import get_run, get_run_report, start_run, wait_run
    from til_client.models import ErrorOut, RunIn, RunInClock, RunState, RunWaited

    client = til_client.AuthenticatedClient(base_url=backend.url, token=backend.admin_token, timeout=60.0)
    with client as c:
        run = start_run.sync(client=c, body=RunIn(scenario="ftp75", clock=RunInClock.BATCH, duration_s=20.0))
        assert run.state == RunState.LOADING, run
        for _ in range(30):  # each wait answers at the run's end, or after its timeout with ended false
            waited = wait_run.sync(run.id, client=c, timeout_s=30.0)
            assert isinstance(waited, RunWaited), waited
            if waited.ended:
                break
        assert waited.ended and waited.state.value in RUN_ENDED
        assert waited.state == RunState.FINISHED, waited.reason

        page = get_run_report.sync(run.id, client=c)
        assert isinstance(page, str) and page.lstrip().lower().startswith("<!doctype html") and run.id in page

        missing = get_run_report.sync("no-such-run", client=c)  # the errors are JSON, typed, on the HTML route too
        assert isinstance(missing, ErrorOut) and "no-such-run" in missing.detail

        got = get_run.sync(run.id, client=c)
        summary = got.summary
        assert summary.scenario == "ftp75" and summary.state == "finished"
        assert summary.sim_time_s == pytest.approx(20.0, abs=0.01) and summary.distance_km > 0
        assert summary.cycle.name == "ftp75" and summary.driveline.verdict in ("pass", "fail")
        assert summary.safety.safe_stop is None and isinstance(summary.timing.ticks, int)

        raw = backend.client().get(f"/api/runs/{run.id}").json()["summary"]  # the model drops and renames nothing
        assert RunSummary.model_validate(raw).model_dump(mode="json") == raw
