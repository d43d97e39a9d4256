"""`til worker`: standalone (one scenario, summary on stdout) or serving a backend over ZeroMQ.

Serving: the worker owns time. Between runs it polls its command socket every millisecond; during a run
the tick loop polls it every tick, so an e-stop takes effect on the tick after it arrives. The watchdog:
during a run, no message from the backend for watchdog_s starts a safe stop (aborted, "watchdog"); the
backend sends `heartbeat` to keep it alive. Both sockets are CURVE servers that let only the backend's key
in (worker/link_keys.py), so nobody else can command the worker, keep its watchdog fed or take its trace.

An e-stop is effective in every state and latches (load and start refused until `reset`). The worker takes
names and inline data from the network, never file paths. It dies with its parent (the backend that spawned
it: parent-death signal, then a safe stop) and one data folder has one worker (an exclusive lock file).
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import json
import os
import signal
import sys
import time
from pathlib import Path

from rt_worker import cycles, paramset, safety
from rt_worker import scenario as scenario_mod
from rt_worker.worker import contract as c
from rt_worker.worker import ipc, link_keys
from rt_worker.worker.can_bus import BusConfig
from rt_worker.worker.loading import LoadProgress
from rt_worker.worker.runner import StateMachine, WorkerRun

COMMANDS_PER_TICK = 2  # during a run; an e-stop queued behind a flood still lands within a few ticks


def run_standalone(scenario: str, clock: str, duration_s: float | None, bench: str, can: str | None,
                   bench_address=None, max_lost: int = 8) -> dict:
    sc = scenario_mod.load(scenario)
    cfg = BusConfig.parse(can) if can else None
    run = WorkerRun(sc, clock, bench, duration_s, can=cfg, bench_address=bench_address, max_lost=max_lost)
    try:
        return run.run()
    finally:
        run.close()


def trusted_scenario(body: str | dict):
    """A scenario from the network: a library name, or inline data naming only library cycles and parameter
    sets. A path (`cycle: /etc/passwd`, a folder as parameter_set) is refused before anything is opened."""
    if isinstance(body, str):
        known = scenario_mod.library()
        if body not in known:
            raise ValueError(f"load: scenario '{body[:100]}' is not in the library ({', '.join(known)}); "
                             "send other scenarios inline")
        return scenario_mod.load(body)
    cycle, pset = body.get("cycle"), body.get("parameter_set", "reference")
    if isinstance(cycle, str) and cycle.lower() not in cycles.LIBRARY:
        raise ValueError(f"load: cycle '{cycle[:100]}' is not a library cycle ({', '.join(cycles.LIBRARY)}); "
                         "send other cycles inline")
    if not isinstance(pset, str) or pset not in paramset.list_sets():
        raise ValueError(f"load: parameter_set '{str(pset)[:100]}' is not one of {', '.join(paramset.list_sets())}")
    return scenario_mod.parse(body, "load")


class Server:
    def __init__(self, command_address: str = ipc.COMMAND_ADDRESS, trace_address: str = ipc.TRACE_ADDRESS,
                 watchdog_s: float = 0.5, can: str | None = None, bench_address=None, *,
                 keys: link_keys.LinkKeys):
        self.gate = link_keys.Gate(keys)  # before the sockets: no handshake may pass without the check
        self.commands = ipc.CommandServer(command_address, keys=keys)
        self.trace = ipc.TracePublisher(trace_address, keys=keys)
        self.watchdog_s = watchdog_s
        self.can = can
        self.bench_address = bench_address
        self.sm = StateMachine(on_event=self.trace.publish_event)
        self.run: WorkerRun | None = None
        self.last_summary: dict | None = None
        self.start_requested = False
        self.estop_latched: dict | None = None  # {"reason", "user", "wall_time"} until reset
        self.quit = False

    def _event(self, **ev) -> None:
        run = self.run
        self.trace.publish_event({"type": "operator", **ev, "wall_time": time.time(),
                                  "sim_time_s": run.command_tick * c.TICK_PERIOD_S if run is not None else None})

    def _unload(self, why: str) -> None:
        """A loaded run that never started goes away (the bench never moved)."""
        if self.run is not None:
            self.run.close()
            self.run = None
        if self.sm.state == "ready":
            self.sm.to("idle", why)

    def handle(self, cmd: c.Command) -> c.Reply:
        name = cmd.cmd
        run = self.run
        running = self.sm.state in ("running", "stopping")
        if name == "heartbeat":
            return c.Reply()
        if name == "status":
            out = c.StatusReply(state=self.sm.state, estop_latched=self.estop_latched)
            if run is not None:
                out = out.model_copy(update=dict(sim_time_s=run.tick_now * c.TICK_PERIOD_S, tick=run.tick_now,
                                                 timing=run.lateness.summary(), ipc=self.trace.stats))
            if self.last_summary is not None and not running:
                out = out.model_copy(update={"summary": self.last_summary})
            return out
        if name == "estop":
            return self._estop(cmd, running)
        if name == "reset":
            was, self.estop_latched = self.estop_latched, None
            if was is not None:
                self._event(action="reset", user=cmd.user)
            return c.ResetReply(state=self.sm.state, was_latched=was is not None)
        if name in ("load", "start") and self.estop_latched is not None:
            raise RuntimeError(f"{name}: e-stop latched ({self.estop_latched['reason']}): reset it first")
        if name == "load":
            if running:
                raise RuntimeError(f"load: a run is {self.sm.state}")
            can = BusConfig.parse(self.can) if self.can else None
            # the new run is built before the old one goes: a load that fails leaves the loaded run as it was.
            # Its events (its `loading` progress, the "ready" one from inside the build) carry the new run id.
            old_id, self.trace.run_id = self.trace.run_id, cmd.run_id
            progress = LoadProgress(self.trace.publish_event, log=_log)
            try:
                sc = trusted_scenario(cmd.scenario)
                new = WorkerRun(sc, cmd.clock, cmd.bench, cmd.duration_s, can=can, bench_address=self.bench_address,
                                publisher=self.trace, machine=self.sm, watchdog_s=self.watchdog_s,
                                progress=progress)
            except BaseException:
                self.trace.run_id = old_id
                raise
            if self.run is not None:
                self.run.close()
            self.run = new
            self.last_summary = None
            return c.LoadReply(state=self.sm.state, scenario=sc.name, trace_seq=self.trace.next_seq)
        if name == "start":
            if self.sm.state != "ready" or run is None:
                raise RuntimeError(f"start: state is {self.sm.state}, load a scenario first")
            self.start_requested = True
            return c.StateReply(state="running")
        if name == "stop":
            if self.start_requested or self.sm.state == "ready":  # loaded, or started in this same batch
                self.start_requested = False
                self._event(action="stop", reason=cmd.reason, user=cmd.user)
                self._unload(f"stopped before the start ({cmd.reason})")
                return c.StopReply(state=self.sm.state, cancelled="start")
            if not running:
                raise RuntimeError(f"stop: no run in progress (state {self.sm.state})")
            run.request_stop(safety.R_STOP)
            self._event(action="stop", reason=cmd.reason, user=cmd.user)
            return c.StopReply(state=self.sm.state)
        if name == "set":
            if run is None:
                raise RuntimeError("set: no run loaded")
            run.set_value(cmd.name, cmd.value)
            self._event(action="set", name=cmd.name, value=cmd.value, user=cmd.user)
            return c.SetReply(name=cmd.name, value=cmd.value)
        if name == "shutdown":
            if running:
                run.request_stop(safety.R_STOP)
            self.quit = True
            return c.Reply()
        raise RuntimeError(f"{name}: not handled")

    def _estop(self, cmd: c.Estop, running: bool) -> c.EstopReply:
        """Whatever the state: latch, then stop what moves and unload what is loaded."""
        self.estop_latched = {"reason": cmd.reason, "user": cmd.user, "wall_time": time.time()}
        if running:
            self.run.request_stop(safety.R_ESTOP)
            effect = "fast stop"
        elif self.start_requested or self.sm.state == "ready":
            self.start_requested = False
            effect = "unloaded before the start"
        else:
            effect = "nothing was moving"
        self._event(action="estop", reason=cmd.reason, user=cmd.user, effect=effect)
        if effect == "unloaded before the start":
            self._unload(f"e-stop before the start ({cmd.reason})")
        return c.EstopReply(latched=True, effect=effect, state=self.sm.state)

    def stop_and_quit(self, why: str) -> None:
        """The backend is gone (SIGTERM, the parent-death signal, or a new parent): stop safely, then exit."""
        if self.sm.state in ("running", "stopping"):
            self.run.request_stop(safety.R_WATCHDOG)
        self.start_requested = False
        self.quit = True
        print(f"til worker: {why}: stopping safely, then exiting", file=sys.stderr, flush=True)

    def serve_forever(self, parent_pid: int | None = None) -> None:
        """Serve until `shutdown`, SIGTERM, or (with parent_pid) the parent's death."""
        commands = self.commands
        # a signal handler runs between bytecodes of the loop: it asks for the safe stop, the loop finishes it
        signal.signal(signal.SIGTERM, lambda *_: self.stop_and_quit("SIGTERM"))
        try:
            while not self.quit:
                if parent_pid is not None and os.getppid() != parent_pid:
                    self.stop_and_quit(f"parent {parent_pid} is gone")
                    break
                try:
                    commands.poll(self.handle)
                except Exception as e:  # noqa: BLE001 - a handler bug was answered; the worker keeps serving
                    self.trace.publish_event({"type": "error", "error": f"{e.__class__.__name__}: {e}"})
                if self.start_requested and not self.quit:
                    self.start_requested = False
                    self.last_summary = self.run.run(poll=lambda: commands.poll(self.handle, COMMANDS_PER_TICK),
                                                     heartbeat=lambda: commands.last_message_monotonic)
                    self.trace.publish_event({"type": "summary", "summary": _jsonable(self.last_summary)})
                    continue
                time.sleep(0.001)
        finally:
            self.close()

    def close(self) -> None:
        if self.run is not None:
            self.run.close()
        self.commands.close()
        self.trace.close()
        self.gate.close()


def _log(line: str) -> None:
    """A line for the worker's log (its stderr: the backend's DATA/worker.log)."""
    print(line, file=sys.stderr, flush=True)


def die_with_parent(parent_pid: int) -> None:
    """Linux: SIGTERM when the parent dies (prctl PR_SET_PDEATHSIG), so a backend killed with -9 does not leave
    its worker taking commands; the serve loop also compares getppid() (other systems, and the race before
    the prctl)."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG
    if os.getppid() != parent_pid:
        raise SystemExit(f"til worker: parent {parent_pid} is already gone")


class InstanceLock(contextlib.AbstractContextManager):
    """One worker per lock file (an exclusive flock, released by the kernel when the process dies, however
    it dies). The file says which process holds it."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(self._fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(self._fd)
            raise SystemExit(f"til worker: another worker (pid {holder}) holds {self.path}") from None
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, f"{os.getpid()}\n".encode(), 0)

    def __exit__(self, *exc) -> None:
        os.close(self._fd)


def _jsonable(d):
    return json.loads(json.dumps(d, default=float))
