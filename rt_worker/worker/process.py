"""`til worker`: standalone (one scenario, summary on stdout) or serving a backend over ZeroMQ.

Serving: the worker owns time. Between runs it polls its command socket every millisecond; during a run
the tick loop polls it every tick, so an e-stop takes effect on the tick after it arrives. The watchdog:
during a run, no message of any kind from the backend for watchdog_s starts a safe stop (aborted,
"watchdog"); the backend sends `heartbeat` to keep it alive.
"""

from __future__ import annotations

import json
import time

from rt_worker import safety
from rt_worker import scenario as scenario_mod
from rt_worker.worker import ipc
from rt_worker.worker.can_bus import BusConfig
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


class Server:
    def __init__(self, command_address: str = ipc.COMMAND_ADDRESS, trace_address: str = ipc.TRACE_ADDRESS,
                 watchdog_s: float = 0.5, can: str | None = None, bench_address=None):
        self.commands = ipc.CommandServer(command_address)
        self.trace = ipc.TracePublisher(trace_address)
        self.watchdog_s = watchdog_s
        self.can = can
        self.bench_address = bench_address
        self.sm = StateMachine(on_event=self.trace.publish_event)
        self.run: WorkerRun | None = None
        self.last_summary: dict | None = None
        self.start_requested = False
        self.quit = False

    def handle(self, cmd) -> dict:
        name = cmd.cmd
        run = self.run
        running = self.sm.state in ("running", "stopping")
        if name == "heartbeat":
            return {}
        if name == "status":
            out = {"state": self.sm.state}
            if run is not None:
                out.update(sim_time_s=run.s.tick * 250e-6, tick=run.s.tick, timing=run.lateness.summary(),
                           ipc=self.trace.stats)
            if self.last_summary is not None and not running:
                out["summary"] = self.last_summary
            return out
        if name == "load":
            if running:
                raise RuntimeError(f"load: a run is {self.sm.state}")
            sc = scenario_mod.load(cmd.scenario) if isinstance(cmd.scenario, str) else \
                scenario_mod.parse(cmd.scenario, "load")
            can = BusConfig.parse(self.can) if self.can else None
            # the new run is built before the old one goes: a load that fails leaves the loaded run as it was.
            # Its events (the "ready" one comes from inside the build) already carry the new run id.
            old_id, self.trace.run_id = self.trace.run_id, cmd.run_id
            try:
                new = WorkerRun(sc, cmd.clock, cmd.bench, cmd.duration_s, can=can, bench_address=self.bench_address,
                                publisher=self.trace, machine=self.sm, watchdog_s=self.watchdog_s)
            except BaseException:
                self.trace.run_id = old_id
                raise
            if self.run is not None:
                self.run.close()
            self.run = new
            self.last_summary = None
            return {"state": self.sm.state, "scenario": sc.name, "trace_seq": self.trace.next_seq}
        if name == "start":
            if self.sm.state != "ready" or run is None:
                raise RuntimeError(f"start: state is {self.sm.state}, load a scenario first")
            self.start_requested = True
            return {"state": "running"}
        if name in ("stop", "estop"):
            if self.start_requested:  # start and stop in one batch of commands: the run never starts
                self.start_requested = False
                return {"state": self.sm.state, "cancelled": "start"}
            if not running:
                raise RuntimeError(f"{name}: no run in progress (state {self.sm.state})")
            code = safety.R_STOP if name == "stop" else safety.R_ESTOP
            run.request_stop(code)
            self.trace.publish_event({"type": "operator", "action": name, "reason": cmd.reason,
                                      "user": cmd.user, "sim_time_s": run.s.tick * 250e-6,
                                      "wall_time": time.time()})
            return {"state": self.sm.state}
        if name == "set":
            if run is None:
                raise RuntimeError("set: no run loaded")
            run.set_value(cmd.name, cmd.value)
            self.trace.publish_event({"type": "operator", "action": "set", "name": cmd.name, "value": cmd.value,
                                      "user": cmd.user, "sim_time_s": run.s.tick * 250e-6, "wall_time": time.time()})
            return {"name": cmd.name, "value": cmd.value}
        if name == "shutdown":
            if running:
                run.request_stop(safety.R_STOP)
            self.quit = True
            return {}
        raise RuntimeError(f"{name}: not handled")

    def serve_forever(self) -> None:
        commands = self.commands
        try:
            while not self.quit:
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


def _jsonable(d):
    return json.loads(json.dumps(d, default=float))
