"""Limits and the safe stop (DESIGN 6), inside the tick so batch and real time react identically.

Limits: per channel of the signal schema, a low and/or high bound at a level, held for hold_s before it
trips (a spike of one tick on a noisy torque meter is not an alarm). Reactions by level:
  warning   an event; the run goes on.
  alarm     a controlled safe stop: input torque ramped to zero at ramp_nm_s, output dynos to rest at
            decel_rad_s2; the run ends `aborted`.
  shutdown  the fast safe stop (as E-stop and a bench fault): input torque to zero within one tick, the
            same bounded deceleration of the output dynos; `aborted` (a fault: `faulted`).
The safe stop overrides the model side's setpoints after it has run (so the model's own state keeps
going and the trace shows what it wanted); it is finished when the torque setpoint is zero and both
output dynos are at rest. Defaults are maps/safety/limits.yaml (the bench's own protection); a scenario
adds its own `limits`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np
import yaml
from numba import njit
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from rt_worker.bench import interface as bi
from rt_worker.params import MAPS_DIR
from rt_worker.signals import NAMES

LEVELS = ("warning", "alarm", "shutdown")
WARNING, ALARM, SHUTDOWN = 0, 1, 2
DEFAULT_LIMITS = MAPS_DIR / "safety" / "limits.yaml"

# why a safe stop runs (S_REASON); the worker maps them to its run states
R_NONE, R_END, R_STOP, R_ESTOP, R_ALARM, R_SHUTDOWN, R_WATCHDOG, R_FAULT = 0, 1, 2, 3, 4, 5, 6, 7
REASONS = ("none", "end of scenario", "operator stop", "e-stop", "alarm", "shutdown limit", "watchdog", "bench fault")
FAST = (R_ESTOP, R_SHUTDOWN, R_FAULT)  # torque cut within one tick

# safe-stop state (SafetyState.s)
S_ACTIVE, S_REASON, S_TORQUE, S_SPEED_L, S_SPEED_R, S_DONE, S_TRIPPED_LEVEL, S_NEW_TRIPS = range(8)
N_S = 8


class Limit(BaseModel):
    model_config = ConfigDict(extra="forbid")
    channel: str
    level: Literal["warning", "alarm", "shutdown"]
    low: float | None = None
    high: float | None = None
    hold_s: float = Field(default=0.0, ge=0.0, le=10.0)

    @model_validator(mode="after")
    def _check(self):
        if self.channel not in NAMES:
            raise ValueError(f"unknown channel '{self.channel}' (see GET /api/signals or rt_worker/signals.py)")
        if self.low is None and self.high is None:
            raise ValueError(f"limit on '{self.channel}' needs low and/or high")
        if self.low is not None and self.high is not None and self.low >= self.high:
            raise ValueError(f"limit on '{self.channel}': low {self.low} >= high {self.high}")
        return self


class SafetyConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    ramp_nm_s: float = Field(default=2000.0, gt=0.0, description="input torque ramp of a controlled stop")
    decel_rad_s2: float = Field(default=40.0, gt=0.0, description="output dyno deceleration bound")
    limits: list[Limit] = Field(default_factory=list)


class SafetyParams(NamedTuple):
    ch: np.ndarray          # int64 channel per limit
    lo: np.ndarray
    hi: np.ndarray
    level: np.ndarray       # int64
    hold_ticks: np.ndarray  # int64
    ramp_nm_s: float
    decel_rad_s2: float


class SafetyState(NamedTuple):
    s: np.ndarray           # S_*
    count: np.ndarray       # int64 ticks outside, per limit
    tripped: np.ndarray     # int64 0/1 per limit (latched for the run)


def load_config(path: str | Path = DEFAULT_LIMITS, extra: list[Limit] | None = None) -> SafetyConfig:
    try:
        raw = yaml.safe_load(Path(path).read_text())
        cfg = SafetyConfig.model_validate(raw)
    except (OSError, yaml.YAMLError) as e:
        raise ValueError(f"{path}: cannot read limits: {e}") from e
    except ValidationError as e:
        raise ValueError(f"{path}: {e.errors()[0]['loc']}: {e.errors()[0]['msg']}") from e
    if extra:
        cfg = cfg.model_copy(update={"limits": [*cfg.limits, *extra]})
    return cfg


def compile_limits(cfg: SafetyConfig, dt: float) -> SafetyParams:
    lim = cfg.limits
    return SafetyParams(
        np.array([NAMES.index(x.channel) for x in lim], dtype=np.int64),
        np.array([-np.inf if x.low is None else x.low for x in lim]),
        np.array([np.inf if x.high is None else x.high for x in lim]),
        np.array([LEVELS.index(x.level) for x in lim], dtype=np.int64),
        np.array([max(1, round(x.hold_s / dt)) for x in lim], dtype=np.int64),
        cfg.ramp_nm_s, cfg.decel_rad_s2)


def make_state(n_limits: int) -> SafetyState:
    return SafetyState(np.zeros(N_S), np.zeros(n_limits, dtype=np.int64), np.zeros(n_limits, dtype=np.int64))


@njit(cache=True, inline="always")
def _fast(reason):
    return reason == R_ESTOP or reason == R_SHUTDOWN or reason == R_FAULT


@njit(cache=True, inline="always")
def begin(st, reason):
    """Start a safe stop (the first reason wins; a fast reason upgrades a controlled stop)."""
    s = st.s
    if s[S_ACTIVE] == 0.0:
        s[S_ACTIVE] = 1.0
        s[S_REASON] = reason
        s[S_TORQUE] = np.nan  # taken from the first overridden setpoint
    elif _fast(reason) and not _fast(s[S_REASON]):
        s[S_REASON] = reason


@njit(cache=True, inline="always")
def check(sp, st, row):
    """Count each limit's ticks outside its band; trip (latched) after hold_ticks. Alarm and shutdown start
    the safe stop. S_NEW_TRIPS counts the trips of this tick (the worker reports them as events)."""
    s = st.s
    s[S_NEW_TRIPS] = 0.0
    for k in range(sp.ch.shape[0]):
        v = row[sp.ch[k]]
        if v < sp.lo[k] or v > sp.hi[k]:
            st.count[k] += 1
            if st.count[k] >= sp.hold_ticks[k] and st.tripped[k] == 0:
                st.tripped[k] = 1
                s[S_NEW_TRIPS] += 1.0
                lvl = sp.level[k]
                s[S_TRIPPED_LEVEL] = max(s[S_TRIPPED_LEVEL], lvl + 1.0)
                if lvl == ALARM:
                    begin(st, R_ALARM)
                elif lvl == SHUTDOWN:
                    begin(st, R_SHUTDOWN)
        else:
            st.count[k] = 0


@njit(cache=True, inline="always")
def _toward_zero(v, step):
    if v > step:
        return v - step
    if v < -step:
        return v + step
    return 0.0


@njit(cache=True, inline="always")
def override(sp, st, setp, dt):
    """While a safe stop runs: replace the model's setpoints with the ramps to rest."""
    s = st.s
    if s[S_ACTIVE] == 0.0:
        return
    if s[S_TORQUE] != s[S_TORQUE]:  # first tick of the stop: start from where the model was
        s[S_TORQUE] = setp[bi.SP_IN_TORQUE_MEAN_NM]
        s[S_SPEED_L] = setp[bi.SP_OUT_SPEED_L]
        s[S_SPEED_R] = setp[bi.SP_OUT_SPEED_R]
    s[S_TORQUE] = 0.0 if _fast(s[S_REASON]) else _toward_zero(s[S_TORQUE], sp.ramp_nm_s * dt)
    s[S_SPEED_L] = _toward_zero(s[S_SPEED_L], sp.decel_rad_s2 * dt)
    s[S_SPEED_R] = _toward_zero(s[S_SPEED_R], sp.decel_rad_s2 * dt)
    setp[bi.SP_IN_TORQUE_MEAN_NM] = s[S_TORQUE]
    setp[bi.SP_IN_PULSE_ON] = 0.0
    for j in range(bi.N_KC_MAX):
        setp[bi.SP_IN_KC + j] = 0.0
    setp[bi.SP_OUT_SPEED_L] = s[S_SPEED_L]
    setp[bi.SP_OUT_SPEED_R] = s[S_SPEED_R]
    if s[S_TORQUE] == 0.0 and s[S_SPEED_L] == 0.0 and s[S_SPEED_R] == 0.0:
        s[S_DONE] = 1.0
