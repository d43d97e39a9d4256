"""Downloads against a real backend (issue 12): tokens never in URLs, short-lived signed tickets for links,
exports under a canonical key with unique temporary names (concurrent first requests all succeed)."""

from __future__ import annotations

import base64
import concurrent.futures
import csv
import hashlib
import hmac
import io
import json
import os
import stat
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from backend.services import archive

CHANNELS = ["vehicle_speed_kmh", "gear"]


@pytest.fixture(scope="module")
def finished(backend):
    r = backend.client().post("/api/runs", json={"scenario": "ftp75", "clock": "batch", "duration_s": 5})
    assert r.status_code == 201, r.text
    run = backend.wait_run(r.json()["id"])
    assert run["state"] == "finished", run["reason"]
    return run


def plain(backend) -> httpx.Client:
    return httpx.Client(base_url=backend.url, timeout=120)  # no header: what a browser link or `rerun URL` sends


def ticket(backend, token, run_id, **body) -> str:
    r = backend.client(token).post(f"/api/runs/{run_id}/tickets", json=body)
    assert r.status_code == 201, r.text
    return r.json()["url"]


def test_a_token_in_the_url_is_refused_everywhere(backend, finished):
    with plain(backend) as c:
        for path in ("/api/runs", f"/api/runs/{finished['id']}", f"/api/runs/{finished['id']}/mcap",
                     f"/api/runs/{finished['id']}/csv", "/api/me"):
            r = c.get(path, params={"token": backend.admin_token})
            assert r.status_code == 401, (path, r.status_code)


def test_a_ticket_is_good_for_its_one_file_and_query_only(backend, finished):
    run_id = finished["id"]
    viewer = backend.token("viewer", "dl-viewer")
    url = ticket(backend, viewer, run_id, kind="csv", rate_hz=20, channels=CHANNELS)
    assert viewer not in url and "token" not in url
    with plain(backend) as c:
        r = c.get(url)
        assert r.status_code == 200, r.text
        assert r.text.splitlines()[0] == "time_s,vehicle_speed_kmh,gear"  # the schema's order
        assert len(r.text.splitlines()) > 5 * 20  # 20 Hz over the 5 s (and the teardown)
        signed = url.split("ticket=")[1]
        for other in (f"/api/runs/{run_id}/csv?rate_hz=20&channels=gear&ticket={signed}",  # other channels
                      f"/api/runs/{run_id}/csv?rate_hz=100&channels=vehicle_speed_kmh,gear&ticket={signed}",
                      f"/api/runs/{run_id}/mcap?ticket={signed}",  # another file
                      f"{url[:-3]}{'A' if url[-3] != 'A' else 'B'}{url[-2:]}"):  # tampered
            assert c.get(other).status_code == 401, other
        # the same query spelt otherwise is the same export, so the ticket holds
        respelt = f"/api/runs/{run_id}/csv?rate_hz=20.0&channels=gear,vehicle_speed_kmh,gear&ticket={signed}"
        assert c.get(respelt).status_code == 200
        mcap = c.get(ticket(backend, viewer, run_id, kind="mcap"))
        assert mcap.status_code == 200
        assert mcap.content == (Path(backend.settings.runs_dir) / run_id / "run.mcap").read_bytes()
        viewer_id = next(t["id"] for t in backend.client().get("/api/tokens").json() if t["name"] == "dl-viewer")
        assert backend.client().delete(f"/api/tokens/{viewer_id}").status_code == 200
        assert c.get(url).status_code == 401  # a revoked token's tickets are dead with it


def test_an_expired_ticket_or_one_not_signed_by_the_server_is_refused(backend, finished):
    run_id = finished["id"]
    key_file = backend.settings.data_dir / "ticket-key"
    assert stat.S_IMODE(os.stat(key_file).st_mode) == 0o600
    admin_id = backend.client().get("/api/tokens").json()[0]["id"]

    def forge(key: bytes, expires: float) -> str:
        payload = base64.urlsafe_b64encode(json.dumps([run_id, "mcap", "", admin_id, "admin", int(expires)])
                                           .encode()).rstrip(b"=")
        sig = base64.urlsafe_b64encode(hmac.digest(key, payload, "sha256")).rstrip(b"=")
        return f"/api/runs/{run_id}/mcap?ticket={payload.decode()}.{sig.decode()}"

    key = key_file.read_bytes()
    with plain(backend) as c:
        assert c.get(forge(key, time.time() + 60)).status_code == 200  # the forgery recipe is right...
        assert c.get(forge(key, time.time() - 1)).status_code == 401  # ...expired
        assert c.get(forge(os.urandom(32), time.time() + 60)).status_code == 401  # not the server's key
    assert backend.client(None).post(f"/api/runs/{run_id}/tickets", json={"kind": "mcap"}).status_code == 401


def test_five_spellings_make_one_export_and_concurrent_first_requests_all_succeed(backend, finished):
    run_id = finished["id"]
    folder = Path(backend.settings.runs_dir) / run_id
    spellings = [("50", "gear,vehicle_speed_kmh"), ("50.0", "vehicle_speed_kmh,gear"),
                 ("5e1", " gear , vehicle_speed_kmh "), ("50", "gear,,vehicle_speed_kmh,gear"),
                 ("50.000", "time_s,vehicle_speed_kmh,gear")]
    before = set(folder.iterdir())

    def get(kind: str, params: dict | None = None) -> httpx.Response:
        with httpx.Client(base_url=backend.url, timeout=300,
                          headers={"Authorization": f"Bearer {backend.admin_token}"}) as c:
            return c.get(f"/api/runs/{run_id}/{kind}", params=params)

    with concurrent.futures.ThreadPoolExecutor(len(spellings)) as pool:  # all at once: each one is a first
        answers = list(pool.map(lambda q: get("csv", {"rate_hz": q[0], "channels": q[1]}), spellings))
        assert [r.status_code for r in answers] == [200] * len(spellings), [r.text[:200] for r in answers]
        assert len({r.content for r in answers}) == 1
        made = set(folder.iterdir()) - before
        assert len(made) == 1 and next(iter(made)).suffix == ".csv", made
        answers = list(pool.map(lambda _: get("mf4"), range(4)))
    assert [r.status_code for r in answers] == [200] * 4, [r.text[:200] for r in answers]
    assert len({hashlib.sha256(r.content).hexdigest() for r in answers}) == 1
    assert not [p for p in folder.iterdir() if p.name.startswith(".tmp")]  # no temporary file left


@pytest.mark.parametrize("query, field", [
    ({"rate_hz": "nan"}, "rate_hz"), ({"rate_hz": "1e400"}, "rate_hz"), ({"rate_hz": "3000"}, "rate_hz"),
    ({"rate_hz": "33.3"}, "rate_hz"), ({"channels": ",, ,"}, "channels"), ({"channels": "gear,nope"}, "nope"),
])
def test_a_bad_csv_request_is_a_422_naming_it(backend, finished, query, field):
    r = backend.client().get(f"/api/runs/{finished['id']}/csv", params=query)
    assert r.status_code == 422, r.text
    assert field in r.text


@pytest.fixture(scope="module")
def mixed_rates(backend):
    """A batch run archived with 250 Hz (engine, output_dyno) and 50 Hz (driver, road) topics."""
    sc = {"name": "mixed-rates", "cycle": "ftp75",
          "recording": {"rate_hz": 100, "archive_hz": {"engine": 250, "output_dyno": 250, "driver": 50, "road": 50}}}
    r = backend.client().post("/api/runs", json={"scenario": sc, "clock": "batch", "duration_s": 3})
    assert r.status_code == 201, r.text
    run = backend.wait_run(r.json()["id"])
    assert run["state"] == "finished", run["reason"]
    mcap = Path(backend.settings.runs_dir) / run["id"] / "run.mcap"
    rates = {t: rate for t, (rate, _) in archive.topic_layout(mcap).items()}
    assert rates["engine"] == rates["output_dyno"] == 250 and rates["driver"] == rates["road"] == 50, rates
    return run, archive.read_topics(mcap)


def test_a_csv_export_at_100_hz_of_a_run_with_250_hz_and_50_hz_topics_has_no_empty_cell(backend, mixed_rates):
    run, topics = mixed_rates
    r = backend.client().get(f"/api/runs/{run['id']}/csv", params={"rate_hz": 100})
    assert r.status_code == 200, r.text
    lines = list(csv.reader(io.StringIO(r.text)))
    header, body = lines[0], lines[1:]
    assert len(body) > 3 * 100 and not [(i, row) for i, row in enumerate(body) if "" in row]
    ticks = np.rint(np.array([float(row[0]) for row in body]) / archive.TICK_S).astype(np.int64)
    assert set(np.diff(ticks)) == {40}  # 100 Hz
    first = min(a["time_s"][0] for a in topics.values())
    last = max(a["time_s"][-1] for a in topics.values())
    assert ticks[0] * archive.TICK_S - first < 0.01 and last - ticks[-1] * archive.TICK_S < 0.01  # the run's span
    col = {name: np.array([float(row[j]) for row in body]) for j, name in enumerate(header)}
    for topic, name in (("engine", "engine_speed_rpm"), ("output_dyno", "halfshaft_torque_left_nm"),
                        ("road", "grade_pct")):  # continuous: between the samples on the line through them
        a = topics[topic]
        expect = np.interp(ticks * archive.TICK_S, a["time_s"], a[name])
        assert np.allclose(col[name], expect, rtol=1e-12, atol=1e-9), name
    for topic, name in (("driver", "selector"), ("engine", "misfire_cylinder")):  # discrete: held, not blended
        a = topics[topic]
        k = np.rint(a["time_s"] / archive.TICK_S).astype(np.int64)
        held = a[name][np.maximum(np.searchsorted(k, ticks, side="right") - 1, 0)]
        assert np.array_equal(col[name], held) and set(col[name]) <= set(a[name]), name
