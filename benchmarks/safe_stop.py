"""Safe-stop traces (issue 12): an e-stop at 20, 50 and 100 km/h, and what the bench and the model car did.

    .venv/bin/python benchmarks/safe_stop.py [--out artifacts/safe_stop] [--json]

Each case runs a library scenario on the worker's batch clock (in-process bench: the very tick of `til sim`)
and presses the e-stop the first time the model's car reaches the case's speed: FTP-75 at 20 and 50 km/h,
and FTP-75's scenario on the WLTC class 3a cycle at 100 km/h (its extra-high phase; US06-like, as the
library has no US06). From the full 4 kHz trace after the press it prints, per case: the output dynos'
deceleration (measured, over 10 ms windows) against estop_decel_mps2 at the wheel radius, the half-shaft
torque against its alarm limit, the tires (kinematic slip above walking pace against the slip of the road's
friction peak, force against mu F_z, wheel modes), the model car's speed (it must not speed up), shifts and
gear requests during the stop, the time to measured rest and the end-state text, and saves a plot per case.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import deque
from pathlib import Path
from typing import NamedTuple

import numpy as np

from rt_worker import safety, scenario, sim
from rt_worker.model import tire, vehicle
from rt_worker.signals import CH
from rt_worker.worker.ipc import MemoryPublisher
from rt_worker.worker.runner import WorkerRun

DECEL_WINDOW_S = 0.01   # the measured speeds carry the drives' ripple: deceleration over 10 ms
PRE_S = 1.0             # trace kept before the press, for the plot


class Case(NamedTuple):
    name: str
    scenario: str
    cycle: str | None
    speed_kmh: float


CASES = (Case("ftp75-20kmh", "ftp75", None, 20.0), Case("ftp75-50kmh", "ftp75", None, 50.0),
         Case("wltc3a-100kmh", "ftp75", "wltc3a", 100.0))


class _Tail(MemoryPublisher):
    """Every block from PRE_S before the press on (a full cycle at 4 kHz would not fit in memory)."""

    def __init__(self, keep_blocks: int):
        super().__init__()
        self.pressed = False
        self.blocks = deque(maxlen=keep_blocks)

    def press(self) -> None:
        self.pressed = True
        self.blocks = deque(self.blocks)

    def publish_block(self, rows, wait_s=0.0) -> bool:
        self.blocks.append(np.array(rows))
        return True

    @property
    def rows(self) -> np.ndarray:
        return np.concatenate(list(self.blocks))


def run_case(case: Case) -> tuple[WorkerRun, dict, np.ndarray, float]:
    """(run, summary, rows at 4 kHz from PRE_S before the press, press time [s])."""
    sc = scenario.load(case.scenario)
    if case.cycle:
        sc = sc.model_copy(update={"cycle": case.cycle, "name": f"{sc.name}-{case.cycle}"})
    pub = _Tail(int(PRE_S / (100 * sim.DT)) + 1)
    run = WorkerRun(sc, "batch", "inprocess", publisher=pub)
    pressed = {}

    def poll():
        if not pressed and run.s.row[CH.vehicle_speed_kmh] >= case.speed_kmh:
            pressed["t"] = run.s.tick * sim.DT
            pub.press()
            run.request_stop(safety.R_ESTOP)

    try:
        summary = run.run(poll)
    finally:
        run.close()
    if not pressed:
        raise RuntimeError(f"{case.name}: the car never reached {case.speed_kmh} km/h")
    return run, summary, pub.rows, pressed["t"]


def _peak_slip(tp, peaks, mu_peak: float) -> float:
    s = np.linspace(0.001, 1.0, 2000)
    return float(s[np.argmax([tire.mu(tp, peaks, x, mu_peak) for x in s])])


def measure(run: WorkerRun, summary: dict, rows: np.ndarray, t_press: float) -> dict:
    """The figures of one case (see the module docstring)."""
    mp, cfg = run.s.params.model, run.s.safety_config
    vp = mp.vehicle
    r = vp.wheel_radius_m
    t = rows[:, CH.time_s]
    a = rows[t > t_press]
    n = max(1, round(DECEL_WINDOW_S / sim.DT))
    w = np.stack([a[:, CH.output_dyno_speed_left_rad_s], a[:, CH.output_dyno_speed_right_rad_s]])
    decel = float(np.max((w[:, :-n] - w[:, n:]) * np.sign(w[:, :-n]) / (n * sim.DT))) if w.shape[1] > n else 0.0
    hs = np.abs(a[:, [CH.halfshaft_torque_left_nm, CH.halfshaft_torque_right_nm]]).max()
    hs_limit = min(x.high for x in cfg.limits if x.channel.startswith("halfshaft_torque") and x.high is not None)
    # the model's own normal load (vehicle.step: static share, load transfer with the last tick's acceleration)
    acc = np.concatenate([[rows[t <= t_press][-1, CH.acceleration_mps2]], a[:-1, CH.acceleration_mps2]])
    theta = np.arctan(a[:, CH.grade_pct] / 100.0)
    mg = vp.mass_kg * vehicle.G
    fz = 0.5 * np.clip(mg * np.cos(theta) * vp.front_static_share
                       - vp.mass_kg * (acc + vehicle.G * np.sin(theta)) * vp.cg_height_m / vp.wheelbase_m, 0.0, mg)
    # the slip ratio says little below walking pace (its floor, vehicle.SLIP_SPEED_FLOOR): there the force does
    rolling = np.abs(a[:, CH.vehicle_speed_kmh]) >= vehicle.SLIP_SPEED_FLOOR * 3.6
    use, slip, peak = 0.0, 0.0, 1.0
    for fx, sl, mu in ((CH.tire_force_left_n, CH.wheel_slip_left, CH.mu_left),
                       (CH.tire_force_right_n, CH.wheel_slip_right, CH.mu_right)):
        use = max(use, float(np.max(np.abs(a[:, fx]) / (a[:, mu] * fz))))
        slip = max(slip, float(np.abs(a[rolling, sl]).max(initial=0.0)))
        peak = min(peak, _peak_slip(mp.tire, mp.tire_peaks, float(a[:, mu].min())))
    rest = cfg.rest_speed_rad_s
    moving = np.flatnonzero(np.abs(w).max(axis=0) >= rest)
    t_rest = float(a[moving[-1] + 1, CH.time_s] - t_press) if len(moving) and moving[-1] + 1 < len(a) else \
        (0.0 if not len(moving) else None)
    end = summary["events"][-1]
    tail = a[a[:, CH.time_s] > a[-1, CH.time_s] - cfg.rest_time_s + 1e-9]
    return {
        "press_s": t_press, "vehicle_kmh_at_press": float(a[0, CH.vehicle_speed_kmh]),
        "dyno_rad_s_at_press": float(w[:, 0].max()),
        "decel_max_rad_s2": decel, "decel_max_mps2": decel * r,
        "decel_limit_rad_s2": cfg.estop_decel_mps2 / r, "decel_limit_mps2": cfg.estop_decel_mps2,
        "halfshaft_max_nm": float(hs), "halfshaft_limit_nm": float(hs_limit),
        "tire_slip_max": slip, "tire_peak_slip": peak, "tire_force_use_max": use,
        "tire_saturated": bool(slip >= peak or use >= 0.95),
        "slip_mode_share": float(np.mean(a[:, [CH.tire_mode_left, CH.tire_mode_right]] == vehicle.SLIP)),
        "vehicle_kmh_max_after_press": float(a[:, CH.vehicle_speed_kmh].max()),
        "pedal_max_after_press": float(a[:, CH.pedal].max()),
        "shifts_started_during_stop": int(np.sum((a[:-1, CH.shift_phase] == 0.0) & (a[1:, CH.shift_phase] > 0.0))),
        "gears_during_stop": sorted({int(g) for g in a[:, CH.gear]}),
        "gear_requests_during_stop": sorted({int(g) for g in a[:, CH.gear_request]}),
        "time_to_measured_rest_s": t_rest, "stop_s": float(a[-1, CH.time_s] - t_press),
        "at_rest_measured_over_rest_time": bool(np.all(np.abs(tail[:, [CH.output_dyno_speed_left_rad_s,
                                                                          CH.output_dyno_speed_right_rad_s]]) < rest)),
        "end_state": summary["state"], "end_text": end["reason"],
    }


def plot(name: str, rows: np.ndarray, t_press: float, fig_path: Path, r: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = rows[:, CH.time_s] - t_press
    fig, ax = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    ax[0].plot(t, rows[:, CH.vehicle_speed_kmh], label="model car [km/h]")
    for ch, lab in ((CH.output_dyno_speed_left_rad_s, "dyno left"), (CH.output_dyno_speed_right_rad_s, "dyno right"),
                    (CH.wheel_speed_left_rad_s, "model wheel left")):
        ax[0].plot(t, rows[:, ch] * r * 3.6, label=f"{lab} (x r) [km/h]", lw=0.8)
    ax[1].plot(t, rows[:, CH.input_torque_setpoint_nm], label="input torque setpoint [N m]")
    ax[1].plot(t, rows[:, CH.halfshaft_torque_left_nm], label="half-shaft left [N m]", lw=0.8)
    ax[1].plot(t, rows[:, CH.halfshaft_torque_right_nm], label="half-shaft right [N m]", lw=0.8)
    ax[2].plot(t, rows[:, CH.wheel_slip_left], label="slip left", lw=0.8)
    ax[2].plot(t, rows[:, CH.wheel_slip_right], label="slip right", lw=0.8)
    ax[2].plot(t, rows[:, CH.tire_mode_left] * 0.1, label="mode left (0.1 = SLIP)", lw=0.8)
    ax[3].plot(t, rows[:, CH.gear], label="gear")
    ax[3].plot(t, rows[:, CH.gear_request], "--", label="gear request")
    ax[3].plot(t, rows[:, CH.pedal] * 6, label="pedal x 6", lw=0.8)
    ax[3].plot(t, rows[:, CH.brake] * 6, label="brake x 6", lw=0.8)
    for a in ax:
        a.axvline(0.0, color="r", lw=0.8)
        a.legend(fontsize=7, loc="upper right")
        a.grid(alpha=0.3)
    ax[0].set_title(f"{name}: e-stop at t = 0")
    ax[3].set_xlabel("time after the e-stop [s]")
    fig.tight_layout()
    fig.savefig(fig_path, dpi=90)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("artifacts/safe_stop"), help="folder for the plots")
    ap.add_argument("--json", action="store_true", help="one JSON object instead of the table")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    results = {}
    for case in CASES:
        print(f"{case.name} ...", file=sys.stderr, flush=True)
        run, summary, rows, t_press = run_case(case)
        results[case.name] = measure(run, summary, rows, t_press)
        fig = args.out / f"{case.name}.png"
        plot(case.name, rows, t_press, fig, run.s.params.model.vehicle.wheel_radius_m)
        results[case.name]["plot"] = str(fig)
    if args.json:
        print(json.dumps(results, indent=1))
        return 0
    print("| case | car at e-stop | dyno decel max (limit) | half-shaft max (limit) | tire slip max (peak) / "
          "force use max | saturated | car max after | gears / requests (shifts begun) | to measured rest | "
          "end state |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, m in results.items():
        print(f"| {name} | {m['vehicle_kmh_at_press']:.1f} km/h | {m['decel_max_rad_s2']:.1f} rad/s² = "
              f"{m['decel_max_mps2']:.2f} m/s² ({m['decel_limit_rad_s2']:.1f} = {m['decel_limit_mps2']:.1f}) | "
              f"{m['halfshaft_max_nm']:.0f} N m ({m['halfshaft_limit_nm']:.0f}) | {m['tire_slip_max']:.3f} "
              f"({m['tire_peak_slip']:.3f}) / {m['tire_force_use_max']:.2f} | "
              f"{'yes' if m['tire_saturated'] else 'no'} | "
              f"{m['vehicle_kmh_max_after_press']:.1f} km/h | {m['gears_during_stop']} / "
              f"{m['gear_requests_during_stop']} ({m['shifts_started_during_stop']}) | "
              f"{m['time_to_measured_rest_s']:.2f} s | "
              f"{m['end_state']}: {m['end_text']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
