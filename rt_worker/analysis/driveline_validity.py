"""Driveline validity (issue 13): what the EPA speed check cannot see, judged in every run summary.

A drive trace can stay inside the EPA band while the half-shafts ring at +-675 N m, so each run summary
carries, beside `cycle`, a `driveline` block of items, each with its measured value, unit, limit (from
maps/validity/driveline.yaml), verdict ("pass", "fail", or "not applicable" where the item means nothing
for the scenario) and `t_s`, the time of the worst point:

  shuffle_2_8hz     peak |T_bp| of each half-shaft torque band-passed to 2-8 Hz [N m]. The band holds the
                    shuffle mode (the vehicle mass swinging against the driveline compliance, ~4.6 Hz) and
                    nothing of the quasi-static torque (road load + m a, below ~0.5 Hz), so T_bp is the
                    oscillation about the quasi-static value. Filter: 2nd-order Butterworth high-pass at the
                    lower edge, then 2nd-order low-pass at the upper edge (bilinear, prewarped), run IN THE
                    TICK at 4 kHz: the trace is point-sampled at its recording rate (100 Hz for FTP-75), and
                    the firing pulse (4 cylinders: 2 pulses per revolution, f = rpm / 30 = 25-200 Hz) folds
                    to |f - k f_rec|, e.g. 2850 rpm -> 95 Hz -> 5 Hz, straight into the band; at 4 kHz the
                    pulse is above the band and the low-pass takes it out (-40 dB/decade). The high-pass
                    starts from the steady state of the first tick's torque, so a run that starts at
                    equilibrium shows no filter transient. `rms_nm` is the band's rms over the run (energy);
                    `after_startup_nm` / `after_startup_t_s` the peak after the start-up window (the
                    oscillation in driving when a start-up transient is the run's worst).
  startup_transient max |T(t) - T(0)| of each half-shaft torque for t <= 2 s [N m], at the tick rate: a
                    run that starts at equilibrium keeps its static torque while its inputs stay constant.
                    Not applicable when the inputs (schedule speed, or pedal, brake, selector; grade, mu)
                    change within the window (or the held wheel speed, with held outputs).
  shift_hunting     reversals: a shift followed within 2 s by one the other way, unless that one is a
                    kick-down (a downshift with the pedal kickdown_pedal_rise above the previous shift's).
                    A run of shifts the same way (a launch, a coast-down) is not hunting. Applies to a cycle
                    and to any run with two shifts or more.
  creep_at_stops    time [s] with the car above 1 km/h while the schedule speed is 0 (closed loop only).
  rollback_flat     longest distance [m] rolled against the selected direction (D: backwards, R: forwards)
                    on a flat road (|grade| <= flat_grade_pct), trapezoid over the trace.
  max_slip_mu1      max |slip ratio| of either wheel where its mu >= slip_mu_min, at the tick rate.
Creep, roll-back and slip need the vehicle model: not applicable with held outputs.

The tick-rate part lives in a block of the summary accumulators (`track`, called by sim.accumulate; slots
below, relative to the block's base); `replay` runs the same `track` over a recorded (N, N_CHANNELS) trace
at its own rate, for traces recorded elsewhere and for tests. `check` turns both into the summary block.
Everything returned is finite or None (the API refuses NaN).
"""

from __future__ import annotations

import functools
import math
import textwrap
from pathlib import Path

import numpy as np
import yaml
from numba import njit
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from rt_worker.jit import helper
from rt_worker.params import MAPS_DIR
from rt_worker.signals import CH

DEFAULT_LIMITS = MAPS_DIR / "validity" / "driveline.yaml"
NA = "not applicable"
D_SEL, R_SEL = 3.0, 1.0   # selector codes (scenario.SELECTOR)

# slots, relative to the block's base
C_HP, C_LP = 0, 5                      # biquad coefficients b0, b1, b2, a1, a2
SHAFT0, SHAFT_LEN = 10, 9              # per half-shaft (left, right): filter states (2 each), band peak and
Z_HP, Z_LP, PEAK, T_PEAK, SUMSQ, PEAK_LATE, T_LATE = 0, 2, 4, 5, 6, 7, 8  # its time, int y^2 dt, the same
#                                        peak after the start-up window and its time
BAND_TIME = 28                         # integrated time of the band's rms
SU_WIN, SU_T0, SU_MAX, SU_T, INIT = 29, 30, 32, 33, 34   # start-up: window, T(0) per shaft, max dev, its time
MU_MIN, SLIP_MAX, SLIP_T, SLIP_SEEN = 35, 36, 37, 38     # slip at mu 1: threshold, max, its time, time at mu 1
N_SLOTS = 39


class DrivelineLimits(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    shuffle_band_hz: tuple[float, float]
    shuffle_max_nm: float = Field(gt=0.0)
    startup_window_s: float = Field(gt=0.0)
    startup_max_nm: float = Field(gt=0.0)
    hunting_window_s: float = Field(gt=0.0)
    hunting_max: int = Field(ge=0)
    kickdown_pedal_rise: float = Field(gt=0.0, le=1.0)
    creep_speed_kmh: float = Field(gt=0.0)
    creep_max_s: float = Field(ge=0.0)
    flat_grade_pct: float = Field(ge=0.0)
    rollback_max_m: float = Field(ge=0.0)
    slip_mu_min: float = Field(gt=0.0)
    slip_max: float = Field(gt=0.0)

    @model_validator(mode="after")
    def _band(self):
        lo, hi = self.shuffle_band_hz
        if not 0.0 < lo < hi:
            raise ValueError("shuffle_band_hz: [low, high] with 0 < low < high")
        return self


@functools.cache
def _read(path: Path, mtime_ns: int) -> DrivelineLimits:
    try:
        return DrivelineLimits.model_validate(yaml.safe_load(path.read_text()))
    except (OSError, yaml.YAMLError) as e:
        raise ValueError(f"{path}: cannot read driveline limits: {e}") from e
    except ValidationError as e:
        err = e.errors()[0]
        raise ValueError(f"{path}: {'.'.join(str(x) for x in err['loc']) or 'limits'}: {err['msg']}") from e


def load_limits(path: str | Path = DEFAULT_LIMITS) -> DrivelineLimits:
    path = Path(path)
    try:
        mtime = path.stat().st_mtime_ns
    except OSError as e:
        raise ValueError(f"{path}: cannot read driveline limits: {e}") from e
    return _read(path, mtime)


def butter2(f_hz: float, dt: float, highpass: bool) -> tuple[float, float, float, float, float]:
    """2nd-order Butterworth (Q = 1/sqrt 2) by the bilinear transform, prewarped to f_hz: b0, b1, b2, a1, a2
    of y = b0 x + b1 x' + b2 x'' - a1 y' - a2 y''."""
    k = math.tan(math.pi * f_hz * dt)
    q = 1.0 / math.sqrt(2.0)
    norm = 1.0 / (1.0 + k / q + k * k)
    a1, a2 = 2.0 * (k * k - 1.0) * norm, (1.0 - k / q + k * k) * norm
    if highpass:
        return norm, -2.0 * norm, norm, a1, a2
    b0 = k * k * norm
    return b0, 2.0 * b0, b0, a1, a2


def init_block(acc: np.ndarray, base: int, dt: float, lim: DrivelineLimits) -> None:
    """Reset the block for a run ticked (or replayed) at dt."""
    lo, hi = lim.shuffle_band_hz
    if hi >= 0.5 / dt:
        raise ValueError(f"shuffle band {lo}-{hi} Hz does not fit under the Nyquist rate {0.5 / dt:g} Hz")
    acc[base: base + N_SLOTS] = 0.0
    acc[base + C_HP: base + C_HP + 5] = butter2(lo, dt, True)
    acc[base + C_LP: base + C_LP + 5] = butter2(hi, dt, False)
    acc[base + SU_WIN] = lim.startup_window_s
    acc[base + MU_MIN] = lim.slip_mu_min


@helper
def _biquad(s, c, z, x):
    """Transposed direct form II: coefficients at s[c:c+5], state s[z], s[z+1]."""
    y = s[c] * x + s[z]
    s[z] = s[c + 1] * x - s[c + 3] * y + s[z + 1]
    s[z + 1] = s[c + 2] * x - s[c + 4] * y
    return y


@helper
def _shaft_torque(row, k):
    return row[CH.halfshaft_torque_left_nm] if k == 0 else row[CH.halfshaft_torque_right_nm]


@helper
def track(s, b, row, dt):
    """One tick (or trace sample) of the block at s[b:b+N_SLOTS]; row is the filled trace row."""
    t = row[CH.time_s]
    first = s[b + INIT] == 0.0
    if first:
        s[b + INIT] = 1.0
    su_dev = 0.0
    for k in range(2):
        x = _shaft_torque(row, k)
        if not math.isfinite(x):
            continue   # the run's non-finite guard reports it; the filter keeps its state
        o = b + SHAFT0 + k * SHAFT_LEN
        if first:
            # high-pass at rest for a constant x: y = 0, z2 = b2 x, z1 = (b1 + b2) x (sum of b is 0)
            s[o + Z_HP + 1] = s[b + C_HP + 2] * x
            s[o + Z_HP] = (s[b + C_HP + 1] + s[b + C_HP + 2]) * x
            s[b + SU_T0 + k] = x
        y = _biquad(s, b + C_LP, o + Z_LP, _biquad(s, b + C_HP, o + Z_HP, x))
        if abs(y) > s[o + PEAK]:
            s[o + PEAK] = abs(y)
            s[o + T_PEAK] = t
        if t > s[b + SU_WIN] and abs(y) > s[o + PEAK_LATE]:
            s[o + PEAK_LATE] = abs(y)
            s[o + T_LATE] = t
        s[o + SUMSQ] += y * y * dt
        su_dev = max(su_dev, abs(x - s[b + SU_T0 + k]))
    s[b + BAND_TIME] += dt
    if t <= s[b + SU_WIN] and su_dev > s[b + SU_MAX]:
        s[b + SU_MAX] = su_dev
        s[b + SU_T] = t
    seen = False
    for k in range(2):
        mu = row[CH.mu_left] if k == 0 else row[CH.mu_right]
        slip = row[CH.wheel_slip_left] if k == 0 else row[CH.wheel_slip_right]
        if mu >= s[b + MU_MIN] and math.isfinite(slip):
            seen = True
            if abs(slip) > s[b + SLIP_MAX]:
                s[b + SLIP_MAX] = abs(slip)
                s[b + SLIP_T] = t
    if seen:
        s[b + SLIP_SEEN] += dt


@njit(cache=True)
def _replay(rows, dt, s):
    for i in range(rows.shape[0]):
        track(s, 0, rows[i], dt)


def replay(rows: np.ndarray, lim: DrivelineLimits) -> np.ndarray:
    """The block after running `track` over a recorded (N, N_CHANNELS) trace at its own (uniform) rate."""
    dt = float(np.median(np.diff(rows[:, CH.time_s])))
    s = np.zeros(N_SLOTS)
    init_block(s, 0, dt, lim)
    _replay(np.ascontiguousarray(rows, dtype=np.float64), dt, s)
    return s


def _num(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _item(name, label, value, unit, limit, t_s=None, applicable=True, **detail) -> dict:
    value = None if not applicable else _num(value)
    verdict = NA if not applicable else ("fail" if value is None or value > limit else "pass")
    return {"name": name, "label": label, "value": value, "unit": unit, "limit": float(limit),
            "verdict": verdict, "t_s": None if not applicable or t_s is None else _num(t_s),
            **{k: _num(v) if isinstance(v, float) else v for k, v in detail.items()}}


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[i0, i1) of each run of True."""
    d = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def _steady(tr, window_s: float, names) -> bool:
    t = tr["time_s"]
    win = t <= window_s
    return bool(win.any()) and all(np.ptp(tr[n][win]) <= 1e-9 for n in names)


def _hunting(shifts: list[dict], lim: DrivelineLimits) -> tuple[int, float | None]:
    n, first = 0, None
    for a, b in zip(shifts, shifts[1:], strict=False):
        kickdown = b["kind"] == "down" and b["pedal"] - a["pedal"] >= lim.kickdown_pedal_rise
        if b["kind"] != a["kind"] and b["t_start_s"] - a["t_start_s"] < lim.hunting_window_s and not kickdown:
            n += 1
            first = a["t_start_s"] if first is None else first
    return n, first


def _creep(tr, lim: DrivelineLimits) -> tuple[float, float | None, bool]:
    t, sched = tr["time_s"], tr["schedule_speed_kmh"]
    at_zero = np.isfinite(sched) & (sched == 0.0)
    if t.size < 2 or not at_zero.any():
        return 0.0, None, False
    dt = np.diff(t, append=t[-1])
    runs = _runs(at_zero & (np.abs(tr["vehicle_speed_kmh"]) > lim.creep_speed_kmh))
    if not runs:
        return 0.0, None, True
    longest = max(runs, key=lambda r: float(np.sum(dt[r[0]:r[1]])))
    return float(sum(np.sum(dt[a:b]) for a, b in runs)), float(t[longest[0]]), True


def _rollback(tr, lim: DrivelineLimits) -> tuple[float, float | None, bool]:
    t, v, sel = tr["time_s"], tr["vehicle_speed_kmh"] / 3.6, tr["selector"]
    flat = np.abs(tr["grade_pct"]) <= lim.flat_grade_pct
    direction = np.where(sel == D_SEL, 1.0, np.where(sel == R_SEL, -1.0, 0.0))
    judged = flat & (direction != 0.0)
    if t.size < 2 or not judged.any():
        return 0.0, None, False
    against = np.maximum(-direction * v, 0.0)          # speed against the selected direction [m/s]
    worst, where = 0.0, None
    for a, b in _runs(judged & (against > 0.0)):
        a0, b1 = max(a - 1, 0), min(b + 1, t.size)      # the crossings of 0 on either side
        dist = float(np.trapezoid(against[a0:b1], t[a0:b1]))
        if dist > worst:
            worst, where = dist, float(t[a])
    return worst, where, True


def check(block: np.ndarray, base: int, tr, shifts: list[dict], closed_loop: bool, output_hold,
          lim: DrivelineLimits) -> dict:
    """The summary's `driveline` block: block[base:] the tick-rate accumulators (`track`), tr the recorded
    trace (records or a mapping of channel arrays), shifts as shift_quality.shift_metrics, output_hold the
    scenario's held wheel speeds [[t_s, w_rad_s]] or None (the vehicle model then does not run)."""
    hold_output = output_hold is not None
    s = block[base: base + N_SLOTS]
    shafts = [s[SHAFT0 + k * SHAFT_LEN: SHAFT0 + (k + 1) * SHAFT_LEN] for k in range(2)]
    worst = max(range(2), key=lambda k: shafts[k][PEAK])
    late = max(range(2), key=lambda k: shafts[k][PEAK_LATE])
    band_t = s[BAND_TIME]
    rms = max(math.sqrt(sh[SUMSQ] / band_t) if band_t > 0 else 0.0 for sh in shafts)
    lo, hi = lim.shuffle_band_hz
    inputs = ("schedule_speed_kmh",) if closed_loop else ("pedal", "brake", "selector")
    startup_ok = _steady(tr, lim.startup_window_s, (*inputs, "grade_pct", "mu_left", "mu_right")) and not any(
        t <= lim.startup_window_s and w != output_hold[0][1] for t, w in output_hold or [])
    n_hunt, t_hunt = _hunting(shifts, lim)
    creep_s, t_creep, creep_app = _creep(tr, lim)
    roll_m, t_roll, roll_app = _rollback(tr, lim)
    items = [
        _item("shuffle_2_8hz", f"half-shaft torque oscillation, {lo:g}-{hi:g} Hz band peak", shafts[worst][PEAK],
              "N m", lim.shuffle_max_nm, shafts[worst][T_PEAK], shaft=("left", "right")[worst], rms_nm=rms,
              after_startup_nm=shafts[late][PEAK_LATE],
              after_startup_t_s=shafts[late][T_LATE] if shafts[late][PEAK_LATE] > 0.0 else None),
        _item("startup_transient", f"start-up: half-shaft torque vs its t = 0 value, 0-{lim.startup_window_s:g} s",
              s[SU_MAX], "N m", lim.startup_max_nm, s[SU_T], applicable=startup_ok),
        _item("shift_hunting", f"shift reversals within {lim.hunting_window_s:g} s (kick-downs excepted)", n_hunt,
              "shifts", lim.hunting_max, t_hunt, applicable=len(shifts) >= 2 or closed_loop),
        _item("creep_at_stops", f"time above {lim.creep_speed_kmh:g} km/h on a zero schedule", creep_s, "s",
              lim.creep_max_s, t_creep, applicable=closed_loop and creep_app and not hold_output),
        _item("rollback_flat", "roll-back on a flat road (against the selected direction)", roll_m, "m",
              lim.rollback_max_m, t_roll, applicable=roll_app and not hold_output),
        _item("max_slip_mu1", f"max |slip| at mu >= {lim.slip_mu_min:g}", s[SLIP_MAX], "-", lim.slip_max, s[SLIP_T],
              applicable=s[SLIP_SEEN] > 0.0 and not hold_output),
    ]
    verdicts = {it["verdict"] for it in items}
    return {"verdict": "fail" if "fail" in verdicts else "pass", "items": items}


def _value(it: dict) -> str:
    unit = "" if it["unit"] == "-" else f" {it['unit']}"
    return "non-finite" if it["value"] is None else f"{it['value']:.3g}{unit}"


def _at(it: dict) -> str:
    return f" at {it['t_s']:.2f} s" if it["t_s"] is not None else ""


def _after_startup(it: dict) -> str:
    if it.get("after_startup_nm") is None or it.get("after_startup_t_s") is None:
        return ""
    return f"; after start-up {it['after_startup_nm']:.3g} N m at {it['after_startup_t_s']:.2f} s"


def text(block: dict) -> list[str]:
    """One line per item, for the CLI."""
    return [f"{it['label']}: {NA}" if it["verdict"] == NA else
            f"{it['verdict'].upper()} {it['label']}: {_value(it)} (limit {it['limit']:g}){_at(it)}{_after_startup(it)}"
            for it in block["items"]]


def headline(block: dict, width: int = 150) -> str:
    """The verdict and the failed items, wrapped at width, for the run report's title."""
    failed = [f"{it['name']} {_value(it)} > {it['limit']:g}{_at(it)}" for it in block["items"]
              if it["verdict"] == "fail"]
    return textwrap.fill(f"driveline {block['verdict'].upper()}" + (": " + "; ".join(failed) if failed else ""),
                         width)
