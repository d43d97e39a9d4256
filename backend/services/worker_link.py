"""The backend's side of the ZeroMQ boundary: one RT worker, spawned here or reached at an address.

Threads, each with one job, so that no request handler ever touches a socket by itself:
- the receiver owns the PULL socket and hands every trace block, CAN batch and event to the run manager in
  the order the worker sent them;
- the keeper sends the heartbeat the worker's watchdog waits for, and finds out when the worker is gone:
  the spawned process exited (it knows at once, with the exit code), or a remote one stopped answering.
Commands (load, start, stop, estop, set, status) go through `call`, serialised by a lock (a zmq socket must
not be used by two threads at once).
"""

from __future__ import annotations

import contextlib
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from rt_worker.worker.ipc import WorkerClient


class WorkerUnavailable(RuntimeError):
    """No worker to talk to (not started, gone, or not answering)."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _exit_reason(code: int) -> str:
    if code < 0:
        try:
            return f"worker process killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"worker process killed by signal {-code}"
    return f"worker process exited with code {code}"


class WorkerLink:
    def __init__(self, *, command_address: str | None, trace_address: str | None, watchdog_s: float,
                 heartbeat_s: float, lost_after_s: float, log_path: Path,
                 on_trace: Callable[[str, dict, object], None], on_lost: Callable[[str], None]):
        self.spawn = command_address is None
        self.command_address, self.trace_address = command_address, trace_address
        self.watchdog_s, self.heartbeat_s, self.lost_after_s = watchdog_s, heartbeat_s, lost_after_s
        self.log_path = log_path
        self.on_trace, self.on_lost = on_trace, on_lost
        self.proc: subprocess.Popen | None = None
        self.client: WorkerClient | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.connected = False
        self.lost_reason: str | None = None
        self.last_answer = 0.0
        self.restarts = 0

    # -- lifetime ------------------------------------------------------------------------------------

    def start(self) -> None:
        self._connect()
        for target in (self._receive_loop, self._keep_loop):
            t = threading.Thread(target=target, name=f"worker-{target.__name__}", daemon=True)
            t.start()
            self._threads.append(t)

    def _connect(self) -> None:
        if self.spawn:
            cmd_port, trace_port = _free_port(), _free_port()
            self.command_address = f"tcp://127.0.0.1:{cmd_port}"
            self.trace_address = f"tcp://127.0.0.1:{trace_port}"
            log = open(self.log_path, "ab")  # noqa: SIM115 - the child owns it from here
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "rt_worker.cli", "worker", "--serve", "--command-address",
                 self.command_address, "--trace-address", self.trace_address, "--watchdog", str(self.watchdog_s)],
                stdout=log, stderr=log, stdin=subprocess.DEVNULL)
            log.close()
        with self._lock:
            if self.client is not None:
                self.client.close()
            self.client = WorkerClient(self.command_address, self.trace_address, timeout_s=2.0)
        self.lost_reason = None
        self.last_answer = time.monotonic()
        self.connected = self._wait_answer(30.0 if self.spawn else 2.0)  # a remote one may come later

    def _wait_answer(self, within_s: float) -> bool:
        deadline = time.monotonic() + within_s
        while time.monotonic() < deadline and not self._stop.is_set():
            if self.proc is not None and self.proc.poll() is not None:
                return False
            try:
                self.call("heartbeat", timeout_s=0.5)
                return True
            except WorkerUnavailable:
                continue
        return False

    def close(self) -> None:
        self._stop.set()
        with contextlib.suppress(WorkerUnavailable):
            if self.connected:
                self.call("shutdown", timeout_s=1.0)
        for t in self._threads:
            t.join(timeout=3.0)
        if self.proc is not None:
            try:
                self.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        with self._lock:
            if self.client is not None:
                self.client.close()
                self.client = None

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None and self.proc.poll() is None else None

    # -- commands -------------------------------------------------------------------------------------

    def call(self, cmd: str, timeout_s: float = 2.0, **args) -> dict:
        """The worker's reply (ok true or false); WorkerUnavailable when there is none."""
        with self._lock:
            if self.client is None:
                raise WorkerUnavailable("no worker connected")
            self.client.timeout_s = timeout_s
            try:
                reply = self.client.call(cmd, **args)
            except TimeoutError:
                raise WorkerUnavailable(f"the worker did not answer '{cmd}' within {timeout_s} s") from None
        self.last_answer = time.monotonic()
        return reply

    # -- threads --------------------------------------------------------------------------------------

    def _receive_loop(self) -> None:
        while not self._stop.is_set():
            client = self.client
            if client is None:
                time.sleep(0.05)
                continue
            try:
                msg = client.recv(0.1)
            except Exception as e:  # noqa: BLE001 - a malformed message must not end the receiver
                self.on_trace("error", {"type": "error", "error": f"trace: {e}"}, None)
                continue
            if msg is not None:
                self.on_trace(*msg)

    def _keep_loop(self) -> None:
        while not self._stop.wait(self.heartbeat_s):
            if self.proc is not None:
                code = self.proc.poll()
                if code is not None:
                    self._lost(_exit_reason(code))
                    continue
            if self._lock.locked():  # a long call (a load that compiles) is in flight: it proves life itself
                continue
            try:
                self.call("heartbeat", timeout_s=max(self.heartbeat_s, 0.5))
                self.connected = True
            except WorkerUnavailable:
                if self.connected and time.monotonic() - self.last_answer > self.lost_after_s:
                    self._lost(f"worker not answering for {self.lost_after_s} s")

    def _lost(self, reason: str) -> None:
        self.connected = False
        self.lost_reason = reason
        self.on_lost(reason)
        if self.spawn and not self._stop.is_set():  # a spawned worker is restarted for the next run
            self.restarts += 1
            self._connect()
        elif not self.spawn:
            self.last_answer = time.monotonic()  # report a silent remote worker once per silence
