"""Scenarios (DESIGN 5): a parameter set plus a test program, pydantic-validated, compiled to the arrays
the model side runs on. The standard library lives in maps/scenarios/<name>.yaml.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from rt_worker.cycles import CycleError, DriveCycle, load_cycle
from rt_worker.model import side
from rt_worker.params import MAPS_DIR
from rt_worker.safety import Limit, check_output_hold
from rt_worker.worker.contract import SETTABLE

SCENARIO_DIR = MAPS_DIR / "scenarios"
SELECTOR = {"P": 0.0, "R": 1.0, "N": 2.0, "D": 3.0}


class ScenarioError(ValueError):
    """A scenario that cannot run; the message says where and why."""


class Strict(BaseModel):
    # NaN and Infinity are refused in every number (NaN passes every range check a validator writes)
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


def _finite_tree(v, where: str) -> None:
    """An override's value (a number or nested lists of them) holds no NaN or Infinity."""
    if isinstance(v, list):
        for i, x in enumerate(v):
            _finite_tree(x, f"{where}[{i}]")
    elif isinstance(v, float) and not math.isfinite(v):
        raise ValueError(f"{where}: {v} is not a finite number")


Points = list[tuple[float, float]]


def _check_points(v: Points, what: str) -> Points:
    if len(v) == 0:
        return v
    xs = [p[0] for p in v]
    if any(b <= a for a, b in zip(xs, xs[1:], strict=False)):
        raise ValueError(f"{what}: the x values must be strictly increasing")
    return v


class Profile(Strict):
    """Open-loop test program: pedal and brake 0..1 over time, selector steps."""
    pedal: Points = Field(default_factory=list, description="[[t_s, pedal 0..1], ...]")
    brake: Points = Field(default_factory=list, description="[[t_s, brake 0..1], ...]")
    selector: list[tuple[float, Literal["P", "R", "N", "D"]]] = Field(default_factory=lambda: [(0.0, "D")])

    @field_validator("pedal", "brake")
    @classmethod
    def _range(cls, v: Points, info):
        _check_points(v, info.field_name)
        if any(not 0.0 <= p[1] <= 1.0 for p in v):
            raise ValueError(f"{info.field_name}: values must lie in 0..1")
        return v


class Schedules(Strict):
    basis: Literal["time", "distance"] = "time"
    mu_left: Points = Field(default_factory=list, description="[[t_s or x_m, peak mu], ...]")
    mu_right: Points = Field(default_factory=list)
    grade_pct: Points = Field(default_factory=list, description="[[t_s or x_m, grade %], ...]")

    @field_validator("mu_left", "mu_right", "grade_pct")
    @classmethod
    def _ok(cls, v: Points, info):
        _check_points(v, info.field_name)
        lim = SETTABLE[info.field_name]  # the bounds a run can be set to, too
        if any(not lim.low <= p[1] <= lim.high for p in v):
            raise ValueError(f"{info.field_name}: values must lie in {lim.low:g}..{lim.high:g} [{lim.unit}]")
        return v


class Event(Strict):
    t_s: float = Field(ge=0.0)
    misfire: int | None = Field(default=None, ge=0, le=4, description="cylinder 1..4, 0 = off")
    torque_pulse: bool | None = None
    force_gear: int | None = Field(default=None, ge=0, le=6, description="hold this gear, 0 = automatic")

    @model_validator(mode="after")
    def _one(self):
        given = [k for k in ("misfire", "torque_pulse", "force_gear") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError("an event sets exactly one of misfire, torque_pulse, force_gear")
        return self


class Initial(Strict):
    speed_kmh: float = Field(default=0.0, ge=-60.0, le=250.0)
    gear: int = Field(default=0, ge=-1, le=6, description="engaged gear at t = 0 (0: N/P)")


class Recording(Strict):
    rate_hz: float = Field(default=100.0, gt=0.0, le=4000.0, description="til sim's trace")
    archive_hz: dict[str, int] = Field(default_factory=dict, description="run archive rates per signal topic "
                                       "(over the backend's defaults), each dividing the 4 kHz tick rate")

    @field_validator("archive_hz")
    @classmethod
    def _rates(cls, v: dict[str, int]):
        from rt_worker.signals import SIGNALS

        topics = {s.topic for s in SIGNALS} - {"clock"}
        for topic, hz in v.items():
            if topic not in topics:
                raise ValueError(f"unknown topic '{topic}' (topics: {', '.join(sorted(topics))})")
            if hz <= 0 or 4000 % hz:
                raise ValueError(f"{topic}: {hz} Hz does not divide the 4000 Hz tick rate")
        return v


class InlineCycle(Strict):
    """A drive cycle carried inside the scenario (the backend sends a user's imported cycle this way, so a
    worker on another host needs no file of it)."""
    name: str = Field(min_length=1, max_length=100)
    time_s: list[float] = Field(min_length=2)
    speed_kmh: list[float] = Field(min_length=2)

    @model_validator(mode="after")
    def _valid(self):
        self.to_cycle()  # DriveCycle's own checks (start at 0, increasing, finite, >= 0)
        return self

    def to_cycle(self) -> DriveCycle:
        if len(self.time_s) != len(self.speed_kmh):
            raise ValueError(f"time_s has {len(self.time_s)} values, speed_kmh {len(self.speed_kmh)}")
        return DriveCycle(self.name, np.asarray(self.time_s), np.asarray(self.speed_kmh) / 3.6, "inline")


class Scenario(Strict):
    name: str
    description: str = ""
    parameter_set: str = "reference"
    overrides: dict[str, float | list] = Field(default_factory=dict)
    cycle: str | InlineCycle | None = Field(default=None, description="drive cycle the driver follows (library "
                                                                     "name, CSV path, or the samples inline)")
    profile: Profile | None = None
    output_hold: Points | None = Field(default=None, description="output dynos follow [[t_s, w_rad_s]]")
    schedules: Schedules = Field(default_factory=Schedules)
    events: list[Event] = Field(default_factory=list)
    duration_s: float | None = Field(default=None, gt=0.0, le=36000.0)
    initial: Initial = Field(default_factory=Initial)
    recording: Recording = Field(default_factory=Recording)
    limits: list[Limit] = Field(default_factory=list, description="added to maps/safety/limits.yaml")

    @field_validator("overrides")
    @classmethod
    def _finite_overrides(cls, v: dict):
        for key, x in v.items():
            _finite_tree(x, f"overrides.{key}")
        return v

    @model_validator(mode="after")
    def _program(self):
        if (self.cycle is None) == (self.profile is None):
            raise ValueError("give exactly one test program: 'cycle' (driver follows it) or 'profile'")
        if self.duration_s is None and self.cycle is None:
            raise ValueError("duration_s is required for a profile program")
        if self.output_hold is not None:
            _check_points(self.output_hold, "output_hold")
            check_output_hold(self.output_hold, self.limits)  # range and slew against the limits
        return self


def library() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.yaml"))


def _errors(e: ValidationError) -> str:
    parts = []
    for err in e.errors():
        loc = ".".join(str(x) for x in err["loc"]) or "scenario"
        parts.append(f"{loc}: {err['msg']}")
    return "; ".join(parts)


def parse(data: dict, source: str = "scenario") -> Scenario:
    try:
        return Scenario.model_validate(data)
    except ValidationError as e:
        raise ScenarioError(f"{source}: {_errors(e)}") from None


def load(name_or_path: str) -> Scenario:
    path = Path(name_or_path)
    if not path.suffix and (SCENARIO_DIR / f"{name_or_path}.yaml").exists():
        path = SCENARIO_DIR / f"{name_or_path}.yaml"
    if not path.is_file():
        raise ScenarioError(f"scenario '{name_or_path}' not found (library: {', '.join(library())})")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ScenarioError(f"{path}: not valid YAML ({e})") from None
    if not isinstance(data, dict):
        raise ScenarioError(f"{path}: a scenario is a mapping of keys")
    return parse(data, str(path))


def _xy(points, scale=1.0):
    if not points:
        return np.zeros(0), np.zeros(0)
    a = np.asarray(points, dtype=np.float64)
    return np.ascontiguousarray(a[:, 0]), np.ascontiguousarray(a[:, 1] * scale)


def resolve_cycle(sc: Scenario) -> DriveCycle | None:
    if sc.cycle is None:
        return None
    if isinstance(sc.cycle, InlineCycle):
        return sc.cycle.to_cycle()  # validated when the scenario was
    try:
        return load_cycle(sc.cycle)
    except (CycleError, OSError) as e:
        raise ScenarioError(f"cycle: {e}") from None


def duration(sc: Scenario, cycle: DriveCycle | None) -> float:
    return sc.duration_s if sc.duration_s is not None else cycle.duration_s


def compile_program(sc: Scenario, cycle: DriveCycle | None) -> side.Program:
    cyc_t, cyc_v = (cycle.time_s.copy(), cycle.speed_mps.copy()) if cycle else (np.zeros(0), np.zeros(0))
    prof = sc.profile or Profile()
    pedal_t, pedal_v = _xy(prof.pedal)
    brake_t, brake_v = _xy(prof.brake)
    sel = [(t, SELECTOR[s]) for t, s in prof.selector]
    selector_t, selector_v = _xy(sel)
    wheel_t, wheel_v = _xy(sc.output_hold or [])
    mu_l = _xy(sc.schedules.mu_left)
    mu_r = _xy(sc.schedules.mu_right)
    grade = _xy(sc.schedules.grade_pct)
    evs = sorted(sc.events, key=lambda e: e.t_s)
    kinds, vals = [], []
    for e in evs:
        if e.misfire is not None:
            kinds.append(side.EV_MISFIRE)
            vals.append(float(e.misfire))
        elif e.torque_pulse is not None:
            kinds.append(side.EV_PULSE)
            vals.append(1.0 if e.torque_pulse else 0.0)
        else:
            kinds.append(side.EV_FORCE_GEAR)
            vals.append(float(e.force_gear))
    return side.Program(
        cycle is not None, sc.output_hold is not None, cyc_t, cyc_v, pedal_t, pedal_v, brake_t, brake_v,
        selector_t, selector_v, wheel_t, wheel_v, sc.schedules.basis == "distance", mu_l[0], mu_l[1],
        mu_r[0], mu_r[1], grade[0], grade[1], np.array([e.t_s for e in evs], dtype=np.float64),
        np.array(kinds, dtype=np.int64), np.array(vals, dtype=np.float64))
