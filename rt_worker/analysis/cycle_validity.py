"""Drive-trace validity against a schedule, per EPA 40 CFR 86.115-78(b).

At each time t of the actual trace the speed may be at most `tol_mph` above the highest point of the
schedule within t +/- `window_s`, and at most `tol_mph` below the lowest point in that window.
Excursions shorter than `allowed_s` (e.g. during gear changes) are accepted and not counted.

The schedule is the piecewise-linear curve through its points (speed 0 after its end, its first speed
before 0), so the window extremes are exact: the curve at both window ends plus every schedule point
inside. Points inside are reduced with a sparse table (range max/min in O(1) per trace sample), so a
1874 s trace at 100 Hz takes milliseconds and any trace sampling works, sorted or not.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MPH_MPS = 0.44704
MPS_KMH = 3.6


@dataclass(frozen=True)
class CycleValidity:
    # (start_s, end_s, 'above' | 'below', worst_excess_kmh); the excess is beyond the tolerance band.
    violations: list = field(default_factory=list)
    violation_time_s: float = 0.0
    max_speed_error_kmh: float = 0.0  # max |v - schedule(t)|, no window, no tolerance
    rmsse_kmh: float = 0.0  # rms of v - schedule(t) over the trace samples

    @property
    def ok(self) -> bool:
        return not self.violations

    def to_dict(self) -> dict:
        return {
            "violations": len(self.violations),
            "violation_time_s": float(self.violation_time_s),
            "max_speed_error_kmh": float(self.max_speed_error_kmh),
            "rmsse_kmh": float(self.rmsse_kmh),
            "violation_list": [
                {"start_s": float(a), "end_s": float(b), "kind": k, "worst_excess_kmh": float(e)}
                for a, b, k, e in self.violations
            ],
        }


def _range_reduce(values: np.ndarray, lo: np.ndarray, hi: np.ndarray, op, empty: float) -> np.ndarray:
    """op-reduction of values[lo:hi] for every (lo, hi) pair; `empty` where hi <= lo."""
    levels = [values]
    while 2 ** len(levels) <= values.size:
        prev, h = levels[-1], 2 ** (len(levels) - 1)
        levels.append(op(prev[:-h], prev[h:]))
    table = np.full((len(levels), values.size), empty)
    for j, lev in enumerate(levels):
        table[j, : lev.size] = lev
    length = hi - lo
    j = np.floor(np.log2(np.maximum(length, 1))).astype(int)
    a = np.clip(lo, 0, values.size - 1)
    b = np.clip(hi - 2**j, 0, values.size - 1)
    return np.where(length > 0, op(table[j, a], table[j, b]), empty)


def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First and last index of each run of True in mask."""
    d = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1


def _crossing(t: np.ndarray, m: np.ndarray, i: int, j: int) -> float:
    """Time where the margin m crosses 0 between samples i (m <= 0) and j (m > 0), linear."""
    return float(t[i] + (t[j] - t[i]) * (-m[i] / (m[j] - m[i])))


def check_trace(
    schedule_t_s,
    schedule_v_mps,
    t_s,
    v_mps,
    tol_mph: float = 2.0,
    window_s: float = 1.0,
    allowed_s: float = 2.0,
) -> CycleValidity:
    st = np.asarray(schedule_t_s, dtype=float)
    sv = np.asarray(schedule_v_mps, dtype=float)
    t = np.asarray(t_s, dtype=float)
    v = np.asarray(v_mps, dtype=float)
    if st.ndim != 1 or st.shape != sv.shape or st.size < 2 or np.any(np.diff(st) <= 0):
        raise ValueError("schedule: 1-D time/speed of equal length >= 2, time strictly increasing")
    if t.ndim != 1 or t.shape != v.shape or t.size < 1:
        raise ValueError("trace: 1-D time/speed of equal length >= 1")
    order = np.argsort(t, kind="stable")  # runs and durations need time order
    t, v = t[order], v[order]

    def sched(x):
        return np.interp(x, st, sv, right=0.0)  # 0 after the end, as DriveCycle.speed_at

    # Window extremes: curve at both window ends and the schedule points strictly inside.
    lo = np.searchsorted(st, t - window_s, side="right")
    hi = np.searchsorted(st, t + window_s, side="left")
    ends = np.stack((sched(t - window_s), sched(t + window_s)))
    upper = np.maximum(ends.max(axis=0), _range_reduce(sv, lo, hi, np.maximum, -np.inf))
    lower = np.minimum(ends.min(axis=0), _range_reduce(sv, lo, hi, np.minimum, np.inf))

    tol = tol_mph * MPH_MPS
    violations = []
    for kind, margin in (("above", v - (upper + tol)), ("below", (lower - tol) - v)):
        first, last = _runs(margin > 0.0)
        for i, j in zip(first, last, strict=True):
            # Crossing times between samples make durations independent of the trace sample rate.
            start = t[i] if i == 0 else _crossing(t, margin, i - 1, i)
            end = t[j] if j == t.size - 1 else _crossing(t, margin, j + 1, j)
            if end - start >= allowed_s:
                worst = float(margin[i : j + 1].max()) * MPS_KMH
                violations.append((float(start), float(end), kind, worst))
    violations.sort(key=lambda x: x[0])

    err = v - sched(t)
    return CycleValidity(
        violations=violations,
        violation_time_s=float(sum(b - a for a, b, _, _ in violations)),
        max_speed_error_kmh=float(np.abs(err).max()) * MPS_KMH,
        rmsse_kmh=float(np.sqrt(np.mean(err**2))) * MPS_KMH,
    )
