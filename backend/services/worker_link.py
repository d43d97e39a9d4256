"""The backend's side of the ZeroMQ boundary: one RT worker, spawned here or reached at an address.

Threads, each with one job, so that no request handler ever touches a socket by itself:
- the receiver owns the PULL socket and hands every trace block, CAN batch and event to the run manager in
  the order the worker sent them;
- the keeper sends the heartbeat the worker's watchdog waits for, and finds out when the worker is gone:
  the spawned process exited (it knows at once, with the exit code), or a remote one stopped answering.
Commands (load, start, stop, set, status: the typed models of rt_worker/worker/contract.py, answered by their typed
replies) go through `call`, serialised by a lock (a zmq socket must not be
used by two threads at once). The e-stop (and a stop) has a socket and a lock of its own (`priority_call`):
a load that compiles for a minute holds the command lock, and an e-stop must never wait behind it.

Every socket is a CURVE client with the backend's key (rt_worker/worker/link_keys.py); the spawned worker
gets the key folder, this process's pid (it dies with us) and a lock file (one worker per data folder: an
old worker still holding it is stopped before a new one is spawned).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from rt_worker.worker import contract as c
from rt_worker.worker import link_keys
from rt_worker.worker.ipc import WorkerClient

OLD_WORKER_STOP_S = 35.0  # an old worker asked to go gets this long for its safe stop (its teardown limit is 30 s)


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
                 heartbeat_s: float, lost_after_s: float, log_path: Path, keys_dir: Path,
                 on_trace: Callable[[str, dict, object], None], on_lost: Callable[[str], None]):
        self.spawn = command_address is None
        # made on first start; a remote worker gets a copy of the folder (or shares it, as in docker-compose)
        self.keys = link_keys.ensure(keys_dir)
        self.lock_path = log_path.parent / "worker.lock"
        self.command_address, self.trace_address = command_address, trace_address
        self.watchdog_s, self.heartbeat_s, self.lost_after_s = watchdog_s, heartbeat_s, lost_after_s
        self.log_path = log_path
        self.on_trace, self.on_lost = on_trace, on_lost
        self.proc: subprocess.Popen | None = None
        self.client: WorkerClient | None = None
        self.priority: WorkerClient | None = None
        self._lock = threading.Lock()
        self._priority_lock = threading.Lock()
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
            self._end_old_worker()
            cmd_port, trace_port = _free_port(), _free_port()
            self.command_address = f"tcp://127.0.0.1:{cmd_port}"
            self.trace_address = f"tcp://127.0.0.1:{trace_port}"
            log = open(self.log_path, "ab")  # noqa: SIM115 - the child owns it from here
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "rt_worker.cli", "worker", "--serve", "--command-address",
                 self.command_address, "--trace-address", self.trace_address, "--watchdog", str(self.watchdog_s),
                 "--keys", str(self.keys.folder), "--lock-file", str(self.lock_path),
                 "--parent-pid", str(os.getpid())],
                stdout=log, stderr=log, stdin=subprocess.DEVNULL)
            log.close()
        with self._lock, self._priority_lock:
            for old in (self.client, self.priority):
                if old is not None:
                    old.close()
            self.client = WorkerClient(self.command_address, self.trace_address, timeout_s=2.0, keys=self.keys)
            self.priority = WorkerClient(self.command_address, None, timeout_s=2.0, keys=self.keys)
        self.lost_reason = None
        self.last_answer = time.monotonic()
        self.connected = self._wait_answer(30.0 if self.spawn else 2.0)  # a remote one may come later

    def _end_old_worker(self) -> None:
        """No new worker while an old one lives (ours that stopped answering, or one a crashed backend left):
        SIGTERM (it stops safely, then exits), SIGKILL after OLD_WORKER_STOP_S; its lock file tells its pid."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(OLD_WORKER_STOP_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if not self.lock_path.exists():
            return
        deadline = time.monotonic() + OLD_WORKER_STOP_S
        signalled = False
        while True:
            with open(self.lock_path, "rb") as f:
                try:
                    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    return  # nobody holds it (closing the file releases it for the new worker)
                except BlockingIOError:
                    text = f.read(32).decode(errors="replace").strip()
            pid = int(text) if text.isdigit() else None
            if pid is None:
                raise WorkerUnavailable(f"{self.lock_path} is held by an unknown process")
            with contextlib.suppress(ProcessLookupError):
                if not signalled:
                    os.kill(pid, signal.SIGTERM)
                    signalled = True
                elif time.monotonic() > deadline:
                    os.kill(pid, signal.SIGKILL)
            time.sleep(0.1)

    def _wait_answer(self, within_s: float) -> bool:
        deadline = time.monotonic() + within_s
        while time.monotonic() < deadline and not self._stop.is_set():
            if self.proc is not None and self.proc.poll() is not None:
                return False
            try:
                self.call(c.Heartbeat(), timeout_s=0.5)
                return True
            except WorkerUnavailable:
                continue
        return False

    def close(self) -> None:
        """Shut the worker down (on the priority socket: a load may hold the command lock for minutes); a
        spawned one gets OLD_WORKER_STOP_S for a safe stop of a run in progress, then it is killed."""
        self._stop.set()
        with contextlib.suppress(WorkerUnavailable):
            if self.connected:
                self.priority_call(c.Shutdown(), timeout_s=1.0)
        for t in self._threads:
            t.join(timeout=3.0)
        if self.proc is not None:
            try:
                self.proc.wait(timeout=OLD_WORKER_STOP_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for lock, name in ((self._priority_lock, "priority"), (self._lock, "client")):
            if lock.acquire(timeout=2.0):  # a call still in flight (a load) keeps its socket; the exit frees it
                try:
                    client = getattr(self, name)
                    if client is not None:
                        client.close()
                    setattr(self, name, None)
                finally:
                    lock.release()

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None and self.proc.poll() is None else None

    # -- commands -------------------------------------------------------------------------------------

    def call(self, command: c.Command, timeout_s: float = 2.0) -> c.Reply:
        """The worker's typed reply; contract.Refused when it refused (ok false), WorkerUnavailable when there
        is no reply."""
        return self._call(self._lock, "client", command, timeout_s)

    def priority_call(self, command: c.Command, timeout_s: float = 1.0) -> c.Reply:
        """e-stop and stop: their own socket and lock, never behind a load or a status."""
        return self._call(self._priority_lock, "priority", command, timeout_s)

    def _call(self, lock: threading.Lock, client: str, command: c.Command, timeout_s: float) -> c.Reply:
        with lock:
            sock = getattr(self, client)
            if sock is None:
                raise WorkerUnavailable("no worker connected")
            sock.timeout_s = timeout_s
            try:
                reply = sock.send(command)
            except TimeoutError:
                raise WorkerUnavailable(f"the worker did not answer '{command.cmd}' within {timeout_s} s") from None
        self.last_answer = time.monotonic()
        return c.parse_reply(command, reply)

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
                self.call(c.Heartbeat(), timeout_s=max(self.heartbeat_s, 0.5))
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
