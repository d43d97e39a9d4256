"""Drive cycles: the shipped library in maps/cycles/ and validated import of user CSV files.

Formats read (see maps/cycles/README.md):
- user CSV with a header: time column `time_s` / `t_s` / `time`, speed column `speed_kmh` /
  `speed_mps` / `speed_mph`, or `speed` plus an explicit unit;
- FASTSim CSV (`cycSecs,cycMps,cycGrade,cycRoadType`, some with a UTF-8 BOM and CRLF);
- EPA schedule .txt (`Test Time, secs Target Speed, mph` header, tab-separated seconds and mph).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

MPH_MPS = 0.44704  # exact by definition of the international mile
KMH_MPS = 1.0 / 3.6

# The repo root is the parent of rt_worker/; maps/ is data beside the packages.
CYCLES_DIR = Path(__file__).resolve().parent.parent / "maps" / "cycles"
LIBRARY = {
    "ftp75": "ftpcol.txt",
    "udds": "udds.csv",
    "hwfet": "hwfet.csv",
    "nedc": "nedc.csv",
    "wltc3a": "wltc_3a.csv",
}

# the longest run a scenario may ask for (Scenario.duration_s): a cycle beyond it would make the worker size
# its schedule for it (t = 1e9 s asked for 32 TiB)
MAX_DURATION_S = 36000.0
UNITS = {"km/h": KMH_MPS, "kmh": KMH_MPS, "m/s": 1.0, "mps": 1.0, "mph": MPH_MPS}
TIME_COLUMNS = ("time_s", "t_s", "time", "cycsecs")
# Columns whose name carries the unit; `speed` alone needs speed_unit.
SPEED_COLUMNS = {"speed_kmh": "km/h", "speed_mps": "m/s", "speed_mph": "mph", "cycmps": "m/s"}


class CycleError(ValueError):
    """A drive-cycle file or text that cannot be used; the message names the file and the line."""


@dataclass(frozen=True, eq=False)  # eq=False: element-wise array comparison has no single truth value
class DriveCycle:
    name: str
    time_s: np.ndarray
    speed_mps: np.ndarray
    source: str = ""

    def __post_init__(self) -> None:
        t = np.array(self.time_s, dtype=float)
        v = np.array(self.speed_mps, dtype=float)
        if t.ndim != 1 or t.shape != v.shape or t.size < 2:
            raise ValueError("time_s and speed_mps must be 1-D arrays of equal length >= 2")
        if t[0] != 0.0 or np.any(np.diff(t) <= 0.0) or not np.all(np.isfinite(t)):
            raise ValueError("time_s must start at 0 and be strictly increasing")
        if t[-1] > MAX_DURATION_S:
            raise ValueError(f"time_s ends at {t[-1]:g} s, beyond the {MAX_DURATION_S:g} s (10 h) a cycle may last")
        if not np.all(np.isfinite(v)) or np.any(v < 0.0):
            raise ValueError("speed_mps must be finite and >= 0")
        t.flags.writeable = False  # frozen means frozen: no one edits a shared schedule in place
        v.flags.writeable = False
        object.__setattr__(self, "time_s", t)
        object.__setattr__(self, "speed_mps", v)

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1])

    @property
    def distance_m(self) -> float:
        return float(np.trapezoid(self.speed_mps, self.time_s))

    def speed_at(self, t):
        """Scheduled speed [m/s], linear between points; the first speed before 0, 0 after the end."""
        v = np.interp(t, self.time_s, self.speed_mps, right=0.0)
        return float(v) if np.ndim(v) == 0 else v


def load_cycle(name_or_path: str | Path) -> DriveCycle:
    """A library cycle by name (see LIBRARY), or a CSV / EPA .txt file by path."""
    key = str(name_or_path).lower()
    if isinstance(name_or_path, str) and key in LIBRARY:
        path = CYCLES_DIR / LIBRARY[key]
        return _parse(path.read_text(encoding="utf-8-sig"), key, f"maps/cycles/{LIBRARY[key]}", None)
    path = Path(name_or_path)
    if not path.is_file():
        raise CycleError(f"{name_or_path}: no such library cycle ({', '.join(LIBRARY)}) or file")
    return import_csv(path)


def import_csv(
    path_or_text: str | Path, speed_unit: str | None = None, name: str | None = None
) -> DriveCycle:
    """Read a user cycle from a file path or from CSV text (a str with a newline is taken as text)."""
    if isinstance(path_or_text, str) and "\n" in path_or_text:
        text, label, default_name = path_or_text, "<text>", "imported"
    else:
        path = Path(path_or_text)
        try:
            text = path.read_text(encoding="utf-8-sig")
        except (OSError, UnicodeDecodeError) as e:
            raise CycleError(f"{path}: cannot read: {e}") from e
        label, default_name = str(path), path.stem
    return _parse(text, name or default_name, label, speed_unit)


def _parse(text: str, name: str, label: str, speed_unit: str | None) -> DriveCycle:
    def fail(lineno: int, msg: str) -> CycleError:
        return CycleError(f"{label}, line {lineno}: {msg}")

    lines = [(i + 1, s.strip()) for i, s in enumerate(text.lstrip("\ufeff").splitlines())]
    lines = [(n, s) for n, s in lines if s and not s.startswith("#")]
    if not lines:
        raise fail(1, "empty file")
    if speed_unit is not None and speed_unit.lower() not in UNITS:
        raise fail(lines[0][0], f"unknown speed unit {speed_unit!r} (use one of {', '.join(UNITS)})")

    # EPA schedule: a free-text header (the EPA original has a title line before it), no delimiter
    # that could be split on, so it is recognised by its wording.
    epa = [k for k, (_, s) in enumerate(lines[:2]) if s.lower().startswith("test time")]
    if epa:
        head_no, head = lines[epa[0]]
        data = lines[epa[0] + 1 :]
        unit = "mph" if "mph" in head.lower() else "km/h" if "km/h" in head.lower() else None
        if unit is None:
            raise fail(head_no, f"no speed unit (mph or km/h) in the header {head!r}")
        it, iv, delim = 0, 1, None
    else:
        head_no, head = lines[0]
        data = lines[1:]
        delim = next((d for d in (",", ";", "\t") if d in head), None)
        cols = [c.strip().strip("\"'").lower() for c in head.split(delim)]
        it = next((cols.index(c) for c in TIME_COLUMNS if c in cols), None)
        if it is None:
            raise fail(head_no, f"no time column ({', '.join(TIME_COLUMNS[:3])}) in header {cols}")
        named = [c for c in SPEED_COLUMNS if c in cols]
        if named:
            iv, unit = cols.index(named[0]), SPEED_COLUMNS[named[0]]
            if speed_unit is not None and UNITS[speed_unit.lower()] != UNITS[unit]:
                raise fail(head_no, f"column {named[0]!r} is in {unit}, but speed_unit={speed_unit!r}")
        elif "speed" in cols:
            if speed_unit is None:
                raise fail(head_no, "column 'speed' needs speed_unit (km/h, m/s or mph)")
            iv, unit = cols.index("speed"), speed_unit.lower()
        else:
            raise fail(head_no, f"no speed column ({', '.join(list(SPEED_COLUMNS)[:3])}, speed) in {cols}")

    if len(data) < 2:
        raise fail(data[-1][0] if data else head_no, f"{len(data)} data rows, a cycle needs at least 2")
    t = np.empty(len(data))
    v = np.empty(len(data))
    for k, (n, s) in enumerate(data):
        fields = s.split(delim)
        if len(fields) <= max(it, iv):
            raise fail(n, f"expected at least {max(it, iv) + 1} columns, got {len(fields)}")
        for arr, idx, what in ((t, it, "time"), (v, iv, "speed")):
            try:
                arr[k] = float(fields[idx])
            except ValueError:
                raise fail(n, f"{what} {fields[idx].strip()!r} is not a number") from None
            if not np.isfinite(arr[k]):
                raise fail(n, f"{what} {fields[idx].strip()!r} is not finite")
        if v[k] < 0.0:
            raise fail(n, f"negative speed {v[k]:g}")
    if t[0] != 0.0:
        raise fail(data[0][0], f"time must start at 0, not {t[0]:g}")
    bad = np.flatnonzero(np.diff(t) <= 0.0)
    if bad.size:
        k = bad[0] + 1
        raise fail(data[k][0], f"time {t[k]:g} s is not after the previous {t[k - 1]:g} s")
    if t[-1] > MAX_DURATION_S:
        k = int(np.argmax(t > MAX_DURATION_S))
        raise fail(data[k][0], f"time {t[k]:g} s is beyond the {MAX_DURATION_S:g} s (10 h) a cycle may last")
    return DriveCycle(name=name, time_s=t, speed_mps=v * UNITS[unit], source=label)
