"""Import of crank-resolved engine torque recordings: what a rig records between the engine and its
flywheel (a torque flange, ~100 kHz), one steady operating point per file.  The recordings feed the
engine-torque-pulse identification.  Users bring their own files, so every defect is rejected with a
MeasurementError that names the file and the reason.

CSV format
----------
    # pedal: 0.45
    # role: fit
    # crank_angle_offset_deg: -12.5
    time_s,crank_angle_deg,torque_nm,speed_rpm
    0.00000000,347.1200,51.874,2001.53
    0.00001000,347.2401,52.310,2001.55
    ...

* Optional leading metadata lines `# key: value`, then one header row of column names, then numeric rows,
  comma separated.  Column names are case-insensitive and carry their unit; other columns are ignored.
* `time_s` (required): strictly increasing, gap-free, constant sample rate.
* crank angle (required), the first present of
    - `crank_angle_deg` / `crank_angle_rad`: the 4-stroke CYCLE angle, either wrapping at 720 deg (4*pi rad)
      or already unwrapped.  A crank-only angle that wraps at 360 deg is rejected: without the cam phase the
      two revolutions of a cycle cannot be told apart.
    - `encoder_count`: cumulative encoder count, with metadata `pulses_per_rev` (angle = count/ppr * 360 deg).
  A quantized angle (the same value on several consecutive samples) is interpolated linearly in time between
  the samples where it changes.  The angle must never decrease (apart from the 720-deg wraps).
* `torque_nm` (required).
* `speed_rpm` or `speed_rad_s` (optional): checked against the angle; derived from the angle when absent.
* `pedal` (optional): pedal position 0..1, constant over the file; else give it as metadata.
* At least 2 whole engine cycles, and at most MAX_DEG_PER_SAMPLE crank degrees per sample.

Metadata keys (case-insensitive):
    pedal                       pedal position, fraction 0..1        } exactly one of these two
    pedal_pct                   pedal position, percent 0..100       } (or the pedal column)
    role                        fit (default) or validate (a held-out point)
    misfire_cylinder            0 (default) = none, else the misfiring cylinder's number 1..n
    torque_sensor_bandwidth_hz  -3 dB frequency of the torque sensor's 2nd-order Butterworth low-pass
    crank_angle_offset_deg      added to the file's angle so that 0 = firing TDC of cylinder 1
    pulses_per_rev              encoder pulses per crank revolution (with encoder_count)
Any other key is kept, as text, in Measurement.extra.

MF4 format (ASAM MDF 4, e.g. written with asammdf)
--------------------------------------------------
* The same channels as the CSV columns; the time is the master channel (no `time_s` channel needed).  All
  channels must share the torque channel's time raster.
* A channel named `crank_angle`, `speed` or `torque` (without a unit suffix) is accepted when its unit field is
  deg/rad, rpm/rad/s or Nm respectively.
* Metadata: a JSON object in the file header comment, e.g. {"pedal": 0.45, "role": "validate"}.  asammdf
  stores a plain comment string as <HDcomment><TX>...</TX></HDcomment> XML; the text of TX is read.

The loaded angle theta_rad is unwrapped, strictly increasing, starts within [0, 4*pi) and is 0 at firing TDC
of cylinder 1 (mod 4*pi).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

CYCLE_DEG = 720.0  # 4-stroke cycle
# 2 deg per sample resolves the 6th order (60 deg period) with 30 samples and keeps the error of resampling
# onto a crank-angle grid small.
MAX_DEG_PER_SAMPLE = 2.0
MIN_CYCLES = 2
GAP_FACTOR = 1.5  # a sample interval longer than this times the median one is a gap (lost samples)
SPEED_TOLERANCE = 0.05  # relative; a speed column in the wrong units is off by far more
PEDAL_COLUMN_TOLERANCE = 0.01  # the pedal column must be constant within this (one operating point per file)
SUFFIXES = (".csv", ".mf4")

_ANGLE_COLUMNS = ("crank_angle_deg", "crank_angle_rad", "encoder_count")
# MF4 channels without a unit suffix: (normalized unit field -> column name, what to tell the user)
_MF4_UNITS = {
    "crank_angle": ({"deg": "crank_angle_deg", "°": "crank_angle_deg", "rad": "crank_angle_rad"}, "deg or rad"),
    "speed": ({"rpm": "speed_rpm", "1/min": "speed_rpm", "rad/s": "speed_rad_s"}, "rpm or rad/s"),
    "torque": ({"nm": "torque_nm"}, "Nm"),
}
_MF4_CHANNELS = (*_ANGLE_COLUMNS, "torque_nm", "speed_rpm", "speed_rad_s", "pedal")
_KNOWN_KEYS = (
    "pedal",
    "pedal_pct",
    "role",
    "misfire_cylinder",
    "torque_sensor_bandwidth_hz",
    "crank_angle_offset_deg",
    "pulses_per_rev",
)


class MeasurementError(ValueError):
    """A measurement file that cannot be used; str() is "path: reason"."""

    def __init__(self, path, reason: str):
        super().__init__(str(path), reason)  # both in args, so the error pickles (process pools)
        self.path = str(path)
        self.reason = reason

    def __str__(self) -> str:
        return f"{self.path}: {self.reason}"


class _Reject(Exception):
    """Raised inside the readers with the reason only; load_measurement adds the path."""


@dataclass(frozen=True, eq=False)  # eq=False: the generated __eq__ cannot compare numpy arrays
class Measurement:
    source: str
    time_s: np.ndarray
    theta_rad: np.ndarray
    torque_nm: np.ndarray
    speed_rpm: np.ndarray
    pedal: float
    role: str = "fit"
    misfire_cylinder: int = 0
    torque_sensor_bandwidth_hz: float | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        for name in ("time_s", "theta_rad", "torque_nm", "speed_rpm"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        if not self.time_s.shape == self.theta_rad.shape == self.torque_nm.shape == self.speed_rpm.shape:
            raise ValueError("time_s, theta_rad, torque_nm and speed_rpm must have the same shape")

    @property
    def sample_rate_hz(self) -> float:
        return 1.0 / float(np.median(np.diff(self.time_s)))

    @property
    def mean_speed_rpm(self) -> float:
        """From the angle travelled: exact, unlike the mean of a noisy speed signal."""
        omega = (self.theta_rad[-1] - self.theta_rad[0]) / (self.time_s[-1] - self.time_s[0])
        return float(omega * 30.0 / math.pi)

    @property
    def n_cycles(self) -> int:
        cycles = (self.theta_rad[-1] - self.theta_rad[0]) / (4.0 * math.pi)
        return int(math.floor(cycles + 1e-9))  # 1e-9: a record of exactly 2 cycles counts as 2


def load_measurement(path) -> Measurement:
    source = str(path)
    p = Path(path)
    try:
        suffix = p.suffix.lower()
        if suffix not in SUFFIXES:
            raise _Reject(f"unknown file type '{p.suffix}': need .csv or .mf4")
        if not p.is_file():
            raise _Reject("file not found")
        columns, meta = _read_csv(p) if suffix == ".csv" else _read_mf4(p)
        return _build(source, columns, meta)
    except _Reject as e:
        raise MeasurementError(source, str(e)) from None


def load_directory(path) -> tuple[list[Measurement], list[MeasurementError]]:
    """Every *.csv / *.mf4 directly in the directory, by name; bad files are returned, not raised."""
    d = Path(path)
    if not d.is_dir():
        raise MeasurementError(path, "directory not found")
    files = sorted((f for f in d.iterdir() if f.suffix.lower() in SUFFIXES and f.is_file()), key=lambda f: f.name)
    if not files:
        raise MeasurementError(path, "no .csv or .mf4 files in the directory")
    good, bad = [], []
    for f in files:
        try:
            good.append(load_measurement(f))
        except MeasurementError as e:
            bad.append(e)
    return good, bad


# ---------------------------------------------------------------------------------------------- writing


def _metadata(m: Measurement) -> dict:
    meta = {"pedal": m.pedal, "role": m.role, "misfire_cylinder": m.misfire_cylinder}
    if m.torque_sensor_bandwidth_hz is not None:
        meta["torque_sensor_bandwidth_hz"] = m.torque_sensor_bandwidth_hz
    # theta is already referenced to TDC 1, so no offset is written and a stale one in extra must not be
    meta.update({k: str(v) for k, v in m.extra.items() if k.lower() not in _KNOWN_KEYS})
    return meta


def _wrapped_deg(m: Measurement) -> np.ndarray:
    return np.mod(np.degrees(m.theta_rad), CYCLE_DEG)


def write_csv(path, m: Measurement) -> None:
    # Time to 1/1000 of a sample interval: fixed decimals, since 8 significant digits stop resolving a 100 kHz
    # raster once t > 100 s.  Angle 1e-4 deg, torque 1 mNm, speed 0.01 rpm: far below a torque sensor's noise.
    decimals = max(0, math.ceil(-math.log10(float(np.median(np.diff(m.time_s)))))) + 3
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        for key, value in _metadata(m).items():
            f.write(f"# {key}: {' '.join(str(value).split())}\n")  # a value must stay on its line
        f.write("time_s,crank_angle_deg,torque_nm,speed_rpm\n")
        data = np.column_stack([m.time_s, _wrapped_deg(m), m.torque_nm, m.speed_rpm])
        np.savetxt(f, data, fmt=[f"%.{decimals}f", "%.4f", "%.3f", "%.2f"], delimiter=",")


def write_mf4(path, m: Measurement) -> None:
    from asammdf import MDF, Signal  # slow import, only needed for MF4

    t = np.asarray(m.time_s, dtype=np.float64)
    mdf = MDF(version="4.10")
    # float32 keeps ~1e-7 relative: 4e-5 deg on the wrapped 0..720 deg angle (it would not on an unwrapped one)
    mdf.append(
        [
            Signal(_wrapped_deg(m).astype(np.float32), t, name="crank_angle_deg", unit="deg"),
            Signal(m.torque_nm.astype(np.float32), t, name="torque_nm", unit="Nm"),
            Signal(m.speed_rpm.astype(np.float32), t, name="speed_rpm", unit="rpm"),
        ],
        common_timebase=True,
    )
    mdf.header.comment = json.dumps(_metadata(m))  # asammdf wraps it as <HDcomment><TX>json</TX>...
    # asammdf.save forces the suffix to ".mf4" ("x.MF4" would be written as "x.mf4", clobbering any such
    # file), so save under a temporary .mf4 name beside the target and move it into place.
    target = Path(path)
    fd, tmp = tempfile.mkstemp(suffix=".mf4", prefix=f".{target.stem}.", dir=target.parent)
    os.close(fd)
    try:
        mdf.save(tmp, overwrite=True)
        os.replace(tmp, target)
    finally:
        mdf.close()
        if os.path.exists(tmp):
            os.remove(tmp)


# ---------------------------------------------------------------------------------------------- reading


def _read_csv(p: Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    try:
        lines = p.read_text(encoding="utf-8-sig").splitlines()  # -sig: a spreadsheet's BOM
    except UnicodeDecodeError:
        raise _Reject("not a text file (not UTF-8)") from None
    except OSError as e:
        raise _Reject(f"cannot read file ({e.strerror or e})") from None
    header_index = next((i for i, line in enumerate(lines) if line.strip() and line.strip()[0] != "#"), None)
    if header_index is None:
        raise _Reject("no header row of column names")
    meta: dict[str, str] = {}
    for line in lines[:header_index]:
        key, colon, value = line.strip().removeprefix("#").partition(":")
        if colon:  # a comment line without a colon is a free remark
            meta[key.strip().lower()] = value.strip()
    names = [name.strip().lower() for name in lines[header_index].split(",")]
    if len(names) == 1 and (";" in names[0] or "\t" in names[0]):
        raise _Reject(f"header row '{lines[header_index].strip()}' is not comma separated")
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise _Reject(f"column {duplicates[0]} appears more than once")

    first_data = header_index + 1
    rows = [line for line in lines[first_data:] if line.strip()]
    if not rows:
        raise _Reject("no data rows")
    try:
        data = np.loadtxt(rows, delimiter=",", ndmin=2, dtype=np.float64, comments=None)
    except ValueError:
        data = None
    if data is None or data.shape[1] != len(names):
        raise _Reject(_first_bad_row(lines, first_data, names))
    return {name: data[:, j] for j, name in enumerate(names)}, meta


def _first_bad_row(lines: list[str], first_data: int, names: list[str]) -> str:
    """Slow scan for the message, only once the fast parser has failed."""
    for index in range(first_data, len(lines)):
        if not lines[index].strip():
            continue
        fields = lines[index].split(",")
        if len(fields) != len(names):
            return f"line {index + 1}: {len(fields)} values, but the header has {len(names)} columns"
        for name, text in zip(names, fields, strict=True):
            try:
                float(text)
            except ValueError:
                return f"line {index + 1}: '{text.strip()}' in column {name} is not a number"
    return "cannot parse the data rows"


def _read_mf4(p: Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    from asammdf import MDF  # slow import, only needed for MF4

    try:
        mdf = MDF(p)
    except Exception as e:  # asammdf raises MdfException, struct/OS errors, ... for a file it cannot read
        raise _Reject(f"not a readable MF4 file ({e})") from None
    with mdf:
        meta = _mf4_metadata(mdf.header.comment)
        found: dict[str, tuple[int, int]] = {}  # lower-case name -> first (group, index), masters skipped
        for name, occurrences in mdf.channels_db.items():
            for group, index in occurrences:
                if mdf.masters_db.get(group) != index:
                    found.setdefault(name.lower(), (group, index))
        try:
            signals = {name: mdf.get(group=g, index=i) for name, (g, i) in found.items() if name in _MF4_CHANNELS}
            for bare, (units, need) in _MF4_UNITS.items():
                if bare in found and not any(c in signals for c in units.values()):  # a suffixed name wins
                    signal = mdf.get(group=found[bare][0], index=found[bare][1])
                    unit = signal.unit.strip().lower().replace("·", "").replace(" ", "")
                    if unit not in units:
                        raise _Reject(f"channel {bare} has unit '{signal.unit}': need {need} (or a unit-suffixed name)")
                    signals[units[unit]] = signal
        except _Reject:
            raise
        except Exception as e:
            raise _Reject(f"cannot read MF4 channels ({e})") from None
    if "torque_nm" not in signals:
        raise _Reject("no torque channel: need torque_nm (or torque with unit Nm)")
    time = np.asarray(signals["torque_nm"].timestamps, dtype=np.float64)
    columns = {"time_s": time}
    for name, signal in signals.items():
        if not np.array_equal(signal.timestamps, time):
            raise _Reject(f"channel {name} is not on the torque channel's time raster: resample to one raster")
        try:
            columns[name] = np.asarray(signal.samples, dtype=np.float64)
        except (TypeError, ValueError):
            raise _Reject(f"channel {name} is not numeric") from None
    return columns, meta


def _mf4_metadata(comment: str) -> dict[str, str]:
    text = comment.strip()
    if text.startswith("<"):  # asammdf's <HDcomment><TX>...</TX>...; {*}: with or without the ASAM namespace
        try:
            tx = ET.fromstring(text).find(".//{*}TX")
        except ET.ParseError:
            tx = None
        text = (tx.text or "").strip() if tx is not None else ""
    if not text:
        return {}
    if not text.startswith("{"):  # a free-text comment from a logger, not metadata
        return {"comment": text}
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as e:
        raise _Reject(f"header comment is not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise _Reject("header comment must be a JSON object")
    return {str(k).lower(): str(v) for k, v in meta.items() if v is not None}


# ---------------------------------------------------------------------------------------------- checking


def _build(source: str, cols: dict[str, np.ndarray], meta: dict[str, str]) -> Measurement:
    if "time_s" not in cols:
        raise _Reject("no time_s column")
    if "torque_nm" not in cols:
        raise _Reject("no torque_nm column")
    angle_name = next((name for name in _ANGLE_COLUMNS if name in cols), None)
    if angle_name is None:
        raise _Reject("no crank angle: need crank_angle_deg, crank_angle_rad or encoder_count")
    ppr = _meta_number(meta, "pulses_per_rev", int)
    if angle_name == "encoder_count" and ppr is None:
        raise _Reject("encoder_count needs metadata pulses_per_rev")
    if ppr is not None and ppr <= 0:
        raise _Reject(f"pulses_per_rev = {ppr} must be positive")
    speed_name = next((name for name in ("speed_rpm", "speed_rad_s") if name in cols), None)

    t = cols["time_s"]
    used = ["time_s", angle_name, "torque_nm"] + [n for n in (speed_name, "pedal") if n in cols]
    for name in used:
        bad = np.flatnonzero(~np.isfinite(cols[name]))
        if bad.size:
            where = f"index {bad[0]}" + ("" if name == "time_s" else f" (t = {t[bad[0]]:.6g} s)")
            raise _Reject(f"non-finite value {cols[name][bad[0]]} in {name} at {where}")

    if t.size < 3:
        raise _Reject(f"only {t.size} samples")
    dt = np.diff(t)
    back = np.flatnonzero(dt <= 0)
    if back.size:
        i = back[0]
        raise _Reject(f"time not strictly increasing at index {i + 1} (t = {t[i]:.9g} s, then {t[i + 1]:.9g} s)")
    dt_median = float(np.median(dt))
    gaps = np.flatnonzero(dt > GAP_FACTOR * dt_median)
    if gaps.size:
        i = gaps[0]
        raise _Reject(
            f"gap of {dt[i] * 1e3:.4g} ms at t = {t[i]:.6g} s (sample interval {dt_median * 1e3:.4g} ms): "
            "the record must be continuous"
        )

    pedal = _pedal(cols, meta)
    role = meta.get("role", "fit").strip().lower()
    if role not in ("fit", "validate"):
        raise _Reject(f"role '{role}' must be fit or validate")
    misfire = _meta_number(meta, "misfire_cylinder", int) or 0
    if misfire < 0:
        raise _Reject(f"misfire_cylinder = {misfire} must be 0 (none) or a cylinder number 1..n")
    bandwidth = _meta_number(meta, "torque_sensor_bandwidth_hz", float)
    if bandwidth is not None and bandwidth <= 0:
        raise _Reject(f"torque_sensor_bandwidth_hz = {bandwidth} must be positive")
    offset_deg = _meta_number(meta, "crank_angle_offset_deg", float) or 0.0

    raw = cols[angle_name]
    if angle_name == "crank_angle_deg":
        deg = raw
    elif angle_name == "crank_angle_rad":
        deg = np.degrees(raw)
    else:
        deg = raw / ppr * 360.0
    deg = _unwrap_deg(deg, t)
    keep, deg = _interpolate_steps(t, deg)
    t = t[keep]
    deg = deg + offset_deg
    deg -= CYCLE_DEG * math.floor(deg[0] / CYCLE_DEG)  # start in the first cycle: same angle mod 720

    rate_hz = 1.0 / dt_median
    rpm = (deg[-1] - deg[0]) / (t[-1] - t[0]) / 6.0  # deg/s -> rpm
    deg_per_sample = 6.0 * rpm / rate_hz
    if deg_per_sample > MAX_DEG_PER_SAMPLE:
        raise _Reject(
            f"sample rate {rate_hz:.0f} Hz too low for {rpm:.0f} rpm: {deg_per_sample:.2f} crank deg per sample, "
            f"need <= {MAX_DEG_PER_SAMPLE} (>= {6.0 * rpm / MAX_DEG_PER_SAMPLE:.0f} Hz)"
        )
    cycles = (deg[-1] - deg[0]) / CYCLE_DEG
    if cycles < MIN_CYCLES:
        raise _Reject(f"only {cycles:.2f} engine cycles (720 deg each) recorded: need at least {MIN_CYCLES}")

    theta = np.radians(deg)
    if speed_name is None:
        speed = np.gradient(theta, t, edge_order=2) * (30.0 / math.pi)
    else:
        speed_raw = cols[speed_name][keep]
        nonpositive = np.flatnonzero(speed_raw <= 0)
        if nonpositive.size:
            i = nonpositive[0]
            raise _Reject(f"{speed_name} not positive ({speed_raw[i]:.4g}) at t = {t[i]:.6g} s: engine not running")
        speed = speed_raw if speed_name == "speed_rpm" else speed_raw * (30.0 / math.pi)
        if abs(np.mean(speed) - rpm) > SPEED_TOLERANCE * rpm:
            raise _Reject(
                f"{speed_name} mean {np.mean(speed_raw):.4g} disagrees with the crank angle's {rpm:.0f} rpm: "
                "wrong units?"
            )

    return Measurement(
        source=source,
        time_s=t,
        theta_rad=theta,
        torque_nm=cols["torque_nm"][keep],
        speed_rpm=speed,
        pedal=pedal,
        role=role,
        misfire_cylinder=misfire,
        torque_sensor_bandwidth_hz=bandwidth,
        extra={k: v for k, v in meta.items() if k not in _KNOWN_KEYS},
    )


def _meta_number(meta: dict[str, str], key: str, kind: type):
    text = meta.get(key)
    if text is None:
        return None
    try:
        value = kind(text.strip())
    except ValueError:
        raise _Reject(f"{key} = '{text}' is not {'an integer' if kind is int else 'a number'}") from None
    if not math.isfinite(value):
        raise _Reject(f"{key} = '{text}' is not finite")
    return value


def _pedal(cols: dict[str, np.ndarray], meta: dict[str, str]) -> float:
    given = {}
    if "pedal" in cols:
        column = cols["pedal"]
        if np.ptp(column) > PEDAL_COLUMN_TOLERANCE:
            raise _Reject(f"pedal column varies ({column.min():.3g}..{column.max():.3g}): one pedal per file")
        given["the pedal column"] = float(np.mean(column))
    if "pedal" in meta:
        given["pedal"] = _meta_number(meta, "pedal", float)
    if "pedal_pct" in meta:
        percent = _meta_number(meta, "pedal_pct", float)
        if not 0.0 <= percent <= 100.0:
            raise _Reject(f"pedal_pct = {percent:g} outside 0..100")
        given["pedal_pct"] = percent / 100.0
    if not given:
        raise _Reject("no pedal: need metadata pedal (0..1) or pedal_pct (0..100), or a pedal column")
    if len(given) > 1:
        raise _Reject(f"pedal given more than once ({', '.join(given)}): give exactly one")
    source, pedal = next(iter(given.items()))
    if not 0.0 <= pedal <= 1.0:
        hint = " (a percentage goes in pedal_pct)" if 1.0 < pedal <= 100.0 else ""
        raise _Reject(f"{source} = {pedal:g} outside 0..1{hint}")
    return pedal


def _unwrap_deg(deg: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Undo the 720-deg wraps (drops of more than half a cycle); reject any other decrease."""
    deg = np.unwrap(deg, period=CYCLE_DEG)
    d = np.diff(deg)
    back = np.flatnonzero(d < 0)
    if back.size:
        i = back[0]
        drop = -d[i]
        if abs(drop - 360.0) < 90.0:  # a 0..360 angle wraps back by 360 deg less one sample's advance
            raise _Reject("crank angle wraps at 360 deg: need the 720-deg cycle angle (cam-phased)")
        raise _Reject(
            f"crank angle decreases by {drop:.4g} deg at t = {t[i + 1]:.6g} s: engine running backwards or "
            "encoder glitch"
        )
    return deg


def _interpolate_steps(t: np.ndarray, deg: np.ndarray) -> tuple[slice, np.ndarray]:
    """A quantized angle (an encoder ticking slower than the sampling) holds its value over several samples.
    Put each tick at the middle of the sample interval it happened in (unbiased), interpolate linearly in
    time, and drop the samples before the first and after the last tick (nothing to interpolate from)."""
    d = np.diff(deg)
    if np.all(d > 0):
        return slice(None), deg
    ticks = np.flatnonzero(d > 0) + 1
    if ticks.size < 2:
        raise _Reject("crank angle does not advance: engine not running")
    t_tick = 0.5 * (t[ticks - 1] + t[ticks])
    keep = slice(int(ticks[0]), int(ticks[-1]))  # the samples between the first and the last tick
    return keep, np.interp(t[keep], t_tick, deg[ticks])
