"""Limits and the safe stop (DESIGN 6), inside the tick so batch and real time react identically.

Limits: per channel of the signal schema, a low and/or high bound at a level, held for hold_s before it
trips (a spike of one tick on a noisy torque meter is not an alarm). A value trips when it is not inside
its band, so NaN trips too. Reactions by level:
  warning   an event; the run goes on.
  alarm     a controlled safe stop: input torque ramped to zero at ramp_nm_s, output dynos at most at
            stop_decel_mps2 (at the wheel radius); the run ends `aborted`.
  shutdown  the fast safe stop (as e-stop, a bench fault and a non-finite value): input torque to zero
            within one tick, output dynos at most at estop_decel_mps2; `aborted` (a fault: `faulted`).
Every tick, after the model side, `guard` refuses non-finite values (fast stop `nonfinite`), `override`
replaces the setpoints while a stop runs, and `bound` range- and slew-limits the output dyno speed
setpoints, so nothing unbounded reaches the bench. During a stop the output dynos follow the model's wheel
speeds (the model side brakes its car at the same deceleration, side.step) but never speed up and never
slow faster than the bound, starting from their measured speeds. The stop is finished (`S_DONE`) when the
torque setpoint is zero and the measured output speeds have stayed under rest_speed_rad_s for rest_time_s.
Defaults are maps/safety/limits.yaml (the bench's own protection); a scenario adds its own `limits`.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from rt_worker.bench import interface as bi
from rt_worker.jit import helper
from rt_worker.params import MAPS_DIR
from rt_worker.signals import NAMES

LEVELS = ("warning", "alarm", "shutdown")
WARNING, ALARM, SHUTDOWN = 0, 1, 2
DEFAULT_LIMITS = MAPS_DIR / "safety" / "limits.yaml"
OUTPUT_SPEEDS = ("output_dyno_speed_left_rad_s", "output_dyno_speed_right_rad_s")

# why a safe stop runs (S_REASON); the worker maps them to its run states
R_NONE, R_END, R_STOP, R_ESTOP, R_ALARM, R_SHUTDOWN, R_WATCHDOG, R_FAULT, R_NONFINITE = range(9)
REASONS = ("none", "end of scenario", "operator stop", "e-stop", "alarm", "shutdown limit", "watchdog", "bench fault",
           "nonfinite")
FAST = (R_ESTOP, R_SHUTDOWN, R_FAULT, R_NONFINITE)  # torque cut within one tick

# safe-stop state (SafetyState.s)
S_ACTIVE = 0          # 1 while a safe stop runs
S_REASON = 1          # R_*
S_TORQUE = 2          # the stop's input torque setpoint [N m]; NaN until its first tick
S_SPEED_L = 3         # the stop's output dyno speed setpoints [rad/s]
S_SPEED_R = 4
S_DONE = 5            # 1 once at measured rest
S_TRIPPED_LEVEL = 6   # highest level tripped + 1
S_NEW_TRIPS = 7       # trips not yet reported: counts up until the worker reads and clears it
S_SENT_L = 8          # output dyno speed setpoints sent last tick (the slew limit's base); NaN before the first
S_SENT_R = 9
S_REST_TICKS = 10     # ticks the measurements have been at rest during the stop
N_S = 11


class Limit(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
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
    """maps/safety/limits.yaml: every key required, none unknown, all finite."""
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    ramp_nm_s: float = Field(gt=0.0, description="input torque ramp of a controlled stop")
    estop_decel_mps2: float = Field(gt=0.0, le=10.0, description="output dyno deceleration bound of a fast stop, "
                                    "at the wheel radius")
    stop_decel_mps2: float = Field(gt=0.0, le=10.0, description="the same for a controlled stop")
    dyno_accel_max_rad_s2: float = Field(gt=0.0, le=20000.0, description="slew limit of the output dyno speed "
                                         "setpoints")
    setpoint_margin_rad_s: float = Field(ge=0.0, le=100.0, description="output dyno speed setpoints stay this far "
                                         "inside the shutdown band")
    rest_speed_rad_s: float = Field(gt=0.0, le=5.0, description="measured output speeds under this are at rest")
    rest_time_s: float = Field(ge=0.0, le=10.0, description="... for this long")
    limits: list[Limit] = Field(default_factory=list)

    @model_validator(mode="after")
    def _check(self):
        if self.stop_decel_mps2 > self.estop_decel_mps2:
            raise ValueError("stop_decel_mps2 must not exceed estop_decel_mps2 (a controlled stop is the gentler)")
        setpoint_range(self)
        return self


def setpoint_range(cfg: SafetyConfig) -> tuple[float, float]:
    """Output dyno speed setpoint range [rad/s]: inside the tightest shutdown band of both output speeds by
    setpoint_margin_rad_s, so no setpoint can ask for a speed that trips the shutdown limit."""
    lo, hi = [], []
    for ch in OUTPUT_SPEEDS:
        band = [x for x in cfg.limits if x.channel == ch and x.level == "shutdown"]
        lows = [x.low for x in band if x.low is not None]
        highs = [x.high for x in band if x.high is not None]
        if not lows or not highs:
            raise ValueError(f"a shutdown limit with low and high on '{ch}' is required (it bounds the setpoints)")
        lo.append(max(lows))
        hi.append(min(highs))
    m = cfg.setpoint_margin_rad_s
    r = max(lo) + m, min(hi) - m
    if not r[0] < 0.0 < r[1]:
        raise ValueError(f"output dyno setpoint range {r[0]}..{r[1]} rad/s must contain 0 (rest)")
    return r


def check_output_hold(points: list[tuple[float, float]], extra: list[Limit]) -> None:
    """A scenario's output_hold within the setpoint range and the slew limit (ValueError says where)."""
    cfg = load_config(extra=extra)
    lo, hi = setpoint_range(cfg)
    for t, w in points:
        if not lo <= w <= hi:
            raise ValueError(f"output_hold: {w} rad/s at t = {t} s is outside the output dyno setpoint range "
                             f"{lo}..{hi} rad/s (the shutdown band of the limits less setpoint_margin_rad_s)")
    for (t0, w0), (t1, w1) in zip(points, points[1:], strict=False):
        rate = abs(w1 - w0) / (t1 - t0)
        if rate > cfg.dyno_accel_max_rad_s2:
            raise ValueError(f"output_hold: {rate:.6g} rad/s^2 from t = {t0} s to {t1} s exceeds "
                             f"dyno_accel_max_rad_s2 = {cfg.dyno_accel_max_rad_s2}")


class SafetyParams(NamedTuple):
    ch: np.ndarray          # int64 channel per limit
    lo: np.ndarray
    hi: np.ndarray
    level: np.ndarray       # int64
    hold_ticks: np.ndarray  # int64
    ramp_nm_s: float
    estop_decel_mps2: float     # the model side brakes its car at these
    stop_decel_mps2: float
    estop_decel_rad_s2: float   # ... and the output dynos follow it within these
    stop_decel_rad_s2: float
    accel_max_rad_s2: float
    speed_lo_rad_s: float
    speed_hi_rad_s: float
    rest_speed_rad_s: float
    rest_ticks: int


class SafetyState(NamedTuple):
    s: np.ndarray           # S_*
    count: np.ndarray       # int64 ticks outside, per limit
    tripped: np.ndarray     # int64 0/1 per limit (latched for the run)
    trip_tick: np.ndarray   # int64 tick of the trip, per limit (the worker reports it with its value)
    trip_value: np.ndarray  # the channel's value then


@functools.cache
def _read(path: Path, mtime_ns: int) -> SafetyConfig:
    try:
        raw = yaml.safe_load(path.read_text())
        return SafetyConfig.model_validate(raw)
    except (OSError, yaml.YAMLError) as e:
        raise ValueError(f"{path}: cannot read limits: {e}") from e
    except ValidationError as e:
        err = e.errors()[0]
        raise ValueError(f"{path}: {'.'.join(str(x) for x in err['loc']) or 'limits'}: {err['msg']}") from e


def load_config(path: str | Path = DEFAULT_LIMITS, extra: list[Limit] | None = None) -> SafetyConfig:
    path = Path(path)
    try:
        mtime = path.stat().st_mtime_ns
    except OSError as e:
        raise ValueError(f"{path}: cannot read limits: {e}") from e
    cfg = _read(path, mtime)
    if extra:
        cfg = SafetyConfig.model_validate({**cfg.model_dump(), "limits": [*cfg.limits, *extra]})
    return cfg


def compile_limits(cfg: SafetyConfig, dt: float, wheel_radius_m: float) -> SafetyParams:
    lim = cfg.limits
    lo, hi = setpoint_range(cfg)
    return SafetyParams(
        np.array([NAMES.index(x.channel) for x in lim], dtype=np.int64),
        np.array([-np.inf if x.low is None else x.low for x in lim]),
        np.array([np.inf if x.high is None else x.high for x in lim]),
        np.array([LEVELS.index(x.level) for x in lim], dtype=np.int64),
        np.array([max(1, round(x.hold_s / dt)) for x in lim], dtype=np.int64),
        cfg.ramp_nm_s, cfg.estop_decel_mps2, cfg.stop_decel_mps2, cfg.estop_decel_mps2 / wheel_radius_m,
        cfg.stop_decel_mps2 / wheel_radius_m, cfg.dyno_accel_max_rad_s2, lo, hi, cfg.rest_speed_rad_s,
        max(1, round(cfg.rest_time_s / dt)))


def make_state(n_limits: int) -> SafetyState:
    s = np.zeros(N_S)
    s[S_SENT_L] = s[S_SENT_R] = np.nan
    return SafetyState(s, np.zeros(n_limits, dtype=np.int64), np.zeros(n_limits, dtype=np.int64),
                       np.zeros(n_limits, dtype=np.int64), np.zeros(n_limits))


@helper
def _fast(reason):
    return reason == R_ESTOP or reason == R_SHUTDOWN or reason == R_FAULT or reason == R_NONFINITE


@helper
def begin(st, reason):
    """Start a safe stop (the first reason wins; a fast reason upgrades a controlled stop)."""
    s = st.s
    if s[S_ACTIVE] == 0.0:
        s[S_ACTIVE] = 1.0
        s[S_REASON] = reason
        s[S_TORQUE] = np.nan  # taken from the first overridden setpoint
    elif _fast(reason) and not _fast(s[S_REASON]):
        s[S_REASON] = reason


@helper
def fault(st):
    """A fault stop (the bench link or the loop failed): begins one, or takes over the reason of the stop already
    running, keeping its ramps, so the run ends faulted."""
    begin(st, R_FAULT)
    st.s[S_REASON] = R_FAULT


@helper
def model_decel_mps2(sp, st):
    """The deceleration the model side brakes its car at: 0 while no stop runs."""
    s = st.s
    if s[S_ACTIVE] == 0.0:
        return 0.0
    return sp.estop_decel_mps2 if _fast(s[S_REASON]) else sp.stop_decel_mps2


@helper
def all_finite(a):
    for i in range(a.shape[0]):
        if not np.isfinite(a[i]):
            return False
    return True


@helper
def guard(st, ok):
    """A non-finite value anywhere in the tick (ok False): the fast stop `nonfinite`."""
    if not ok:
        begin(st, R_NONFINITE)


@helper
def check(sp, st, row, tick):
    """Count each limit's ticks outside its band; trip (latched) after hold_ticks. Alarm and shutdown start
    the safe stop. Each trip adds to S_NEW_TRIPS and keeps its tick and value, so a batch block of many ticks
    reports the same events as one tick at a time."""
    s = st.s
    for k in range(sp.ch.shape[0]):
        v = row[sp.ch[k]]
        if not (sp.lo[k] <= v <= sp.hi[k]):
            st.count[k] += 1
            if st.count[k] >= sp.hold_ticks[k] and st.tripped[k] == 0:
                st.tripped[k] = 1
                st.trip_tick[k] = tick
                st.trip_value[k] = v
                s[S_NEW_TRIPS] += 1.0
                lvl = sp.level[k]
                s[S_TRIPPED_LEVEL] = max(s[S_TRIPPED_LEVEL], lvl + 1.0)
                if lvl == ALARM:
                    begin(st, R_ALARM)
                elif lvl == SHUTDOWN:
                    begin(st, R_SHUTDOWN)
        else:
            st.count[k] = 0


@helper
def _toward_zero(v, step):
    if v > step:
        return v - step
    if v < -step:
        return v + step
    return 0.0


@helper
def _follow(w, target, step):
    """The stop's dyno speed: toward the model's wheel speed `target`, but never away from zero, never past
    it and never by more than `step` (the deceleration bound)."""
    if not np.isfinite(target):
        target = 0.0
    if w > 0.0:
        return max(min(w, max(target, w - step)), 0.0)
    if w < 0.0:
        return min(max(w, min(target, w + step)), 0.0)
    return 0.0


@helper
def _start_speed(measured, sent):
    if np.isfinite(measured):
        return measured
    return sent if np.isfinite(sent) else 0.0


@helper
def override(sp, st, setp, meas, dt):
    """While a safe stop runs: replace the model's setpoints with the stop's (the model's wheel speeds stay in
    setp as the targets the dynos follow)."""
    s = st.s
    if s[S_ACTIVE] == 0.0:
        return
    fast = _fast(s[S_REASON])
    if s[S_TORQUE] != s[S_TORQUE]:  # first tick of the stop: from the torque the model asked, the measured speeds
        s[S_TORQUE] = setp[bi.SP_IN_TORQUE_MEAN_NM] if np.isfinite(setp[bi.SP_IN_TORQUE_MEAN_NM]) else 0.0
        s[S_SPEED_L] = _start_speed(meas[bi.M_OUT_SPEED_L], s[S_SENT_L])
        s[S_SPEED_R] = _start_speed(meas[bi.M_OUT_SPEED_R], s[S_SENT_R])
    s[S_TORQUE] = 0.0 if fast else _toward_zero(s[S_TORQUE], sp.ramp_nm_s * dt)
    step = (sp.estop_decel_rad_s2 if fast else sp.stop_decel_rad_s2) * dt
    s[S_SPEED_L] = _follow(s[S_SPEED_L], setp[bi.SP_OUT_SPEED_L], step)
    s[S_SPEED_R] = _follow(s[S_SPEED_R], setp[bi.SP_OUT_SPEED_R], step)
    setp[bi.SP_IN_TORQUE_MEAN_NM] = s[S_TORQUE]
    setp[bi.SP_IN_PULSE_ON] = 0.0
    for j in range(bi.N_KC_MAX):
        setp[bi.SP_IN_KC + j] = 0.0
    setp[bi.SP_OUT_SPEED_L] = s[S_SPEED_L]
    setp[bi.SP_OUT_SPEED_R] = s[S_SPEED_R]


@helper
def _bound_speed(sp, w, sent, measured, dt):
    if not np.isfinite(sent):  # the first tick: the drive is at its measured speed
        sent = measured if np.isfinite(measured) else 0.0
    if not np.isfinite(w):
        w = sent
    step = sp.accel_max_rad_s2 * dt
    w = min(max(w, sent - step), sent + step)
    return min(max(w, sp.speed_lo_rad_s), sp.speed_hi_rad_s)


@helper
def bound(sp, st, setp, meas, dt):
    """The last word on every setpoint before it leaves for the bench: the output dyno speeds inside the
    setpoint range and the slew limit, anything else non-finite (a stop is already running then) to zero."""
    s = st.s
    setp[bi.SP_OUT_SPEED_L] = _bound_speed(sp, setp[bi.SP_OUT_SPEED_L], s[S_SENT_L], meas[bi.M_OUT_SPEED_L], dt)
    setp[bi.SP_OUT_SPEED_R] = _bound_speed(sp, setp[bi.SP_OUT_SPEED_R], s[S_SENT_R], meas[bi.M_OUT_SPEED_R], dt)
    s[S_SENT_L] = setp[bi.SP_OUT_SPEED_L]
    s[S_SENT_R] = setp[bi.SP_OUT_SPEED_R]
    zero_nonfinite(setp)


@helper
def zero_nonfinite(a):
    """What leaves the tick is finite: a non-finite value (the guard has started the stop) becomes 0."""
    for j in range(a.shape[0]):
        if not np.isfinite(a[j]):
            a[j] = 0.0


@helper
def settle(sp, st, setp, meas):
    """During a stop, once the bench has answered: at rest is what the measurements say, for rest_ticks."""
    s = st.s
    if s[S_ACTIVE] == 0.0:
        return
    rest = sp.rest_speed_rad_s
    if setp[bi.SP_IN_TORQUE_MEAN_NM] == 0.0 and abs(meas[bi.M_OUT_SPEED_L]) < rest and \
            abs(meas[bi.M_OUT_SPEED_R]) < rest:
        s[S_REST_TICKS] += 1.0
    else:
        s[S_REST_TICKS] = 0.0
    if s[S_REST_TICKS] >= sp.rest_ticks:
        s[S_DONE] = 1.0


def ramp_time_s(sp: SafetyParams, st: SafetyState, meas: np.ndarray) -> float:
    """The least time the running stop's output dynos need to rest from their measured speeds [s]."""
    w = max(abs(meas[bi.M_OUT_SPEED_L]), abs(meas[bi.M_OUT_SPEED_R]))
    if not np.isfinite(w):
        w = max(-sp.speed_lo_rad_s, sp.speed_hi_rad_s)
    return w / (sp.estop_decel_rad_s2 if int(st.s[S_REASON]) in FAST else sp.stop_decel_rad_s2)


def longest_ramp_s(sp: SafetyParams) -> float:
    """The longest any stop's ramp can take: from the edge of the setpoint range, controlled [s]."""
    return max(-sp.speed_lo_rad_s, sp.speed_hi_rad_s) / sp.stop_decel_rad_s2


@helper
def setpoints_at_rest(sp: SafetyParams, st: SafetyState, setp: np.ndarray) -> bool:
    """The stop's own setpoints at rest (all a worker can say once the bench link is lost); also in the
    compiled loop (worker/paced.py)."""
    return (st.s[S_ACTIVE] != 0.0 and setp[bi.SP_IN_TORQUE_MEAN_NM] == 0.0
            and abs(setp[bi.SP_OUT_SPEED_L]) < sp.rest_speed_rad_s
            and abs(setp[bi.SP_OUT_SPEED_R]) < sp.rest_speed_rad_s)
