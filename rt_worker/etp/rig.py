"""The measurement stand-in: what a rig with an engine on a torque flange would record (DESIGN 3.2).

Each operating point is one file in the format real data uses (rt_worker/etp/measurement.py): time,
cycle crank angle, torque and speed at 100 kHz. The torque is the physics engine's crank torque
(etp/standin_engine.py: Wiebe burn, closed-cycle pressure, slider-crank, reciprocating inertia) with
cycle-to-cycle variation, seen through a torque sensor of finite bandwidth (2nd-order Butterworth) with
white noise; the angle comes from an interpolating encoder (0.01 deg). The engine is held at speed by the rig's dyno.

The grid: fit points on a speed x pedal grid, held-out points between the grid lines (the paper's Fig. 4
validates at points not used to build the maps), and misfire recordings of each cylinder.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy import signal

from rt_worker.etp import standin_engine as se
from rt_worker.etp.measurement import Measurement, write_csv, write_mf4

FIT_SPEEDS_RPM = (750, 1000, 1500, 2000, 2500, 3000, 3500, 4000, 4500, 5000, 5500, 6000)
FIT_PEDALS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0)
# between the grid lines in both speed and pedal: the hardest place for the map interpolation
HELD_OUT = ((875, 0.45), (1250, 0.25), (1750, 0.7), (2250, 0.15), (2750, 0.9), (3250, 0.35),
            (3750, 0.55), (4250, 0.75), (4750, 0.25), (5250, 0.65), (5750, 0.9), (5900, 0.12))
MISFIRE_POINTS = ((1500, 0.3), (1500, 1.0), (3000, 0.6), (4500, 0.3), (4500, 1.0))
MISFIRE_HELD_OUT = ((2250, 0.45),)


@dataclass(frozen=True)
class RigSettings:
    rate_hz: float = 100e3
    cycles: int = 12                      # whole 720-deg cycles per file
    cov_q: float = 0.03                   # heat release, relative std per cylinder-cycle
    sigma_phase_deg: float = 1.0          # combustion phasing std per cylinder-cycle
    noise_nm: float = 1.5                 # torque sensor noise, rms
    speed_noise_rpm: float = 0.3
    torque_sensor_bandwidth_hz: float = 5000.0
    encoder_resolution_deg: float = 0.01  # an interpolating encoder (edge times), as 100 kHz rigs use
    seed: int = 2026


def _sensor(fc_hz: float, rate_hz: float):
    return signal.butter(2, fc_hz, fs=rate_hz)


def synth_point(speed_rpm: float, pedal: float, misfire_cylinder: int = 0, role: str = "fit",
                settings: RigSettings = RigSettings(), seed: int = 0) -> Measurement:
    """One steady operating point as the rig records it."""
    s = settings
    rng = np.random.default_rng([s.seed, seed, 11])
    omega = speed_rpm * math.pi / 30.0
    pre = 1  # one cycle of pre-roll lets the sensor filter settle; it is cut off
    duration = (s.cycles + pre + 0.25) * 4.0 * math.pi / omega
    theta0 = rng.uniform(0.0, 4.0 * math.pi)  # the recording starts anywhere in the cycle
    t, theta = se.crank_angle_trace(speed_rpm, duration, s.rate_hz, theta0)
    true = se.crank_torque(theta, speed_rpm, pedal, misfire_cylinder or None, cov_q=s.cov_q,
                           sigma_phase_deg=s.sigma_phase_deg, seed=int(rng.integers(1 << 31)))
    b, a = _sensor(s.torque_sensor_bandwidth_hz, s.rate_hz)
    seen = signal.lfilter(b, a, true, zi=signal.lfilter_zi(b, a) * true[0])[0]
    seen += s.noise_nm * rng.standard_normal(seen.size)
    keep = t >= pre * 4.0 * math.pi / omega
    angle = np.round(theta[keep] / math.radians(s.encoder_resolution_deg)) * math.radians(s.encoder_resolution_deg)
    return Measurement(
        source="", time_s=t[keep] - t[keep][0], theta_rad=angle, torque_nm=seen[keep],
        speed_rpm=speed_rpm + s.speed_noise_rpm * rng.standard_normal(int(keep.sum())), pedal=float(pedal),
        role=role, misfire_cylinder=int(misfire_cylinder),
        torque_sensor_bandwidth_hz=s.torque_sensor_bandwidth_hz,
        extra={"generator": "rt_worker.etp.rig (physics stand-in, not a measured engine)"})


def plan(speeds=FIT_SPEEDS_RPM, pedals=FIT_PEDALS, held_out=HELD_OUT, misfire=MISFIRE_POINTS,
         misfire_held_out=MISFIRE_HELD_OUT, n_cyl: int = 4) -> list[tuple[str, float, float, int, str]]:
    """(file stem, speed, pedal, misfire cylinder, role) of every recording of a campaign."""
    out = [(f"fit_{n:04.0f}rpm_p{p * 100:03.0f}", n, p, 0, "fit") for n in speeds for p in pedals]
    out += [(f"val_{n:04.0f}rpm_p{p * 100:03.0f}", n, p, 0, "validate") for n, p in held_out]
    for role, pts in (("fit", misfire), ("validate", misfire_held_out)):
        tag = "mis" if role == "fit" else "misval"
        out += [(f"{tag}{c}_{n:04.0f}rpm_p{p * 100:03.0f}", n, p, c, role)
                for n, p in pts for c in range(1, n_cyl + 1)]
    return out


def synth_campaign(out_dir, fmt: str = "mf4", settings: RigSettings = RigSettings(),
                   points=None, progress: Callable[[int, int, str], None] | None = None) -> list[Path]:
    """Write one file per planned point into out_dir; returns the paths. Deterministic for a seed."""
    if fmt not in ("mf4", "csv"):
        raise ValueError(f"format must be mf4 or csv, got {fmt!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    points = plan() if points is None else points
    writer = write_mf4 if fmt == "mf4" else write_csv
    paths = []
    for i, (stem, n, p, cyl, role) in enumerate(points):
        m = synth_point(n, p, cyl, role, settings, seed=i)
        path = out / f"{stem}.{fmt}"
        writer(path, m)
        paths.append(path)
        if progress:
            progress(i + 1, len(points), path.name)
    (out / "RIG.txt").write_text(
        "Stand-in measurement campaign written by `til etp synth` (rt_worker/etp/rig.py).\n"
        f"settings: {asdict(settings)}\nengine: {asdict(se.DEFAULT_PARAMS)}\n")
    return paths
