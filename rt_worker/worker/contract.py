"""The one contract at the worker/backend boundary (issue 14): run states and their transitions, the values a
run can be set to (ranges, units), the tick period and block rate, and the command, reply and event messages
as typed models. The worker and the backend import it; the console reads it as JSON (GET /api/contract).

Import-light on purpose (pydantic only): the backend and the command line import it without the models'
numba code. The signal table (rt_worker/signals.py pulls numba) is added by `describe()` when asked for.

Commands: one request -> one reply, JSON on the ZeroMQ link (rt_worker/worker/ipc.py):
    request  {"id": <any, echoed>, "cmd": "<name>", ...fields of the command's model}
    reply    {"id": ..., "ok": true, ...fields of the command's reply model}  or  {"id", "ok": false, "error"}
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field

# ------------------------------------------------------------------------------------------------ timing

TICK_PERIOD_S = 250e-6  # the worker's tick (rt_worker/sim.py DT, which its numba code keeps as a literal)
TICK_HZ = 4000
BLOCK_TICKS = 100  # trace rows per published block: 25 ms, 40 blocks a second
TIMING_EVENT_TICKS = 4000  # the lateness histogram's figures go out live once a second

# ------------------------------------------------------------------------------------------------ states

# the worker's run: idle -> ready -> running -> stopping -> finished | aborted | faulted (runner.py)
WorkerState = Literal["idle", "ready", "running", "stopping", "finished", "aborted", "faulted"]
WORKER_STATES: tuple[str, ...] = get_args(WorkerState)
TRANSITIONS: dict[str, frozenset[str]] = {
    "idle": frozenset({"ready", "faulted"}),
    "ready": frozenset({"running", "idle", "ready", "faulted"}),
    "running": frozenset({"stopping", "faulted"}),
    "stopping": frozenset({"finished", "aborted", "faulted"}),
    "finished": frozenset({"ready", "idle"}),
    "aborted": frozenset({"ready", "idle"}),
    "faulted": frozenset({"ready", "idle"}),
}
# the backend's record of a run: "loading" until the worker has it, "failed" when it never got there
RUN_ACTIVE = ("loading", "ready", "running", "stopping")
RUN_ENDED = ("finished", "aborted", "faulted", "failed")
RUN_STATES = RUN_ACTIVE + RUN_ENDED
# what each run state means to whoever shows it: starting (busy), running (run), stopping (warn), ended as
# asked (done) or not (bad); the console colours the state with it (its CSS class st-<kind>)
RUN_STATE_KIND = {"loading": "busy", "ready": "busy", "running": "run", "stopping": "warn", "finished": "done",
                  "aborted": "bad", "faulted": "bad", "failed": "bad"}

# ------------------------------------------------------------------------------------------ settable values


class Settable(BaseModel):
    """A schedule value the operator may change during a run (the same bounds as the scenario's schedules)."""

    model_config = ConfigDict(frozen=True)
    name: str
    label: str
    unit: str
    low: float
    high: float
    default: float


SETTABLE: dict[str, Settable] = {s.name: s for s in (
    Settable(name="mu_left", label="µ left", unit="-", low=0.01, high=1.5, default=1.0),
    Settable(name="mu_right", label="µ right", unit="-", low=0.01, high=1.5, default=1.0),
    Settable(name="grade_pct", label="grade", unit="%", low=-40.0, high=40.0, default=0.0),
)}
SettableName = Literal[tuple(SETTABLE)]


def check_set(name: str, value: float) -> None:
    """ValueError naming the known values, or the allowed range and its unit."""
    s = SETTABLE.get(name)
    if s is None:
        raise ValueError(f"set: unknown value '{name}' (known: {', '.join(SETTABLE)})")
    if not s.low <= value <= s.high:
        raise ValueError(f"set: {name} = {value:g} is outside {s.low:g}..{s.high:g} [{s.unit}]")


# ---------------------------------------------------------------------------------------------- commands


class Command(BaseModel):
    # strict: a JSON string "1.5" for a float is a client bug, not something to coerce;
    # extra="forbid": a misspelt argument is an error instead of a silently ignored key
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)
    cmd: ClassVar[str]
    reply: ClassVar[type[Reply]]

    def wire(self) -> dict[str, Any]:
        """The request's JSON fields (without the id)."""
        return {**self.model_dump(exclude_unset=True), "cmd": self.cmd}


class Reply(BaseModel):
    """A command's result (the fields next to id and ok). Extra fields pass: a newer worker may say more."""

    model_config = ConfigDict(extra="allow")


class StateReply(Reply):
    state: WorkerState


class LoadReply(StateReply):
    scenario: str
    trace_seq: int = Field(description="seq of the run's first trace block")


class StopReply(StateReply):
    cancelled: Literal["start"] | None = None


class EstopReply(StateReply):
    latched: bool
    effect: Literal["fast stop", "unloaded before the start", "nothing was moving"]


class ResetReply(StateReply):
    was_latched: bool


class SetReply(Reply):
    name: SettableName
    value: float


class StatusReply(StateReply):
    estop_latched: dict | None = None
    sim_time_s: float | None = None
    tick: int | None = None
    timing: dict | None = None
    ipc: dict | None = None
    summary: dict | None = None


class Load(Command):
    cmd: ClassVar[str] = "load"
    reply: ClassVar[type[Reply]] = LoadReply
    scenario: str | dict
    clock: Literal["realtime", "stepped", "batch"] = "realtime"
    duration_s: float | None = Field(None, gt=0, allow_inf_nan=False)
    bench: str = Field("inprocess", max_length=100)  # an adapter name (worker/bench_adapters.py), checked at load
    run_id: str | None = Field(None, max_length=100)


class Start(Command):
    cmd: ClassVar[str] = "start"
    reply: ClassVar[type[Reply]] = StateReply


class _StopCommand(Command):
    """A stop of either kind: why, and who asked (the backend audits it)."""

    reason: str = "operator"
    user: str | None = None


class Stop(_StopCommand):
    cmd: ClassVar[str] = "stop"
    reply: ClassVar[type[Reply]] = StopReply


class Estop(_StopCommand):
    """Effective in every state: a running run makes its fast stop, a loaded one is unloaded, a start in
    the same batch is cancelled; and it latches: load and start are refused until `reset`."""

    cmd: ClassVar[str] = "estop"
    reply: ClassVar[type[Reply]] = EstopReply


class Reset(Command):
    """Clears a latched e-stop (the backend audits who did it)."""

    cmd: ClassVar[str] = "reset"
    reply: ClassVar[type[Reply]] = ResetReply
    user: str | None = None


class Set(Command):
    """A schedule value change during a run: a name of SETTABLE, within its range (checked by the worker, which
    answers the range and unit of a value outside it)."""

    cmd: ClassVar[str] = "set"
    reply: ClassVar[type[Reply]] = SetReply
    name: str = Field(min_length=1)
    value: float = Field(allow_inf_nan=False)  # a NaN grade or mu would poison the model state
    user: str | None = None


class Status(Command):
    cmd: ClassVar[str] = "status"
    reply: ClassVar[type[Reply]] = StatusReply


class Heartbeat(Command):
    cmd: ClassVar[str] = "heartbeat"
    reply: ClassVar[type[Reply]] = Reply


class Shutdown(Command):
    cmd: ClassVar[str] = "shutdown"
    reply: ClassVar[type[Reply]] = Reply


COMMANDS: dict[str, type[Command]] = {m.cmd: m for m in (Load, Start, Stop, Estop, Reset, Set, Status, Heartbeat,
                                                          Shutdown)}


class Refused(RuntimeError):
    """The worker answered ok false; the message is its error."""


def parse_reply(command: Command, reply: dict) -> Reply:
    """The worker's reply to `command` as its typed model; Refused for ok false."""
    if not reply.get("ok"):
        raise Refused(reply.get("error") or f"{command.cmd}: refused")
    fields = {k: v for k, v in reply.items() if k not in ("id", "ok")}
    return command.reply.model_validate(fields)


# ------------------------------------------------------------------------------------------------ events


class Event(BaseModel):
    """What the worker publishes on the trace socket's `event` topic (with "run", the backend's run id)."""

    model_config = ConfigDict(extra="allow")
    type: str
    run: str | None = None
    sim_time_s: float | None = None


class StateEvent(Event):
    type: Literal["state"]
    seq: int
    from_: WorkerState = Field(alias="from")
    to: WorkerState
    reason: str
    wall_time: float


class AlarmEvent(Event):
    type: Literal["alarm"]
    level: str
    channel: str
    low: float | None
    high: float | None
    value: float


class OperatorEvent(Event):
    type: Literal["operator"]
    action: Literal["stop", "estop", "reset", "set"]
    user: str | None = None
    wall_time: float


class LoadingProgress(BaseModel):
    """What a load waits on now (worker/loading.py): the backend keeps the latest on its run (GET /api/runs/{id}
    `loading`, null once the run is loaded)."""

    stage: str = Field(description="what the load does now, e.g. 'compiling worker.paced.run_paced (numba, ...)'")
    step: int = Field(ge=1, description="the stage's number, 1..steps")
    steps: int = Field(ge=1)
    elapsed_s: float = Field(ge=0, description="seconds since the load began [s]")
    compiling: str | None = Field(None, description="the numba function being compiled (an empty numba cache: the "
                                                    "first run after an update), else null")
    functions_compiled: int = Field(0, ge=0, description="numba functions this compile has done so far")


class LoadingEvent(Event, LoadingProgress):
    """Published only while a run loads (before its tick loop starts): at each stage, as each compile starts,
    and at most once a second during one."""

    type: Literal["loading"]


EVENTS: dict[str, type[Event]] = {"state": StateEvent, "alarm": AlarmEvent, "operator": OperatorEvent,
                                  "loading": LoadingEvent}


def parse_event(event: dict) -> Event:
    """A worker event as its typed model (the generic Event for types without one: timing, summary, error)."""
    return EVENTS.get(event.get("type"), Event).model_validate(event)


# --------------------------------------------------------------------------------------- the contract as JSON


class ContractOut(BaseModel):
    """Everything the console needs to know about the boundary, served by GET /api/contract."""

    tick_period_s: float
    tick_hz: int
    block_ticks: int
    worker_states: list[str]
    transitions: dict[str, list[str]]
    run_states: list[str]
    run_active: list[str]
    run_ended: list[str]
    run_state_kind: dict[str, Literal["busy", "run", "warn", "done", "bad"]]
    settable: list[Settable]
    commands: list[str]
    topics: dict[str, list[str]] = Field(description="channel names by topic (rt_worker/signals.py)")


def describe() -> ContractOut:
    from rt_worker.signals import SIGNALS  # numba behind it: only here, never at import

    topics: dict[str, list[str]] = {}
    for s in SIGNALS:
        topics.setdefault(s.topic, []).append(s.name)
    return ContractOut(tick_period_s=TICK_PERIOD_S, tick_hz=TICK_HZ, block_ticks=BLOCK_TICKS,
                       worker_states=list(WORKER_STATES),
                       transitions={k: sorted(v) for k, v in TRANSITIONS.items()}, run_states=list(RUN_STATES),
                       run_active=list(RUN_ACTIVE), run_ended=list(RUN_ENDED), run_state_kind=RUN_STATE_KIND,
                       settable=list(SETTABLE.values()),
                       commands=list(COMMANDS), topics=topics)
