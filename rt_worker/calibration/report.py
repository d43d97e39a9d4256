"""The torque-cut calibration's report figure (PNG) and text summary.

Top row: cost per case (no cut / current table / calibrated), the calibrated table's depth, start and ramp-out
over pedal per shift. Middle row: the metrics the cost weighs, per case. Bottom row: one shift's traces,
no cut vs the current table vs calibrated (output torque, turbine speed with the two synchronous speeds,
vehicle jerk, the ECU's cut).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

TABLES = ("no_cut", "standin", "calibrated")
LABELS = {"no_cut": "no cut", "standin": "current (stand-in)", "calibrated": "calibrated"}


def summary_lines(result: dict) -> list[str]:
    lines = [f"torque-cut calibration of '{result['parameter_set']}' ({result['engine']}, "
             f"{result['wall_time_s']:.1f} s): cost no cut / current / calibrated"]
    for s in result["per_shift"]:
        lines.append(f"  {s['shift']}: {s['cost_no_cut_mean']:7.3f} / {s['cost_standin_mean']:7.3f} / "
                     f"{s['cost_calibrated_mean']:7.3f}  (mean over pedals)")
    for c in result["cases"]:
        p = c["calibrated"]
        flags = (" TIE-UP" if c["tie_up"] else "") + (" FLARE" if c["flare_rpm"] > 50.0 else "")
        lines.append(f"    {c['shift']} pedal {c['pedal']:.2f}: {c['cost_no_cut']:7.3f} / {c['cost_standin']:7.3f} / "
                     f"{c['cost_calibrated']:7.3f}  depth {p['depth_frac']:.3f} start {p['start_s']:.3f} s "
                     f"ramp-out {p['ramp_out_s']:.3f} s{flags}")
    return lines


def pick_example(result: dict) -> tuple[str, float]:
    """The case the calibration improved most over no cut (relative), preferring ones without a tie-up."""
    cases = [c for c in result["cases"] if not c["tie_up"]] or result["cases"]
    c = max(cases, key=lambda c: (c["cost_no_cut"] - c["cost_calibrated"]) / max(c["cost_no_cut"], 1e-9))
    return c["shift"], c["pedal"]


def _bars(a, x, cases, value, names):
    for k, name in enumerate(TABLES):
        a.bar(x + (k - 1) * 0.27, [value(c, name) for c in cases], 0.27, label=LABELS[name])
    a.set_xticks(x, names, fontsize=7, rotation=90)
    a.set_xlim(-0.6, len(cases) - 0.4)


def write_report(result: dict, png: str | Path, example: tuple[str, float] | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rt_worker import paramset
    from rt_worker.analysis.shift_quality import smoothed_jerk
    from rt_worker.calibration.torque_cut import case_traces

    cases = result["cases"]
    names = [f"{c['shift']} @{c['pedal']:g}" for c in cases]
    x = np.arange(len(cases))
    fig = plt.figure(figsize=(22, 18))
    grid = fig.add_gridspec(4, 4)
    a = fig.add_subplot(grid[0, :])
    _bars(a, x, cases, lambda c, n: c[f"cost_{n}"], names)
    a.set_yscale("log")
    a.set_ylabel("cost [-] (log)")
    a.set_title("cost per shift and pedal (a case flagged * has a TCU-side tie-up: its hard penalty is the same for "
                "every table)")
    for i, c in enumerate(cases):
        if c["tie_up"]:
            a.text(i, c["cost_no_cut"] * 1.1, "*", ha="center")
    a.legend(fontsize=8)
    for j, (key, unit) in enumerate((("depth_frac", "-"), ("start_s", "s"), ("ramp_out_s", "s"))):
        a = fig.add_subplot(grid[1, j])
        for s in result["shifts"]:
            cs = [c for c in cases if c["shift"] == s]
            a.plot([c["pedal"] for c in cs], [c["calibrated"][key] for c in cs], "o-", label=s)
            a.plot([c["pedal"] for c in cs], [c["standin"][key] for c in cs], ":", color=a.lines[-1].get_color())
        a.set_xlabel("pedal [-]")
        a.set_ylabel(f"{key} [{unit}]")
        a.set_title(f"calibrated {key} (dotted: current table)")
        a.legend(fontsize=8)
    a = fig.add_subplot(grid[1, 3])
    gain = np.full((len(result["shifts"]), len(result["pedals"])), np.nan)
    for c in cases:
        gain[result["shifts"].index(c["shift"]), result["pedals"].index(c["pedal"])] = \
            100.0 * (c["cost_no_cut"] - c["cost_calibrated"]) / c["cost_no_cut"]
    im = a.imshow(gain, cmap="viridis", aspect="auto")
    a.set_xticks(range(len(result["pedals"])), [f"{p:g}" for p in result["pedals"]])
    a.set_yticks(range(len(result["shifts"])), result["shifts"])
    for (i, j), v in np.ndenumerate(gain):
        a.text(j, i, f"{v:.1f}", ha="center", va="center", color="w", fontsize=8)
    a.set_xlabel("pedal [-]")
    a.set_title("cost reduction vs no cut [%]")
    fig.colorbar(im, ax=a)
    for j, (key, unit) in enumerate((("overshoot_nm", "N m"), ("dip_nm", "N m"), ("jerk_pp_mps3", "m/s^3"),
                                     ("clutch_energy_j", "J"))):
        a = fig.add_subplot(grid[2, j])
        _bars(a, x, cases, lambda c, n, key=key: c["metrics"][n][key], names)
        a.set_title(f"{key} [{unit}]")
        if j == 0:
            a.legend(fontsize=8)
    shift, pedal = example or pick_example(result)
    traces = case_traces(result, shift, pedal)
    gb = paramset.load_components(result["parameter_set"])[1]["gearbox"]
    g = int(shift.split("-")[0])
    ax = [fig.add_subplot(grid[3, j]) for j in range(4)]
    for name, tr in traces.items():
        t = tr["time_s"]
        ax[0].plot(t, tr["halfshaft_torque_left_nm"] + tr["halfshaft_torque_right_nm"], label=name, lw=1)
        ax[1].plot(t, tr["turbine_speed_rpm"], label=name, lw=1)
        ax[2].plot(t, smoothed_jerk(t, tr["acceleration_mps2"]), label=name, lw=1)
        ax[3].plot(t, tr["torque_cut_nm"], label=name, lw=1)
    tr = next(iter(traces.values()))
    w = tr["output_speed_rad_s"] * gb["final_drive"] * 30.0 / np.pi
    for r in (gb["gear_ratios"][g - 1], gb["gear_ratios"][g]):
        ax[1].plot(tr["time_s"], w * r, "k:", lw=0.7)
    on = np.flatnonzero(tr["shift_phase"] != 0)
    lo, hi = (tr["time_s"][on[0]] - 0.3, tr["time_s"][-1]) if on.size else (None, None)
    for a, title in zip(ax, ("output torque (half-shafts) [N m]", "turbine speed [rpm] (dotted: synchronous)",
                             "jerk (smoothed) [m/s^3]", "ECU torque cut [N m]"), strict=True):
        a.set_xlim(lo, hi)
        a.set_xlabel("time [s]")
        a.set_title(f"{shift} at pedal {pedal:g}: {title}", fontsize=9)
        a.legend(fontsize=8)
    fig.suptitle(f"torque-cut calibration, parameter set '{result['parameter_set']}' ({result['date']})")
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 0.98))
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=80)
    plt.close(fig)
    return png
