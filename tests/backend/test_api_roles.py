"""Tokens and roles: no token no access (health aside), a viewer reads and E-stops only, an operator does not
manage tokens, tokens are stored hashed, the first admin token is written 0600."""

from __future__ import annotations

import json
import os
import sqlite3
import stat

import pytest

WRITES = [
    ("post", "/api/runs", {"json": {"scenario": "ftp75"}}),
    ("post", "/api/runs/x/stop", {}),
    ("post", "/api/runs/x/values", {"json": {"name": "grade_pct", "value": 1.0}}),
    ("post", "/api/scenarios", {"json": {"name": "v", "body": {}}}),
    ("put", "/api/scenarios/1", {"json": {"name": "v", "body": {}}}),
    ("delete", "/api/scenarios/1", {}),
    ("post", "/api/schedules", {"json": {"name": "v", "body": {}}}),
    ("put", "/api/schedules/1", {"json": {"name": "v", "body": {}}}),
    ("delete", "/api/schedules/1", {}),
    ("post", "/api/cycles", {"files": {"file": ("a.csv", b"time_s,speed_kmh\n0,0\n1,1\n", "text/csv")}}),
    ("delete", "/api/cycles/a", {}),
]
READS = ["/api/signals", "/api/runs", "/api/scenarios", "/api/scenarios/ftp75", "/api/cycles", "/api/cycles/ftp75",
         "/api/schedules", "/api/parameter-sets", "/api/parameter-sets/reference"]
TOKENS = [("post", "/api/tokens", {"json": {"name": "x", "role": "viewer"}}), ("get", "/api/tokens", {}),
          ("delete", "/api/tokens/1", {})]


@pytest.fixture(scope="module")
def tokens(backend):
    return {role: backend.token(role) for role in ("viewer", "operator")}


@pytest.mark.parametrize("method, path, kw", WRITES + TOKENS + [("get", p, {}) for p in READS])
def test_no_token_or_a_bad_one_gets_401(backend, method, path, kw):
    for token in (None, "til_not-a-token"):
        r = getattr(backend.client(token), method)(path, **kw)
        assert r.status_code == 401, (path, r.text)


def test_health_needs_no_token(backend):
    r = backend.client(None).get("/api/health")
    assert r.status_code == 200 and r.json()["worker"]["connected"] is True


@pytest.mark.parametrize("method, path, kw", WRITES + TOKENS)
def test_a_viewer_cannot_start_change_or_delete_anything(backend, tokens, method, path, kw):
    before = [backend.client().get(p).json() for p in ("/api/runs", "/api/scenarios", "/api/schedules",
                                                        "/api/cycles", "/api/tokens")]
    r = getattr(backend.client(tokens["viewer"]), method)(path, **kw)
    assert r.status_code == 403, (path, r.text)
    assert "operator" in r.text or "admin" in r.text
    after = [backend.client().get(p).json() for p in ("/api/runs", "/api/scenarios", "/api/schedules",
                                                       "/api/cycles", "/api/tokens")]
    assert after == before


@pytest.mark.parametrize("path", READS)
def test_a_viewer_reads(backend, tokens, path):
    assert backend.client(tokens["viewer"]).get(path).status_code == 200


def test_every_role_may_estop_and_an_operator_resets_it(backend, tokens):
    for token in (tokens["viewer"], tokens["operator"], backend.admin_token):
        r = backend.client(token).post("/api/estop")
        assert r.status_code == 200, r.text
        assert r.json()["effective"] is True and r.json()["latched"] is True  # the worker acknowledged it
    assert backend.client(tokens["viewer"]).post("/api/estop/reset").status_code == 403
    assert backend.client(tokens["operator"]).post("/api/estop/reset").status_code == 200


@pytest.mark.parametrize("method, path, kw", TOKENS)
def test_an_operator_cannot_manage_tokens(backend, tokens, method, path, kw):
    assert getattr(backend.client(tokens["operator"]), method)(path, **kw).status_code == 403


def test_tokens_are_shown_once_stored_hashed_and_revocable(backend):
    admin = backend.client()
    made = admin.post("/api/tokens", json={"name": "ci-bot", "role": "operator"}).json()
    token = made["token"]
    assert backend.client(token).get("/api/runs").status_code == 200
    listed = admin.get("/api/tokens").json()
    assert all("token" not in t for t in listed) and any(t["name"] == "ci-bot" for t in listed)
    with sqlite3.connect(backend.settings.data_dir / "catalog.sqlite") as db:
        dump = "\n".join(db.iterdump())
    assert token not in dump and backend.admin_token not in dump
    assert admin.delete(f"/api/tokens/{made['id']}").json()["revoked_at"] is not None
    assert backend.client(token).get("/api/runs").status_code == 401
    assert admin.post("/api/tokens", json={"name": "x", "role": "root"}).status_code == 422


def test_the_first_admin_token_file_is_private(backend):
    path = backend.settings.data_dir / "admin-token"
    mode = stat.S_IMODE(os.stat(path).st_mode)
    assert mode == 0o600, oct(mode)


def test_websocket_needs_a_token(backend):
    import asyncio

    import websockets

    async def go(url):
        async with websockets.connect(url) as ws:
            await ws.recv()

    with pytest.raises(websockets.exceptions.WebSocketException):
        asyncio.run(go(backend.ws_url))
    with pytest.raises(websockets.exceptions.WebSocketException):
        asyncio.run(go(backend.ws_url + "?token=til_wrong"))


def test_revoking_a_token_closes_its_live_websockets_with_4401(backend):
    import asyncio

    import websockets

    admin = backend.client()
    made = admin.post("/api/tokens", json={"name": "ws-watcher", "role": "viewer"}).json()
    other = backend.token("viewer", "ws-bystander")

    async def go():
        async with websockets.connect(f"{backend.ws_url}?token={made['token']}") as ws, \
                websockets.connect(f"{backend.ws_url}?token={other}") as bystander:
            for w in (ws, bystander):
                await w.send(json.dumps({"type": "subscribe", "channels": ["gear"], "points_per_s": 1}))
            while json.loads(await ws.recv())["type"] != "subscribed":
                pass
            r = await asyncio.to_thread(admin.delete, f"/api/tokens/{made['id']}")
            assert r.status_code == 200, r.text
            with pytest.raises(websockets.exceptions.ConnectionClosed) as closed:
                while True:  # a generous bound for a loaded machine: "promptly" is a 4401 at all, not a time
                    await asyncio.wait_for(ws.recv(), timeout=30)
            assert bystander.close_code is None  # another token's session goes on
            return closed.value.rcvd

    rcvd = asyncio.run(go())
    assert rcvd is not None and rcvd.code == 4401 and "revoked" in rcvd.reason
