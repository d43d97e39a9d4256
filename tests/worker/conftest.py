"""A worker serving over ZeroMQ (`til worker --serve`, a real subprocess with its own CURVE keys) and the
backend's side of it: the tests speak as the backend, with the keys."""

import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from rt_worker.worker import link_keys
from rt_worker.worker.ipc import WorkerClient

TIL = [sys.executable, "-m", "rt_worker.cli"]
SCENARIO = "shift-quality"


def tcp_address() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp://127.0.0.1:{s.getsockname()[1]}"


@dataclass
class Served:
    proc: subprocess.Popen
    client: WorkerClient
    cmd: str
    trace: str
    keys: link_keys.LinkKeys

    def load_and_start(self, duration=30.0, clock="realtime"):
        r = self.client.call("load", scenario=SCENARIO, clock=clock, duration_s=duration)
        assert r["ok"], r
        assert self.client.call("start")["ok"]

    def events_until(self, pred, timeout_s=20.0):
        """(events, trace blocks) received until an event satisfies pred."""
        events, blocks = [], []
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            msg = self.client.recv(0.5)
            if msg is None:
                continue
            kind, head, rows = msg
            if kind == "trace":
                blocks.append(rows)
            else:
                events.append(head)
                if pred(head):
                    return events, blocks
        raise AssertionError(f"no such event within {timeout_s} s; got {events}")


def serve(folder: Path, *extra: str) -> Served:
    cmd, trace = tcp_address(), tcp_address()
    keys = link_keys.ensure(folder / "keys")
    p = subprocess.Popen([*TIL, "worker", "--serve", "--command-address", cmd, "--trace-address", trace,
                          "--watchdog", "0.3", "--keys", str(keys.folder), *extra], stderr=subprocess.DEVNULL)
    client = WorkerClient(cmd, trace, timeout_s=120.0, keys=keys)
    assert client.call("status")["state"] == "idle"
    return Served(p, client, cmd, trace, keys)


@pytest.fixture
def serve_worker(tmp_path):
    """serve_worker(*extra_args) -> Served; every worker made is killed at the end."""
    made = []

    def make(*extra: str) -> Served:
        made.append(serve(tmp_path / f"w{len(made)}", *extra))
        return made[-1]

    yield make
    for s in made:
        s.client.close()
        s.proc.kill()
        s.proc.wait()


@pytest.fixture
def served(serve_worker):
    return serve_worker()
