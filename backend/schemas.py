"""Request and response models of the API (what the OpenAPI documents)."""

from __future__ import annotations

import enum
from datetime import datetime
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, field_validator

from rt_worker.scenario import Scenario, Schedules
from rt_worker.worker.contract import RUN_STATES, AlarmEvent, Event, LoadingProgress, SettableName, WorkerState

# a named enum (one schema component, one type in a generated client) of the contract's run states, not a copy
RunState = enum.StrEnum("RunState", {state: state for state in RUN_STATES})


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ErrorOut(BaseModel):
    detail: str | list[dict] = Field(description="what is wrong; for 422 the fields (loc) and messages")


ERRORS = {code: {"model": ErrorOut, "description": text} for code, text in {
    401: "no token, or not a valid one", 403: "the token's role may not do this", 404: "no such resource",
    409: "not possible in the current state (a run is active, a name is taken)", 413: "request too large",
    415: "an upload of the wrong type",
    503: "no worker to run it"}.items()}


class EstopState(BaseModel):
    latched: bool
    by: str | None = None
    at: str | None = Field(None, description="ISO 8601 UTC time of the latching press")
    reason: str | None = None


class Health(BaseModel):
    status: Literal["ok", "degraded"] = Field(description="degraded: no worker, or a fault of the backend's own "
                                                          "(see faults) since the last run filed whole")
    version: str
    worker: dict
    active_run: str | None
    estop_latched: bool
    estop: EstopState
    faults: list[dict] = Field(default_factory=list)
    live: dict


class SignalOut(BaseModel):
    name: str
    unit: str
    topic: str
    description: str
    discrete: bool = Field(description="values from a set (gear, phase, mode, flag): held between samples, never "
                                       "interpolated (rt_worker/signals.py)")


class ParameterSetSummary(BaseModel):
    name: str
    sha256: str = Field(description="of everything loaded, overlays included")
    components: list[str]
    overlaid: list[str] = Field(default_factory=list, description="components read from the overlay "
                                "DATA/params/<set>/ (an applied calibration) instead of maps/params/<set>/")


class ParameterSetOut(ParameterSetSummary):
    values: dict[str, dict]


class CycleSummary(BaseModel):
    name: str
    source: Literal["library", "user"]
    duration_s: float
    distance_m: float
    n_samples: int


class CycleOut(CycleSummary):
    time_s: list[float]
    speed_kmh: list[float]


ScenarioRef = int | str | dict


class ScenarioBody(Scenario):
    """The scenario as stored (rt_worker/scenario.py's model): its name is the resource's, and `schedules` may
    name a stored schedule (`cycle` a stored or library cycle, as in the worker's model)."""
    name: str | None = Field(None, description="the resource's name replaces it")
    # tagged by the value's kind, so an error in given schedules is located at schedules.schedules.<field>,
    # not at both union members
    schedules: Annotated[Annotated[Schedules, Tag("schedules")] | Annotated[str, Tag("name")],
                         Discriminator(lambda v: "name" if isinstance(v, str) else "schedules")] = Field(
        default_factory=Schedules, description="the schedules, or a stored one's name")


class ScenarioIn(Strict):
    name: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.\- ]*$")
    body: ScenarioBody = Field(description="the scenario (maps/scenarios/*.yaml as JSON)")


class ScenarioOut(BaseModel):
    id: int | None = Field(description="catalog id; null for the library (read-only)")
    name: str
    source: Literal["library", "user"]
    description: str
    body: ScenarioBody
    created_by: str | None = None
    updated_at: datetime | None = None


class ValidationOut(BaseModel):
    valid: Literal[True]
    name: str
    parameter_set_sha256: str
    duration_s: float | None
    resolved: dict


class ScheduleIn(Strict):
    name: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.\- ]*$")
    body: Schedules = Field(description="basis (time | distance), mu_left, mu_right, grade_pct: [[x, value], ...]")


class ScheduleOut(BaseModel):
    id: int
    name: str
    body: Schedules
    created_by: str | None = None
    updated_at: datetime | None = None


class RunIn(Strict):
    scenario: ScenarioRef = Field(description="a catalog id, a library or stored name (e.g. 'ftp75'), or an "
                                              "inline scenario object")
    clock: Literal["realtime", "batch"] = "batch"
    duration_s: float | None = Field(None, gt=0, le=36000, description="cut the simulated time")


class Open(BaseModel):
    """A part of a result documented by its main keys: the others pass as they are (nothing is lost)."""
    model_config = ConfigDict(extra="allow")


class CycleValidity(Open):
    name: str = Field(description="the drive cycle")
    violations: int = Field(description="EPA speed-tolerance violations")
    violation_time_s: float | None = Field(None, description="time outside the tolerance band [s]")
    max_speed_error_kmh: float | None = Field(None, description="largest speed error [km/h]")
    rmsse_kmh: float | None = Field(None, description="root mean square speed error [km/h]")
    violation_list: list[dict] = Field(default_factory=list, description="start_s, end_s [s], kind, "
                                                                         "worst_excess_kmh [km/h]")


class ValidityItem(Open):
    name: str
    label: str
    value: float | None = Field(description="in `unit`; null: not applicable, or not finite")
    unit: str
    limit: float = Field(description="in `unit`")
    verdict: Literal["pass", "fail", "not applicable"]
    t_s: float | None = Field(None, description="simulated time of the worst point [s]")


class DrivelineValidity(Open):
    verdict: Literal["pass", "fail"]
    items: list[ValidityItem] = Field(description="half-shaft oscillation, start-up, hunting, creep, roll-back, slip")


class SafetyReport(Open):
    safe_stop: str | None = Field(description="why a safe stop ran (rt_worker/safety.py REASONS); null: none")
    at_rest: bool
    trips: list[dict] = Field(default_factory=list, description="tripped limits: channel, level, low, high")


class Timing(Open):
    """Batch: ticks only; realtime: the pacing figures of rt_worker/worker/clock.py [us]."""
    ticks: int = Field(description="250 us ticks run")
    period_us: float | None = Field(None, description="tick period [us]")
    p50_us: float | None = Field(None, description="tick lateness, median [us]")
    p99_us: float | None = Field(None, description="tick lateness, 99th percentile [us]")
    max_us: float | None = Field(None, description="tick lateness, worst [us]")
    overruns: int | None = Field(None, description="ticks whose work ran past the period")
    stalls_over_1ms: int | None = Field(None, description="ticks more than 1 ms late")


class RunSummary(Open):
    """til sim's summary (rt_worker/sim.py Simulation.summary) plus the worker's (rt_worker/worker/runner.py
    summary) and the backend's (alarms, archive_error). Every key may be missing: a run lost before its end has
    the state only, one whose summary failed `summary_error`."""
    scenario: str | None = None
    parameter_set: str | None = None
    parameter_set_sha256: str | None = None
    state: RunState | WorkerState | None = Field(None, description="how the run ended")
    clock: Literal["realtime", "stepped", "batch"] | None = None
    bench: str | None = Field(None, description="the bench adapter")
    sim_time_s: float | None = Field(None, description="simulated time [s]")
    wall_time_s: float | None = Field(None, description="wall-clock time of the simulation [s]")
    real_time_factor: float | None = Field(None, description="simulated / wall time [-]")
    steps: int | None = Field(None, description="250 us ticks")
    distance_km: float | None = Field(None, description="distance driven [km]")
    shifts: int | None = Field(None, description="gear changes, up and down")
    upshifts: int | None = None
    downshifts: int | None = None
    gears_used: list[int] = Field(default_factory=list)
    final_gear: int | None = None
    cycle: CycleValidity | None = Field(None, description="the EPA speed validity; null without a drive cycle")
    driveline: DrivelineValidity | None = None
    max_slip: dict[str, float | None] | None = Field(None, description="left, right: largest wheel slip [-]")
    energy_balance_error: float | None = Field(None, description="energy imbalance / energy in [-]")
    energy_j: dict[str, float | None] | None = Field(None, description="input_airgap, input_shaft, output_dynos, "
                                                                       "losses, stored_change [J]")
    idle: dict | None = Field(None, description="stops, min_rpm, max_rpm [rpm] at standstill")
    max_accel_mps2: float | None = Field(None, description="largest vehicle acceleration [m/s²]")
    input_drive: dict | None = Field(None, description="peak_clipped_s [s] at the input drive's torque rating, "
                                                       "warning")
    nonfinite: bool | None = Field(None, description="a NaN or infinity appeared in the model state")
    safety: SafetyReport | None = None
    shifts_detail: list[dict] = Field(default_factory=list, description="per shift: phases, output torque dip "
                                      "and overshoot [N m], jerk [m/s³], flare [rpm], tie-up, clutch energy [J]")
    teardown: dict | None = Field(None, description="the closing safe stop: end_sim_time_s [s], steps, safety")
    events: list[dict] = Field(default_factory=list, description="the worker's state events of the run")
    timing: Timing | None = None
    realtime_setup: list[str] = Field(default_factory=list, description="notes on the realtime clock's setup")
    can: dict | None = Field(None, description="CAN statistics: ecu, tcu, bus")
    alarms: list[dict] = Field(default_factory=list, description="alarm events: level, channel, low, high, value, "
                                                                 "sim_time_s [s]")
    summary_error: str | None = Field(None, description="why the summary could not be made")
    archive_error: str | None = Field(None, description="why the archive is incomplete")


class RunOut(BaseModel):
    id: str
    scenario_name: str
    clock: str
    duration_s: float | None
    state: RunState
    reason: str
    started_by: str | None
    stopped_by: str | None
    created_at: datetime
    started_at: datetime | None
    ended_at: datetime | None
    parameter_set_sha256: str
    summary: RunSummary | None = Field(None, description="once the run ended")
    live: dict | None = Field(None, description="sim time, blocks, alarms and timing while the run is active")
    loading: LoadingProgress | None = Field(None, description=(
        "while the worker loads the run: what it waits on (stage, e.g. a numba compile; step of steps; seconds "
        "since the load began); null once the run is loaded"))
    downloads: dict[str, str] = Field(default_factory=dict)


class RunDetail(RunOut):
    scenario: dict


class RunWaited(RunDetail):
    ended: bool = Field(description="true: the run has ended (state is one of the ended states); false: the "
                                    "timeout passed first and the run is still active")


class StopOut(BaseModel):
    run: str | None
    effective: bool
    state: str | None = None
    detail: str = ""
    latched: bool = False


class TicketIn(Strict):
    kind: Literal["mcap", "rrd", "mf4", "csv"]
    rate_hz: float = Field(100.0, gt=0, le=4000, allow_inf_nan=False, description="CSV: rows per second [Hz]")
    channels: list[str] | None = Field(None, max_length=200, description="CSV: channel names (default: all)")


class TicketOut(BaseModel):
    url: str = Field(description="the file's URL with its ticket, relative to the server")
    kind: str
    expires_at: datetime


class SetIn(Strict):
    name: SettableName
    value: float = Field(allow_inf_nan=False)


class Me(BaseModel):
    name: str
    role: Literal["viewer", "operator", "admin"]


class TokenIn(Strict):
    name: str = Field(min_length=1, max_length=100)
    role: Literal["viewer", "operator", "admin"]


class TokenOut(BaseModel):
    id: int
    name: str
    role: str
    created_at: datetime
    created_by: str | None
    revoked_at: datetime | None


class TokenCreated(TokenOut):
    token: str = Field(description="shown once: only its hash is stored")


class ActionOut(BaseModel):
    user: str
    action: str
    detail: dict
    at: datetime


SHIFTS = Literal["1-2", "2-3", "3-4", "4-5", "5-6"]


class CalibrationIn(Strict):
    pedals: list[float] | None = Field(None, min_length=1, max_length=10,
                                       description="pedal positions 0..1 (default: the table's breakpoints)")
    shifts: list[SHIFTS] | None = Field(None, min_length=1, description="upshifts (default: all five)")
    parameter_set: str = Field("reference", pattern=r"^[A-Za-z0-9_.\-]+$", max_length=100)
    search: Literal["full", "reduced"] = Field("full", description="reduced: a coarse search, for a quick look")

    @field_validator("pedals")
    @classmethod
    def _pedals(cls, v):
        if v is not None and (any(not 0.0 < p <= 1.0 for p in v) or len(set(v)) != len(v)):
            raise ValueError("pedals: distinct values in (0, 1]")
        return sorted(v) if v is not None else v


class CalibrationCase(Open):
    shift: str = Field(description="the upshift, e.g. 2-3")
    pedal: float = Field(description="pedal position [0..1]")
    calibrated: dict[str, float] = Field(description="the cell found: depth_frac [-], start_s, ramp_out_s [s]")
    cost_no_cut: float | None = Field(None, description="shift cost without a cut [-]")
    cost_standin: float | None = Field(None, description="shift cost of the stand-in table [-]")
    cost_calibrated: float | None = Field(None, description="shift cost of the calibrated cell [-]")
    evaluations: int | None = Field(None, description="simulations the search ran")


class CalibrationResult(Open):
    """rt_worker/calibration/torque_cut.py calibrate's result, and the sha256 of the table it started from."""
    kind: Literal["torque-cut"]
    parameter_set: str
    base_table_sha256: str = Field(description="of the torque-cut table in force when the job started")
    pedals: list[float]
    shifts: list[str]
    engine: str = Field(description="the batch engine: local pool or Dask cluster")
    cases: list[CalibrationCase]
    per_shift: list[dict] = Field(description="shift, cost_no_cut_mean, cost_standin_mean, cost_calibrated_mean")
    table: dict[str, list] = Field(description="the calibrated torque-cut table (pedal axis, a row per shift)")
    wall_time_s: float | None = Field(None, description="[s]")
    date: str = Field(description="ISO 8601 UTC")


class CalibrationOut(BaseModel):
    id: str
    kind: str
    request: dict
    state: Literal["queued", "running", "finished", "failed", "cancelled"]
    progress: dict
    error: str
    result: CalibrationResult | None
    applied: bool
    applied_at: datetime | None
    applied_by: str | None
    created_by: str | None
    created_at: datetime
    ended_at: datetime | None


# ------------------------------------------------------------------------------ the live WebSocket (/api/live)


class LiveChannel(BaseModel):
    name: str
    unit: str
    topic: str


class LiveSubscribed(BaseModel):
    """The reply to a good subscribe; the binary frames after it belong to this subscription."""
    type: Literal["subscribed"]
    subscription: int = Field(description="the id the frames' header repeats")
    channels: list[LiveChannel]
    bucket_ticks: int = Field(description="250 us ticks per bucket")
    points_per_s: float = Field(description="the effective rate, 4000 / bucket_ticks [1/s]")
    max_frame_hz: float = Field(description="[Hz]")


class LiveError(BaseModel):
    """The reply to a bad message (reply_to: its type, null when it had none); the connection stays open."""
    type: Literal["error"]
    error: str = Field(description="starts with the field's name, or 'message:' / 'type:'")
    reply_to: str | None = None


class LiveRun(BaseModel):
    """A run's state changed (coalesced: a slow client gets the latest)."""
    type: Literal["run"]
    id: str
    state: RunState
    reason: str | None = None
    scenario: str | None = None
    clock: str | None = None
    loading: LoadingProgress | None = Field(None, description="while the run loads: what it waits on")


class LiveEstop(EstopState):
    """The e-stop was pressed or reset."""
    type: Literal["estop"]


class LiveTiming(Timing):
    """The realtime clock's pacing once a second of simulated time (coalesced)."""
    type: Literal["timing"]
    sim_time_s: float | None = Field(None, description="[s]")


class LiveEvent(BaseModel):
    """A worker event other than state, alarm and timing (operator actions, errors), wrapped so a client never
    takes it for a reply."""
    type: Literal["event"]
    event: Event


# every JSON message the server sends on /api/live, by type: LiveHub sends no other (publish_message refuses it)
LIVE_MESSAGES: dict[str, type[BaseModel]] = {m.model_fields["type"].annotation.__args__[0]: m for m in (
    LiveSubscribed, LiveError, LiveRun, LiveEstop, AlarmEvent, LiveTiming, LiveEvent)}
