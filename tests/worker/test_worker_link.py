"""The worker's command path trusts only the backend (issue 12): intruders without the keys (another OS user,
or a peer with a key of its own) get no reply, change nothing, take no trace and cannot feed the watchdog;
`load` takes names, never paths; the e-stop works and latches in every state; the worker dies with its
parent and one lock file has one worker. Real subprocesses and sockets."""

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zmq

from rt_worker.worker.ipc import MAX_MESSAGE_BYTES, MessageTooLarge, WorkerClient

SCENARIO = "shift-quality"
TIL = [sys.executable, "-m", "rt_worker.cli"]

INTRUDER = Path(__file__).resolve().parents[1] / "intruder.py"


def _as_nobody() -> list[str]:
    if os.geteuid() != 0:
        pytest.skip("needs root to run the intruder as another OS user (setpriv)")
    return ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups"]


def test_another_os_user_without_the_keys_gets_no_reply_changes_nothing_and_takes_no_trace(served):
    intruder = subprocess.Popen([*_as_nobody(), sys.executable, str(INTRUDER), served.cmd, served.trace,
                                 str(served.keys.folder)], stdout=subprocess.PIPE, text=True, cwd="/")
    try:
        time.sleep(1.5)  # the intruder's load + start are on the wire by now
        assert served.client.call("status")["state"] == "idle"
        served.load_and_start(duration=3.0, clock="batch")  # the backend's run, with the intruder's PULL connected
        seqs = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            msg = served.client.recv(0.5)
            if msg is None:
                continue
            if msg[0] == "trace":
                seqs.append(msg[1]["seq"])
            elif msg[1].get("type") == "summary":
                break
        out = json.loads(intruder.communicate(timeout=30)[0])
    finally:
        intruder.kill()
    assert out == {"keys_readable": False, "replies": False, "trace": False}
    assert seqs and seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # every block reached the backend


def test_a_peer_with_a_key_of_its_own_is_refused_by_the_worker(served):
    public, secret = zmq.curve_keypair()
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.linger = 0
    sock.sndtimeo = 1000
    sock.curve_publickey, sock.curve_secretkey = public, secret
    sock.curve_serverkey = served.keys.worker_public  # the worker's public key leaked: still not enough
    sock.connect(served.cmd)
    with contextlib.suppress(zmq.Again):
        sock.send(json.dumps({"cmd": "load", "scenario": SCENARIO, "clock": "batch", "id": 1}).encode())
    assert sock.poll(2000) == 0
    sock.close()
    assert served.client.call("status")["state"] == "idle"


def test_heartbeats_from_an_intruder_do_not_keep_a_run_going(served):
    stop = threading.Event()

    def intrude():
        plain = zmq.Context.instance().socket(zmq.DEALER)
        plain.linger = 0
        plain.connect(served.cmd)
        while not stop.is_set():
            with contextlib.suppress(zmq.Again):  # a peer that failed the handshake has nobody to send to
                plain.send(b'{"cmd": "heartbeat"}', zmq.NOBLOCK)
            time.sleep(0.02)
        plain.close()

    served.load_and_start(duration=30.0)
    served.events_until(lambda e: e.get("to") == "running")
    t = threading.Thread(target=intrude, daemon=True)
    t.start()
    try:
        # the backend falls silent here; only the intruder beats
        events, _ = served.events_until(lambda e: e.get("to") == "stopping", 10.0)
    finally:
        stop.set()
        t.join()
    assert events[-1]["reason"] == "watchdog"


@pytest.mark.parametrize("body", [
    "/etc/hostname",
    {"name": "x", "cycle": "/etc/passwd"},
    {"name": "x", "cycle": "ftp75", "parameter_set": "/tmp"},
    {"name": "x", "cycle": "ftp75", "parameter_set": "../maps/params/reference"},
])
def test_load_takes_names_and_inline_data_never_paths(served, body):
    reply = served.client.call("load", scenario=body, clock="batch")
    assert reply["ok"] is False and "root:" not in reply["error"]
    hostname = open("/etc/hostname").read().strip()
    assert not hostname or hostname not in reply["error"].replace("/etc/hostname", "")
    assert served.client.call("status")["state"] == "idle"


def test_estop_works_in_every_state_and_latches_until_reset(served):
    c = served.client
    # loaded, not started: unloaded, and the start is refused
    assert c.call("load", scenario=SCENARIO, clock="batch", duration_s=2.0)["ok"]
    r = c.call("estop", reason="test", user="pytest")
    assert r["ok"] and r["latched"] and r["effect"] == "unloaded before the start" and r["state"] == "idle"
    assert "latched" in c.call("start")["error"]
    assert "latched" in c.call("load", scenario=SCENARIO, clock="batch", duration_s=2.0)["error"]
    assert c.call("status")["estop_latched"]["user"] == "pytest"
    # idle: still latches (a press is never refused)
    assert c.call("estop", reason="again")["ok"]
    assert c.call("reset", user="pytest")["was_latched"] is True
    assert c.call("status")["estop_latched"] is None
    # a controlled stop before the start cancels it without latching
    assert c.call("load", scenario=SCENARIO, clock="batch", duration_s=2.0)["ok"]
    r = c.call("stop", reason="changed my mind")
    assert r["ok"] and r["cancelled"] == "start" and r["state"] == "idle"
    assert "load a scenario first" in c.call("start")["error"]
    served.load_and_start(duration=2.0, clock="batch")
    summary = served.events_until(lambda e: e.get("type") == "summary", 120.0)[0][-1]["summary"]
    assert summary["state"] == "finished"


def _gone(pid: int, within_s: float) -> bool:
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
            if open(f"/proc/{pid}/stat").read().split()[2] == "Z":  # exited, not yet reaped by its parent
                return True
        except (ProcessLookupError, FileNotFoundError):
            return True
        time.sleep(0.1)
    return False


def test_the_worker_dies_with_its_parent_and_one_lock_has_one_worker(tmp_path):
    keys, lock = tmp_path / "keys", tmp_path / "worker.lock"
    parent = subprocess.Popen([sys.executable, "-c", (
        "import os, subprocess, sys, time\n"
        f"w = subprocess.Popen({TIL!r} + ['worker', '--serve', '--keys', {str(keys)!r}, '--lock-file', {str(lock)!r},"
        " '--command-address', 'tcp://127.0.0.1:*', '--trace-address', 'tcp://127.0.0.1:*',"
        " '--parent-pid', str(os.getpid())])\n"
        "print(w.pid, flush=True)\n"
        "time.sleep(600)\n")], stdout=subprocess.PIPE, text=True)
    worker_pid = int(parent.stdout.readline())
    deadline = time.monotonic() + 60
    while (not lock.exists() or not lock.read_text().strip()) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert lock.read_text().strip() == str(worker_pid)
    second = subprocess.run([*TIL, "worker", "--serve", "--keys", str(keys), "--lock-file", str(lock),
                             "--command-address", "tcp://127.0.0.1:*", "--trace-address", "tcp://127.0.0.1:*"],
                            capture_output=True, text=True, timeout=60)
    assert second.returncode != 0 and f"another worker (pid {worker_pid})" in second.stderr
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    if not _gone(worker_pid, 10.0):
        os.kill(worker_pid, signal.SIGKILL)
        pytest.fail("the worker outlived its parent by 10 s")


def test_a_command_over_the_message_limit_is_refused_before_it_is_sent(served):
    with pytest.raises(MessageTooLarge, match="over the worker's limit"):
        served.client.call("load", scenario={"name": "big", "description": "x" * MAX_MESSAGE_BYTES})
    assert served.client.call("status")["state"] == "idle"  # the connection is still there


def test_worker_refuses_to_serve_without_keys():
    r = subprocess.run([*TIL, "worker", "--serve", "--command-address", "tcp://127.0.0.1:*"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "--keys" in r.stderr


def test_a_client_without_keys_cannot_reach_a_keyed_worker(served):
    plain = WorkerClient(served.cmd, timeout_s=1.0)
    with pytest.raises(TimeoutError):
        plain.call("status")
    plain.close()
