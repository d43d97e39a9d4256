"""One PNG per run with what a test engineer checks first (the paper's Fig. 6 and 7).

Stacked panels on one time axis: speed against the schedule and its EPA tolerance band, engine and
turbine speed with the gear, input torque (plus a ~0.1 s zoom on the firing pulse), wheel speeds and
slip, half-shaft torques, and the road (mu, grade). Panels without data show what they can.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, never a display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from numpy.lib.stride_tricks import sliding_window_view  # noqa: E402

from rt_worker.analysis import driveline_validity as dv  # noqa: E402
from rt_worker.analysis.cycle_validity import MPH_MPS  # noqa: E402

FIGSIZE_IN = (12.0, 16.0)
DPI = 110
ZOOM_WIDTH_S = 0.1
BAND_GRID_S = 0.05  # the band's sliding max/min runs on this grid; schedules on whole seconds are exact


def tolerance_band(cycle, t0: float, t1: float, tol_mph: float = 2.0, window_s: float = 1.0):
    """(t, lower, upper) in km/h: tol below the lowest / above the highest schedule point within +-window."""
    half = int(round(window_s / BAND_GRID_S))
    t = np.arange(t0 - window_s, t1 + window_s + BAND_GRID_S / 2, BAND_GRID_S)
    v = sliding_window_view(cycle.speed_at(t), 2 * half + 1)
    tol = tol_mph * MPH_MPS
    return t[half:-half], (v.min(axis=1) - tol).clip(min=0.0) * 3.6, (v.max(axis=1) + tol) * 3.6


def zoom_window(tr, zoom_s: float | None) -> tuple[float, float]:
    """~0.1 s of the pulse from zoom_s, else from the first no-shift sample above 1500 rpm, else mid-run."""
    t = tr["time_s"]
    if zoom_s is None:
        hot = np.flatnonzero((tr["engine_speed_rpm"] > 1500.0) & (tr["shift_phase"] == 0))
        zoom_s = t[hot[0]] if hot.size else t[t.size // 2]
    return float(zoom_s), float(zoom_s) + ZOOM_WIDTH_S


def _title(result) -> str:
    s = result.summary
    cyc = s.get("cycle")
    cyc_txt = (f"cycle {cyc['name']}: {cyc['violations']} violations ({cyc['violation_time_s']:.1f} s), "
               f"max |v - schedule| {cyc['max_speed_error_kmh']:.2f} km/h" if cyc else "no drive cycle")
    slip = s["max_slip"]
    dl = s.get("driveline")
    return (f"{result.scenario}  ({s['sim_time_s']:.0f} s, {s['distance_km']:.2f} km, {s['shifts']} shifts)\n"
            f"{cyc_txt}   |   max slip L/R {slip['left']:.3f}/{slip['right']:.3f}   |   "
            f"energy balance error {s['energy_balance_error']:.1e}"
            + (f"\n{dv.headline(dl)}" if dl else ""))


def _speed(ax, result, tr):
    t = tr["time_s"]
    cyc = result.cycle
    if cyc is not None:
        tb, lo, hi = tolerance_band(cyc, t[0], t[-1])
        ax.fill_between(tb, lo, hi, color="tab:green", alpha=0.25, lw=0, label="EPA band (+-2 mph, +-1 s)")
        ax.plot(tb, cyc.speed_at(tb) * 3.6, color="tab:green", lw=0.8, label=f"schedule {cyc.name}")
    ax.plot(t, tr["vehicle_speed_kmh"], color="k", lw=0.8, label="vehicle")
    violations = (result.summary.get("cycle") or {}).get("violation_list", [])
    for i, v in enumerate(violations):
        ax.axvspan(v["start_s"], v["end_s"], color="tab:red", alpha=0.3, lw=0,
                   label="violation" if i == 0 else None)
    ax.set_ylabel("speed [km/h]")


def _engine(ax, tr):
    t = tr["time_s"]
    ax.plot(t, tr["engine_speed_rpm"], lw=0.8, label="engine")
    ax.plot(t, tr["turbine_speed_rpm"], lw=0.8, label="turbine")
    ax.set_ylabel("speed [rpm]")
    g = ax.twinx()
    g.step(t, tr["gear"], where="post", color="k", lw=0.9, label="gear")
    g.step(t, tr["gear_request"], where="post", color="tab:purple", lw=0.7, ls="--", label="gear request")
    g.set_ylabel("gear [-]")
    g.set_ylim(-1.5, 7.5)
    return g


def _torque(ax, tr, window):
    t = tr["time_s"]
    ax.plot(t, tr["input_torque_airgap_nm"], color="tab:blue", lw=0.3, alpha=0.6,
            label="air-gap (incl. pulse)")
    ax.plot(t, tr["engine_torque_mean_nm"], color="tab:orange", lw=0.9, label="engine mean (before cut)")
    ax.plot(t, tr["input_torque_setpoint_nm"], color="k", lw=0.6, ls="--", label="dyno mean setpoint")
    ax.axvspan(*window, color="tab:red", alpha=0.5, lw=0, label="zoom window")
    ax.set_ylabel("input torque [N m]")


def _zoom(ax, tr, window):
    t = tr["time_s"]
    sel = (t >= window[0]) & (t <= window[1])
    rate = round(1.0 / np.median(np.diff(t))) if t.size > 1 else float("nan")
    ax.plot(t[sel], tr["input_torque_airgap_nm"][sel], ".-", lw=0.9, ms=3, label="air-gap")
    ax.plot(t[sel], tr["engine_torque_mean_nm"][sel], lw=0.9, label="engine mean")
    ax.plot(t[sel], tr["input_shaft_torque_nm"][sel], lw=0.9, label="input shaft meter")
    rpm = np.mean(tr["engine_speed_rpm"][sel]) if sel.any() else float("nan")
    ax.set_title(f"pulse zoom at {window[0]:.2f} s, {rpm:.0f} rpm, trace at {rate:.0f} Hz"
                 + (" (too coarse for the pulse: record at >= 1 kHz)" if rate < 1000 else ""), fontsize=9)
    ax.set_xlim(*window)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("torque [N m]")


def _wheels(ax, tr):
    t = tr["time_s"]
    ax.plot(t, tr["wheel_speed_left_rad_s"], lw=0.8, label="wheel L")
    ax.plot(t, tr["wheel_speed_right_rad_s"], lw=0.8, ls="--", label="wheel R")
    ax.set_ylabel("wheel speed [rad/s]")
    s = ax.twinx()
    s.plot(t, tr["wheel_slip_left"], color="tab:red", lw=0.7, label="slip L")
    s.plot(t, tr["wheel_slip_right"], color="tab:purple", lw=0.7, ls="--", label="slip R")
    s.set_ylabel("slip ratio [-]")
    lim = max(0.05, 1.1 * float(np.nanmax(np.abs(np.r_[tr["wheel_slip_left"], tr["wheel_slip_right"]]))))
    s.set_ylim(-lim, lim)
    return s


def _halfshafts(ax, tr):
    t = tr["time_s"]
    ax.plot(t, tr["halfshaft_torque_left_nm"], lw=0.6, label="left")
    ax.plot(t, tr["halfshaft_torque_right_nm"], lw=0.6, ls="--", label="right")
    ax.set_ylabel("half-shaft torque [N m]")


def _road(ax, tr):
    t = tr["time_s"]
    ax.plot(t, tr["mu_left"], lw=1.0, label="mu L")
    ax.plot(t, tr["mu_right"], lw=1.0, ls="--", label="mu R")
    ax.set_ylabel("peak friction mu [-]")
    ax.set_ylim(0.0, max(1.2, float(np.nanmax(np.r_[tr["mu_left"], tr["mu_right"], 0.0])) * 1.1))
    g = ax.twinx()
    g.plot(t, tr["grade_pct"], color="tab:brown", lw=1.0, label="grade")
    g.set_ylabel("grade [%]")
    return g


def _legend(ax, twin=None):
    h, lab = ax.get_legend_handles_labels()
    if twin is not None:
        h2, lab2 = twin.get_legend_handles_labels()
        h, lab = h + h2, lab + lab2
    ax.legend(h, lab, loc="best", fontsize=8, ncol=min(len(h), 3), framealpha=0.85)


def plot_run(result, path, zoom_s: float | None = None) -> Path:
    """Write the overview PNG of a SimResult to path; zoom_s picks the start of the pulse zoom [s]."""
    tr = result.trace
    if tr.size == 0:
        raise ValueError("empty trace: nothing to plot")
    window = zoom_window(tr, zoom_s)
    fig = plt.figure(figsize=FIGSIZE_IN, dpi=DPI)
    # rows 3 and 5 are spacers: the zoom has its own time axis and needs room for its labels
    gs = fig.add_gridspec(9, 1, height_ratios=[1.4, 1.1, 1.1, 0.22, 0.8, 0.32, 1.0, 1.0, 0.7], hspace=0.12,
                          left=0.07, right=0.93, top=0.93, bottom=0.04)
    main = [fig.add_subplot(gs[i]) for i in (0, 1, 2, 6, 7, 8)]
    for ax in main[1:]:
        ax.sharex(main[0])
    zoom = fig.add_subplot(gs[4])
    ax_speed, ax_eng, ax_tq, ax_wh, ax_hs, ax_road = main
    _speed(ax_speed, result, tr)
    _legend(ax_speed)
    _legend(ax_eng, _engine(ax_eng, tr))
    _torque(ax_tq, tr, window)
    _legend(ax_tq)
    _zoom(zoom, tr, window)
    _legend(zoom)
    _legend(ax_wh, _wheels(ax_wh, tr))
    _halfshafts(ax_hs, tr)
    _legend(ax_hs)
    _legend(ax_road, _road(ax_road, tr))
    for ax in main + [zoom]:
        ax.grid(True, lw=0.3, alpha=0.6)
    for ax in (ax_speed, ax_eng, ax_wh, ax_hs):
        ax.tick_params(labelbottom=False)
    ax_road.set_xlabel("time [s]")
    ax_speed.set_xlim(tr["time_s"][0], tr["time_s"][-1])
    fig.suptitle(_title(result), fontsize=11)
    path = Path(path)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path
