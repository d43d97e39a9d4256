"""Request and response models of the API (what the OpenAPI documents)."""

from __future__ import annotations

import enum
from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from rt_worker.worker.contract import RUN_STATES, LoadingProgress, SettableName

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


class ScenarioIn(Strict):
    name: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.\- ]*$")
    body: dict = Field(description="the scenario (maps/scenarios/*.yaml as JSON); `schedules` may name a "
                                   "stored schedule and `cycle` a stored or library cycle")


class ScenarioOut(BaseModel):
    id: int | None = Field(description="catalog id; null for the library (read-only)")
    name: str
    source: Literal["library", "user"]
    description: str
    body: dict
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
    body: dict = Field(description="basis (time | distance), mu_left, mu_right, grade_pct: [[x, value], ...]")


class ScheduleOut(BaseModel):
    id: int
    name: str
    body: dict
    created_by: str | None = None
    updated_at: datetime | None = None


class RunIn(Strict):
    scenario: ScenarioRef = Field(description="a catalog id, a library or stored name (e.g. 'ftp75'), or an "
                                              "inline scenario object")
    clock: Literal["realtime", "batch"] = "batch"
    duration_s: float | None = Field(None, gt=0, le=36000, description="cut the simulated time")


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
    summary: dict | None = Field(None, description=(
        "til sim's run summary: `cycle` the EPA speed validity, `driveline` the driveline validity (verdict, and "
        "per item name, label, value, unit, limit, verdict pass/fail/not applicable, t_s of the worst point), "
        "shifts, slip, energy, safety; plus the worker's state, events and timing"))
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


class CalibrationOut(BaseModel):
    id: str
    kind: str
    request: dict
    state: Literal["queued", "running", "finished", "failed", "cancelled"]
    progress: dict
    error: str
    result: dict | None
    applied: bool
    applied_at: datetime | None
    applied_by: str | None
    created_by: str | None
    created_at: datetime
    ended_at: datetime | None
