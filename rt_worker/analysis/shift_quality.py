"""Shift quality metrics from a run's trace: one record per gear shift, JSON-able and NaN-free.

A shift is a maximal stretch of samples with shift_phase != 0 (1 fill, 2 torque, 3 inertia, 4 end; see
rt_worker/bench/tcu.py), split where a second shift follows at once; "from" is the engaged gear on its first
sample, "to" the engaged gear on the first sample after it (the TCU switches `gear` when the end phase is
over).

Windows (times in s, per shift):
    shift     [t_start, t_end): the stretch itself (phase durations, flare, tie-up, clutch energy)
    judged    [t_start, t_judge): the shift plus the ECU's ramp back to full torque (torque_cut_nm still
              > 0 after the TCU is done) plus SETTLE_S, so that a torque hole left by a slow ramp-out and the
              driveline shuffle excited at lock-up are judged with the shift (dip, overshoot, jerk)
    pre       PRE_S before t_start (cut short by the previous shift's judged window)
    post      POST_S after t_judge (cut short by the next shift's start or the trace end)

Output torque is the half-shaft torque meters' sum, left + right [N m] (the gearbox output torque less
the carrier's inertia torque, which is under 1 % of it in a shift). Levels are window means of it; extremes
(dip, overshoot, tie-up) are taken of it smoothed by the same SMOOTH_S moving average as the acceleration,
so firing ripple does not count as a hole.

Per shift (units in the key names; times s, torques N m, speeds rpm, energy J):
    kind "up"/"down", from, to, complete (False: the trace ends inside the shift; `to` is then the ECU's
    gear request), t_start_s, t_end_s, duration_s, fill_phase_s, torque_phase_s, inertia_phase_s,
    end_phase_s, torque_reduction (the TCU asked the ECU for a cut), torque_cut_max_nm, pedal,
    cut_recovery_s (from t_end until the ECU's cut is fully ramped out; 0 without a cut left)
    pre_torque_nm, post_torque_nm: output torque levels
    dip_nm = max(0, min(pre, post) - min of the output torque over the judged window)
    overshoot_nm = max(0, max of the output torque over the judged window - max(pre, post))
    jerk_pp_mps3: peak-to-peak of d(acceleration_mps2)/dt over the judged window; the acceleration is
        smoothed first by a centred moving average of SMOOTH_S (an odd number of samples, at least one:
        3 samples at 100 Hz, 51 at 2 kHz); the band kept (below ~1/SMOOTH_S = 40 Hz) is what a passenger
        feels, firing pulses are filtered out
    flare_rpm >= 0: the most the turbine speed rises above the synchronous speed of the old gear (upshift)
        or of the new gear (downshift) during the shift; synchronous speed = ratio * final_drive *
        output_speed_rad_s (the carrier) in rpm
    tie_up_nm >= 0: the output torque hole of the torque phase (both clutches carrying torque, so the gear
        set brakes itself): how far the output torque falls, during shift_phase == 2, below the hand-over
        floor min(pre, pre * r_to / r_from) (what the same input torque gives through the lower-torque of
        the two ratios); tie_up = tie_up_nm > tie_up_threshold_nm = max(TIE_UP_ABS_NM, TIE_UP_FRAC * |pre|):
        a hole of a quarter of the drive torque is a sag the driver feels, 30 N m is the torque meters' ripple
        left after the smoothing at low load. In this bench the hole also catches the converter lock-up
        opening at the start of the shift (the TCU releases it when a shift begins), which takes the
        turbine torque away just as a tie-up does
    clutch_energy_j: friction work of the two shift clutches, sum over both of |T_k| * |slip_k| dt, slip
        from the turbine and carrier speeds (slip_k = w_turbine - r_k * final_drive * w_carrier) and the
        torques estimated from the output torque: in the inertia phase only one clutch carries torque
        (the on-coming once the torque phase has handed over; in a power-on downshift, inertia phase first,
        the slipping off-going), so its torque is output / (final_drive * r); in the torque phase the input
        torque is taken as constant (the pre-shift level / (final_drive * r_from) when the torque phase comes
        first, the post level / (final_drive * r_to) otherwise) and the two ratio equations give both clutch
        torques; fill and end phases count as loss-free (kiss-point drag, the closing of a synchronous clutch)
"""

from __future__ import annotations

import math

import numpy as np

PRE_S = 0.2            # pre-shift level window [s]
POST_S = 0.25          # post-shift level window [s]
SETTLE_S = 0.25        # judged after the TCU and the ECU's ramp-out are done [s]
SMOOTH_S = 0.025       # moving-average width: acceleration before differentiating, output torque [s]
TIE_UP_ABS_NM = 30.0   # tie-up threshold: deeper than this ...
TIE_UP_FRAC = 0.25     # ... and than this share of the pre-shift output torque
RPM_PER_RAD_S = 30.0 / math.pi

FIELDS = ("time_s", "shift_phase", "gear", "gear_request", "turbine_speed_rpm", "output_speed_rad_s",
          "halfshaft_torque_left_nm", "halfshaft_torque_right_nm", "acceleration_mps2", "torque_cut_nm",
          "torque_reduction_request", "pedal")


def _f(x) -> float:
    x = float(x)
    return x if math.isfinite(x) else 0.0


def smooth(t: np.ndarray, x: np.ndarray, width_s: float = SMOOTH_S) -> np.ndarray:
    """Centred moving average over width_s (an odd number of samples, at least one; edges: the mean of what
    exists)."""
    n = t.shape[0]
    if n < 2:
        return np.asarray(x, dtype=np.float64)
    dt = float(np.median(np.diff(t)))
    w = max(1, int(round(width_s / dt))) if dt > 0 else 1
    w += 1 - w % 2
    x = np.asarray(x, dtype=np.float64)
    if w == 1:
        return x
    k = np.ones(w)
    return np.convolve(x, k, mode="same") / np.convolve(np.ones(n), k, mode="same")


def smoothed_jerk(t: np.ndarray, accel: np.ndarray, width_s: float = SMOOTH_S) -> np.ndarray:
    """d(accel)/dt [m/s^3] of the acceleration after `smooth`."""
    if t.shape[0] < 2:
        return np.zeros(t.shape[0])
    return np.gradient(smooth(t, accel, width_s), t)


def _stretches(phase: np.ndarray, gear: np.ndarray) -> list[tuple[int, int]]:
    """[i0, i1) of every shift. A shift that follows another at once (the TCU starts the next one on the tick
    after the last ended, so a recording below 4 kHz may show no phase-0 sample between them) is split off
    where the engaged gear changes or the phase falls back to fill."""
    on = (phase != 0).astype(np.int8)
    d = np.diff(on)
    starts = list(np.flatnonzero(d == 1) + 1)
    ends = list(np.flatnonzero(d == -1) + 1)
    if on.size and on[0]:
        starts.insert(0, 0)
    if on.size and on[-1]:
        ends.append(on.size)
    out = []
    for i0, i1 in zip(starts, ends, strict=True):
        ph, g = phase[i0:i1], gear[i0:i1]
        cut = np.flatnonzero(((ph[1:] == 1) & (ph[:-1] > 1)) | (g[1:] != g[:-1])) + 1
        bounds = [i0, *sorted(set((cut + i0).tolist())), i1]
        out.extend((a, b) for a, b in zip(bounds, bounds[1:], strict=False) if b > a)
    return out


def _mean(x: np.ndarray, fallback: float) -> float:
    return float(np.mean(x)) if x.size else fallback


def _clutch_energy(sl, phase, w_t, w_c, t_out, r_from, r_to, fd, pre, post, dt) -> float:
    """See the module docstring; r_off = r_from, r_on = r_to."""
    ph = phase[sl]
    s_off = w_t[sl] - r_from * fd * w_c[sl]
    s_on = w_t[sl] - r_to * fd * w_c[sl]
    tq = t_out[sl] / fd                      # gear-set output torque on the input scale x ratio
    idx_t = np.flatnonzero(ph == 2)
    idx_i = np.flatnonzero(ph == 3)
    torque_first = idx_t.size and (not idx_i.size or idx_t[0] < idx_i[0])
    p = np.zeros(ph.shape[0])
    if idx_i.size:
        if torque_first:   # off-going released: the on-coming carries it all
            p[idx_i] = np.abs(tq[idx_i] / r_to * s_on[idx_i])
        else:              # power-on downshift: the off-going slips, the on-coming only kisses
            p[idx_i] = np.abs(tq[idx_i] / r_from * s_off[idx_i])
    if idx_t.size and r_to != r_from:
        t_in = pre / (fd * r_from) if torque_first else post / (fd * r_to)
        # r_from T_off + r_to T_on = tq, T_off + T_on = t_in
        t_on = (tq[idx_t] - r_from * t_in) / (r_to - r_from)
        t_off = t_in - t_on
        p[idx_t] = np.abs(t_on * s_on[idx_t]) + np.abs(t_off * s_off[idx_t])
    return float(np.sum(p) * dt)


def shift_metrics(trace, gear_ratios, final_drive: float) -> list[dict]:
    """One record per shift in `trace` (a SimResult trace or any mapping of the FIELDS to arrays); gear_ratios
    1..6 and final_drive as in the gearbox parameters. See the module docstring for the definitions."""
    t = np.asarray(trace["time_s"], dtype=np.float64)
    n = t.shape[0]
    if n < 2:
        return []
    phase = np.asarray(trace["shift_phase"])
    gear = np.asarray(trace["gear"])
    spans = _stretches(phase, gear)
    if not spans:
        return []
    ratios = np.asarray(gear_ratios, dtype=np.float64)
    fd = float(final_drive)
    dt = float(np.median(np.diff(t)))
    t_out = np.asarray(trace["halfshaft_torque_left_nm"]) + np.asarray(trace["halfshaft_torque_right_nm"])
    t_smooth = smooth(t, t_out)
    w_t = np.asarray(trace["turbine_speed_rpm"]) / RPM_PER_RAD_S
    w_c = np.asarray(trace["output_speed_rad_s"])
    cut = np.asarray(trace["torque_cut_nm"])
    req = np.asarray(trace["torque_reduction_request"])
    jerk = smoothed_jerk(t, np.asarray(trace["acceleration_mps2"], dtype=np.float64))
    n_pre, n_post, n_settle = (max(1, int(round(s / dt))) for s in (PRE_S, POST_S, SETTLE_S))
    out = []
    prev_end = 0
    for k, (i0, i1) in enumerate(spans):
        next_start = spans[k + 1][0] if k + 1 < len(spans) else n
        complete = i1 < n
        g_from = int(gear[i0])     # the TCU switches `gear` only when the end phase is over
        g_to = int(gear[i1]) if complete else int(np.asarray(trace["gear_request"])[n - 1])
        if not (1 <= g_from <= ratios.size and 1 <= g_to <= ratios.size) or g_from == g_to:
            continue   # not a ratio change between forward gears (nothing to judge against)
        r_from, r_to = ratios[g_from - 1], ratios[g_to - 1]
        # the judged window runs on while the ECU ramps its cut back, then SETTLE_S more
        done = np.flatnonzero(cut[i1:next_start] <= 0.0)
        j = i1 + int(done[0]) if done.size else next_start
        i_judge = min(j + n_settle, next_start)
        pre = _mean(t_out[max(i0 - n_pre, prev_end):i0], float(t_out[i0]))
        post = _mean(t_out[i_judge:min(i_judge + n_post, next_start)], float(t_out[max(i_judge, 1) - 1]))
        win = slice(i0, max(i_judge, i0 + 1))
        lo, hi = float(np.min(t_smooth[win])), float(np.max(t_smooth[win]))
        ph = phase[i0:i1]
        up = g_to > g_from
        sync = (r_from if up else r_to) * fd * w_c[i0:i1]
        flare = max(0.0, float(np.max(w_t[i0:i1] - sync)) * RPM_PER_RAD_S)
        floor = min(pre, pre * r_to / r_from)
        in_torque_phase = ph == 2
        hole = t_smooth[i0:i1][in_torque_phase]
        tie_depth = max(0.0, floor - float(np.min(hole))) if hole.size else 0.0
        tie_threshold = max(TIE_UP_ABS_NM, TIE_UP_FRAC * abs(pre))
        jw = jerk[win]
        out.append({
            "kind": "up" if up else "down",
            "from": g_from,
            "to": g_to,
            "complete": bool(complete),
            "t_start_s": _f(t[i0]),
            "t_end_s": _f(t[i1] if complete else t[n - 1]),
            "duration_s": _f((i1 - i0) * dt),
            "fill_phase_s": _f(np.count_nonzero(ph == 1) * dt),
            "torque_phase_s": _f(np.count_nonzero(in_torque_phase) * dt),
            "inertia_phase_s": _f(np.count_nonzero(ph == 3) * dt),
            "end_phase_s": _f(np.count_nonzero(ph == 4) * dt),
            "pedal": _f(np.asarray(trace["pedal"])[i0]),
            "torque_reduction": bool(np.any(req[i0:i1] > 0.5)),
            "torque_cut_max_nm": _f(np.max(cut[win])),
            "cut_recovery_s": _f((j - i1) * dt),
            "pre_torque_nm": _f(pre),
            "post_torque_nm": _f(post),
            "dip_nm": _f(max(0.0, min(pre, post) - lo)),
            "overshoot_nm": _f(max(0.0, hi - max(pre, post))),
            "jerk_pp_mps3": _f(np.max(jw) - np.min(jw)),
            "flare_rpm": _f(flare),
            "tie_up_nm": _f(tie_depth),
            "tie_up_threshold_nm": _f(tie_threshold),
            "tie_up": bool(tie_depth > tie_threshold),
            "clutch_energy_j": _f(_clutch_energy(slice(i0, i1), phase, w_t, w_c, t_out, r_from, r_to, fd, pre,
                                                 post, dt)),
        })
        prev_end = i_judge
    return out


def shifts_detail(trace, param_values) -> list[dict]:
    """shift_metrics with the gearbox of a parameter set: param_values is ParameterSet.values (component ->
    key -> value) or the ParameterSet itself."""
    values = param_values if isinstance(param_values, dict) else param_values.values
    gb = values["gearbox"]
    return shift_metrics(trace, gb["gear_ratios"], gb["final_drive"])
