"""The backend survives its own faults (issue 12, observations 7 and 8): a real `til serve` process with its
spawned worker, its disk filling up, killed with -9 and restarted."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

TIL = [sys.executable, "-m", "til_cli"]
ENDED = ("finished", "aborted", "faulted", "failed")


def free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Serve:
    """`til serve` in a process of its own (optionally behind a command prefix such as prlimit)."""

    def __init__(self, data: Path, *prefix: str):
        self.port = free_port()
        self.data = data
        self.proc = subprocess.Popen([*prefix, *TIL, "serve", "--data", str(data), "--port", str(self.port)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.url = f"http://127.0.0.1:{self.port}"
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{self.url}/api/health", timeout=2).json()["worker"]["connected"]:
                    break
            except httpx.HTTPError:
                pass
            assert self.proc.poll() is None, "til serve exited"
            time.sleep(0.2)
        else:
            raise RuntimeError("til serve did not come up")
        token = (data / "admin-token").read_text().strip()
        self.http = httpx.Client(base_url=self.url, headers={"Authorization": f"Bearer {token}"}, timeout=30)

    def health(self) -> dict:
        return self.http.get("/api/health").json()

    def wait(self, run_id: str, states=ENDED, timeout_s: float = 300) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            run = self.http.get(f"/api/runs/{run_id}").json()
            if run["state"] in states:
                return run
            time.sleep(0.2)
        raise TimeoutError(f"run {run_id} still {run['state']}")

    def close(self) -> None:
        self.http.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def _gone(pid: int, within_s: float) -> bool:
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
            if Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z":
                return True
        except (ProcessLookupError, FileNotFoundError):
            return True
        time.sleep(0.1)
    return False


@pytest.fixture
def serve(tmp_path):
    made = []

    def make(*prefix: str, data: Path | None = None) -> Serve:
        made.append(Serve(data or tmp_path / "data", *prefix))
        return made[-1]

    yield make
    for s in made:
        s.close()


def test_a_full_disk_ends_the_run_aborted_and_says_so(serve):
    # a file-size limit stands in for a full disk: the archive's writes fail with EFBIG part-way through
    s = serve("prlimit", f"--fsize={6_000_000}")
    r = s.http.post("/api/runs", json={"scenario": "ftp75", "clock": "batch", "duration_s": 300.0})
    assert r.status_code == 201, r.text
    run = s.wait(r.json()["id"])
    assert run["state"] == "aborted" and "archive failed" in run["reason"], run
    h = s.health()
    assert h["status"] == "degraded" and any("archive failed" in f["fault"] for f in h["faults"])
    assert h["active_run"] is None
    worker = h["worker"]["pid"]
    s.close()
    assert _gone(worker, 15.0), "the worker outlived the backend's shutdown"


def test_after_kill_9_the_worker_goes_and_a_restart_files_the_crashed_run(serve, tmp_path):
    s = serve()
    r = s.http.post("/api/runs", json={"scenario": "ftp75", "clock": "realtime", "duration_s": 60.0})
    run_id = r.json()["id"]
    s.wait(run_id, states=("running",), timeout_s=120)
    worker = s.health()["worker"]["pid"]
    s.proc.send_signal(signal.SIGKILL)
    s.proc.wait()
    assert _gone(worker, 10.0), "the worker lived on after its backend was killed"
    s2 = serve(data=tmp_path / "data")
    run = s2.http.get(f"/api/runs/{run_id}").json()
    assert run["state"] == "aborted" and "backend restarted" in run["reason"]
    assert s2.health()["worker"]["pid"] not in (None, worker)
    r = s2.http.post("/api/runs", json={"scenario": "ftp75", "clock": "batch", "duration_s": 2.0})
    assert r.status_code == 201, r.text
    assert s2.wait(r.json()["id"])["state"] == "finished"


def test_an_intruder_on_the_spawned_workers_ports_gets_nothing_and_the_estop_still_works(serve):
    """Observation 1 against a real `til serve`: the ports are in the worker's command line for anyone to read."""
    if os.geteuid() != 0:
        pytest.skip("needs root to run the intruder as another OS user (setpriv)")
    s = serve()
    pid = s.health()["worker"]["pid"]
    argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
    cmd, trace, keys = (argv[argv.index(flag) + 1] for flag in ("--command-address", "--trace-address", "--keys"))
    intruder = subprocess.Popen(["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", sys.executable,
                                 str(Path(__file__).resolve().parents[1] / "intruder.py"), cmd, trace, keys],
                                stdout=subprocess.PIPE, text=True, cwd="/")
    try:
        time.sleep(1.0)  # its load and start are on the wire; the backend's own run goes beside its PULL
        r = s.http.post("/api/runs", json={"scenario": "ftp75", "clock": "batch", "duration_s": 20.0})
        assert r.status_code == 201, r.text  # the worker was idle: the intruder's load + start did nothing
        run = s.wait(r.json()["id"])
        out = json.loads(intruder.communicate(timeout=30)[0])
    finally:
        intruder.kill()
    assert out == {"keys_readable": False, "replies": False, "trace": False}
    assert run["state"] == "finished" and run["summary"]["ipc"]["blocks_dropped"] == 0
    assert s.health()["status"] == "ok"
    press = s.http.post("/api/estop").json()
    assert press["effective"] is True and press["latched"] is True
