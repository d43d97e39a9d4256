"""A run's load, said while it waits: the worker's `loading` events (contract.LoadingEvent).

A load can take a minute: numba compiles the real-time loop when its on-disk cache has nothing for the current
sources (the first run after an update, when `til warm` has not run), and a long scenario takes a while to set
up. The load says at each stage what it waits on (stage, step of steps, seconds so far), names each numba
function as its compile starts, and while a compile goes on says at most once a second how many functions it has
compiled. Only the load publishes these: the tick loop has not started yet.
"""

from __future__ import annotations

import time
from collections.abc import Callable

# the load's stages, in order (runner.WorkerRun._load)
STAGES = ("loading the scenario and parameters", "settling the start equilibrium",
          "preparing the compiled tick loop", "connecting the bench")
COMPILE_WHY = "numba, first run after an update"
PROGRESS_EVERY_S = 1.0   # during a compile: the count of functions compiled goes out at most this often


def function_name(dispatcher) -> str:
    """A numba dispatcher's function as the worker's sources name it (module without `rt_worker.`)."""
    f = dispatcher.py_func   # (its __name__: the Python-call twins of rt_worker/jit.py add .py to the qualname)
    return f"{f.__module__.removeprefix('rt_worker.')}.{f.__name__}"


class CompileWatch:
    """numba's compiles as they happen (its numba:compile events; a function loaded from the cache is no compile).
    `compiles` counts every function compiled, the njit functions compiled inside another's compile too;
    on_start(name) is called as an outermost compile (the one a caller waits on) starts, on_end(outermost) as
    any compile ends."""

    def __init__(self, on_start: Callable[[str], None] | None = None,
                 on_end: Callable[[bool], None] | None = None):
        from numba.core import event

        watch = self

        class Listener(event.Listener):
            def on_start(self, ev):
                watch.depth += 1
                if watch.depth == 1 and on_start is not None:
                    on_start(function_name(ev.data["dispatcher"]))

            def on_end(self, ev):
                watch.depth -= 1
                watch.compiles += 1
                if on_end is not None:
                    on_end(watch.depth == 0)

        self.compiles = 0
        self.depth = 0
        self._listener = Listener()
        event.register("numba:compile", self._listener)

    def close(self) -> None:
        from numba.core import event

        event.unregister("numba:compile", self._listener)


class LoadProgress:
    """Publishes one load's progress as `loading` events through publish(event); with log(line), a line per stage
    and per compile for the worker's log too. The compiles are watched inside `with` only."""

    def __init__(self, publish: Callable[[dict], object], log: Callable[[str], None] | None = None):
        self.publish, self.log = publish, log
        self.t0 = time.perf_counter()
        self.step = 0
        self.compiling: str | None = None
        self._watch: CompileWatch | None = None
        self._compiles0 = 0
        self._sent = 0.0

    def __enter__(self) -> LoadProgress:
        self._watch = CompileWatch(self._compile_started, self._compile_ended)
        return self

    def __exit__(self, *exc) -> None:
        self._watch.close()
        self._watch = None

    def stage(self, step: int) -> None:
        """Stage `step` (1-based, of STAGES) begins."""
        self.step = step
        self._send(log=True)

    def _compile_started(self, name: str) -> None:
        self.compiling = name
        self._compiles0 = self._watch.compiles
        self._send(log=True)

    def _compile_ended(self, outermost: bool) -> None:
        if outermost:
            done = self._watch.compiles - self._compiles0
            if self.log:
                self.log(f"til worker: compiled {self.compiling} ({done} numba functions) "
                         f"at {self.elapsed_s:.1f} s")
            self.compiling = None
            self._send()
        elif time.perf_counter() - self._sent >= PROGRESS_EVERY_S:
            self._send()

    @property
    def elapsed_s(self) -> float:
        return time.perf_counter() - self.t0

    def _send(self, log: bool = False) -> None:
        if self.compiling is not None:
            stage = f"compiling {self.compiling} ({COMPILE_WHY})"
            done = self._watch.compiles - self._compiles0
        else:
            stage, done = STAGES[self.step - 1], 0
        self._sent = time.perf_counter()
        ev = {"type": "loading", "stage": stage, "step": self.step, "steps": len(STAGES),
              "elapsed_s": round(self.elapsed_s, 2), "compiling": self.compiling, "functions_compiled": done}
        self.publish(ev)
        if log and self.log:
            self.log(f"til worker: loading [{self.step}/{len(STAGES)}] {stage} ({self.elapsed_s:.1f} s)")
