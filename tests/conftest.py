"""Shared helpers: scenario runs are cached per test session (the physics is deterministic, so one
run can serve several assertions); a real backend for the API and browser tests: `create_app` served by
uvicorn on a free loopback port in a thread, with its own data folder and a real spawned worker process."""

import functools
import socket
import threading
import time
from pathlib import Path

import httpx
import pytest
import uvicorn

from backend.app import create_app
from backend.settings import Settings
from rt_worker import scenario, sim


@functools.cache
def run_library(name: str, duration_s: float | None = None, overrides: tuple = ()):
    sc = scenario.load(name)
    if overrides:
        sc = sc.model_copy(update={"overrides": {**sc.overrides, **dict(overrides)}})
    return sim.simulate(sc, duration_s=duration_s)


@pytest.fixture
def run():
    return run_library


ENDED = ("finished", "aborted", "faulted", "failed")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Backend:
    def __init__(self, data_dir: Path, **settings):
        self.port = free_port()
        self.settings = Settings(data_dir=data_dir, port=self.port, **settings)
        self.app = create_app(self.settings)
        self.server = uvicorn.Server(uvicorn.Config(self.app, host="127.0.0.1", port=self.port, log_level="warning",
                                                    ws_max_size=1 << 20))
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + 120
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("backend did not start")
            time.sleep(0.05)
        self.url = f"http://127.0.0.1:{self.port}"
        self.ws_url = f"ws://127.0.0.1:{self.port}/api/live"
        self.admin_token = (data_dir / "admin-token").read_text().strip()
        self._clients: list[httpx.Client] = []

    def client(self, token: str | None = "admin") -> httpx.Client:
        token = self.admin_token if token == "admin" else token
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        c = httpx.Client(base_url=self.url, headers=headers, timeout=60.0)
        self._clients.append(c)
        return c

    def token(self, role: str, name: str | None = None) -> str:
        r = self.client().post("/api/tokens", json={"name": name or f"test-{role}", "role": role})
        r.raise_for_status()
        return r.json()["token"]

    def wait_run(self, run_id: str, timeout_s: float = 600.0, states=ENDED) -> dict:
        c = self.client()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            run = c.get(f"/api/runs/{run_id}").json()
            if run["state"] in states:
                return run
            time.sleep(0.1)
        raise TimeoutError(f"run {run_id} still {run['state']} after {timeout_s} s")

    def close(self) -> None:
        for c in self._clients:
            c.close()
        self.server.should_exit = True
        self.thread.join(timeout=30)


@pytest.fixture(scope="module")
def backend_factory(tmp_path_factory):
    made = []

    def make(**settings) -> Backend:
        made.append(Backend(tmp_path_factory.mktemp("til-data"), **settings))
        return made[-1]

    yield make
    for b in made:
        b.close()


@pytest.fixture(scope="module")
def backend(backend_factory):
    return backend_factory()
