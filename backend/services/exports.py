"""Exports of a run archive (backend/services/archive.py): CSV here, ASAM MDF 4.10 in exports_mf4.py (its
layout: CAN as bus logging, value-to-text tables, events as MDF events), and the backend's cache of both.

CSV (`export_csv`)
* One header line `time_s,<channel>,...` (channel names carry their units), one row per grid time
  k * (4000 / rate_hz) ticks from the first to the last sample of the selected topics. Floats are written with
  repr(), which round-trips float64 exactly (NaN as "nan"). Streamed in windows, never whole in memory.
* Every topic is resampled onto the grid (RESAMPLING says it in short for the API's description): a grid
  time between two consecutive samples of a topic gets, for a continuous channel, the linear interpolation
  of the two (at a sample's own tick: that sample's exact value), for a discrete one (`discrete` in the
  signal schema rt_worker/signals.py: gear, shift phase, modes, flags) the earlier sample's value
  (sample-and-hold: only values that occurred). Before a topic's first and after its last sample (a slow
  topic at the run's ends) the nearest sample is held, for at most one sample period of that topic. A cell
  is empty only inside a gap in the archive (dropped blocks, which the archive's `gap` events report: two
  consecutive samples further apart than the topic's period): lost data is not made up.
* No anti-alias filter: a grid value is the signal at that instant, not a mean over the grid period (a 4 kHz
  torque pulse on a 100 Hz grid aliases; the MF4 export keeps every topic at its own rate).

The backend's cache (`csv_request`, `ExportPool`)
* A CSV request has one canonical form, which names its file: the rate as whole Hz dividing the tick rate,
  the channels parsed, deduplicated and in the signal schema's order (so `b,a`, `a,b,a` and ` a , b` are
  one file, with its columns in that order). The file is made once; later requests get it.
* Exports run in a pool of EXPORT_WORKERS processes of their own, never in the backend's: a viewer's 48
  concurrent exports queue there and cannot take the GIL from the E-stop. Concurrent requests for one file
  share its one job; each job writes a unique temporary file in the run's folder (tempfile), renamed into
  place when complete, so a failed or concurrent one never leaves or sees half a file.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import csv
import hashlib
import io
import multiprocessing
import os
import tempfile
import threading
from collections.abc import Callable
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np

from backend.services import archive
from rt_worker.signals import NAMES, by_name

WINDOW_S = 10.0  # sim seconds per read window: ~5 MB of trace at the default rates
# csv wants Python objects (~50 bytes a cell): a whole 10 s window at 4 kHz would be ~100 MB of them
CSV_PIECE_ROWS = 8192
RESAMPLING = ("Every topic is resampled onto the rate_hz grid: continuous channels interpolated linearly between "
              "their two neighbouring samples (exact at a sample's own tick), discrete ones (`discrete` in GET "
              "/api/signals: gear, shift phase, modes, flags) held from the earlier sample, so they only take values "
              "that occurred; at the run's ends a slow topic's nearest sample is held for up to one of its sample "
              "periods. A cell is empty only inside a gap of the archive (dropped blocks). No anti-alias filter.")


def _select(layout, channels) -> tuple[list[str], dict[str, list[tuple[int, str]]]]:
    """(column names, {topic: [(column index, channel name)]}); unknown names raise."""
    where = {n: t for t, (_, names) in layout.items() for n in names}
    order = {n: i for i, n in enumerate(NAMES)}
    if channels is None:
        cols = sorted(where, key=lambda n: (order.get(n, len(order)), n))
    else:
        if isinstance(channels, str):
            channels = [channels]
        cols = list(dict.fromkeys(c for c in channels if c != "time_s"))
        unknown = [c for c in cols if c not in where]
        if unknown:
            raise ValueError(f"unknown channels {unknown} (the archive has: {', '.join(sorted(where))})")
    per_topic: dict[str, list[tuple[int, str]]] = {}
    for i, n in enumerate(cols):
        per_topic.setdefault(where[n], []).append((i + 1, n))
    return cols, per_topic


@contextlib.contextmanager
def _text_out(out):
    if isinstance(out, str | Path):
        with open(out, "w", newline="", encoding="utf-8") as f:
            yield f
    elif isinstance(out, io.TextIOBase):
        yield out
    else:  # a binary stream: wrap it, and hand it back unclosed
        w = io.TextIOWrapper(out, encoding="utf-8", newline="", write_through=True)
        try:
            yield w
        finally:
            w.flush()
            w.detach()


def export_csv(mcap_path, out_path_or_file, rate_hz: float | None = None, channels=None) -> int:
    """CSV of the trace resampled onto a rate_hz grid (default: the highest rate among the selected topics; the
    rule in the module docstring). Returns the number of data rows."""
    layout = archive.topic_layout(mcap_path)  # NotAnArchiveError for anything else
    cols, per_topic = _select(layout, channels)
    if rate_hz is None:
        rate_hz = max((layout[t][0] for t in per_topic), default=archive.TICK_HZ)
    ok = isinstance(rate_hz, int | float) and float(rate_hz).is_integer() and 0 < rate_hz <= archive.TICK_HZ
    if not ok or archive.TICK_HZ % int(rate_hz):
        raise ValueError(f"rate_hz {rate_hz!r} does not divide the {archive.TICK_HZ} Hz tick rate")
    step = archive.TICK_HZ // int(rate_hz)
    topics = [_Topic(archive.TICK_HZ // layout[t][0], columns) for t, columns in per_topic.items()]
    rows = 0
    with _text_out(out_path_or_file) as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["time_s", *cols])
        if not per_topic:
            return 0
        next_row = None
        for window in archive.iter_topics(mcap_path, list(per_topic), window_s=WINDOW_S):
            for t, a in zip(per_topic, topics, strict=True):
                if t in window:
                    a.add(window[t])
            if next_row is None and any(len(t.ticks) for t in topics):
                next_row = -(-min(int(t.ticks[0]) for t in topics if len(t.ticks)) // step) * step
            if next_row is not None and all(len(t.ticks) for t in topics):
                # a grid time up to every topic's last sample so far has its samples on both sides in the buffers
                upto = min(int(t.ticks[-1]) for t in topics) + 1
                rows += _write_rows(w, topics, len(cols), next_row, upto, step)
                next_row = max(next_row, -(-upto // step) * step)
                for t in topics:
                    t.drop_before(next_row)
        if next_row is not None:
            last = max(int(t.ticks[-1]) for t in topics if len(t.ticks))
            rows += _write_rows(w, topics, len(cols), next_row, last + 1, step)
    return rows


class _Topic:
    """One topic's samples not yet written past (ticks, values), and how to resample them onto a grid."""

    def __init__(self, decimation: int, columns: list[tuple[int, str]]):
        self.decimation = decimation  # ticks between two consecutive samples
        self.columns = [c for c, _ in columns]
        self.names = [n for _, n in columns]
        self.discrete = np.array([_discrete(n) for n in self.names], bool)
        self.ticks = np.zeros(0, np.int64)
        self.values = np.zeros((0, len(columns)))

    def add(self, a: np.ndarray) -> None:
        self.ticks = np.concatenate([self.ticks, np.rint(a["time_s"] / archive.TICK_S).astype(np.int64)])
        self.values = np.concatenate([self.values, np.column_stack([a[n] for n in self.names])])

    def drop_before(self, tick: int) -> None:
        """Keeps the last sample at or before `tick` (the left neighbour of the grid times from there) and the rest."""
        keep = max(int(np.searchsorted(self.ticks, tick, side="right")) - 1, 0)
        self.ticks, self.values = self.ticks[keep:], self.values[keep:]

    def at(self, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(values (len(grid), channels), whether the topic has a value at each grid tick): the rule in the module
        docstring."""
        k, v = self.ticks, self.values
        if not len(k):
            return np.zeros((len(grid), len(self.names))), np.zeros(len(grid), bool)
        after = np.searchsorted(k, grid, side="left")  # the first sample at or after the grid tick
        before = np.searchsorted(k, grid, side="right") - 1  # the last one at or before it
        edge = (before < 0) | (after >= len(k))
        left = np.where(before < 0, after, before)
        right = np.where(after >= len(k), before, after)
        span = k[right] - k[left]
        has = np.where(edge, np.abs(grid - k[left]) <= self.decimation, span <= self.decimation)
        frac = ((grid - k[left]) / np.maximum(span, 1))[:, None]
        a, b = v[left], v[right]
        out = np.where(frac == 0, a, a + frac * (b - a))  # at a sample: its exact value (no 0 * NaN)
        out[:, self.discrete] = a[:, self.discrete]
        return out, has


def _discrete(name: str) -> bool:
    try:
        return by_name(name).discrete
    except KeyError:  # a channel an older schema had: continuous
        return False


def _write_rows(w, topics: list[_Topic], n_cols: int, lo: int, hi: int, step: int) -> int:
    """Grid rows lo <= tick < hi (lo a multiple of step), CSV_PIECE_ROWS at a time."""
    span = step * CSV_PIECE_ROWS
    if hi - lo > span:
        return sum(_write_rows(w, topics, n_cols, a, min(hi, a + span), step) for a in range(lo, hi, span))
    grid = np.arange(lo, hi, step, dtype=np.int64)
    if not len(grid):
        return 0
    cells = np.full((len(grid), n_cols + 1), "", dtype=object)
    cells[:, 0] = (grid * archive.TICK_S).tolist()
    for topic in topics:
        values, has = topic.at(grid)
        for j, c in enumerate(topic.columns):
            cells[has, c] = values[has, j].tolist()
    w.writerows(cells.tolist())
    return len(grid)


# ------------------------------------------------------------------------------------------- the cache

EXPORT_WORKERS = 2


def csv_request(rate_hz: float, channels: str | None, where: str = "query") -> tuple[int, tuple[str, ...] | None]:
    """The canonical (rate in Hz, channels or None for all) of a CSV request; BodyError (422) naming the
    parameter (in `where`). Channels not in this archive are the export's to refuse (an older archive may have
    others)."""
    from backend.services import catalog  # here, not at the top: the pool's processes need none of its imports

    if not (0 < rate_hz <= archive.TICK_HZ and float(rate_hz).is_integer()) or archive.TICK_HZ % int(rate_hz):
        raise catalog.error([where, "rate_hz"], f"{rate_hz:g} Hz does not divide the {archive.TICK_HZ} Hz tick "
                                                "rate (e.g. 10, 20, 50, 100, 400, 1000 Hz)")
    if channels is None:
        return int(rate_hz), None
    names = {c.strip() for c in channels.split(",")} - {""}
    if not names:
        raise catalog.error([where, "channels"], "no channel named (comma-separated signal names, or leave it "
                                                 "out for all)")
    order = {n: i for i, n in enumerate(NAMES)}
    return int(rate_hz), tuple(sorted(names - {"time_s"}, key=lambda n: (order.get(n, len(order)), n)))


def csv_file_name(rate_hz: int, channels: tuple[str, ...] | None) -> str:
    tag = "all" if channels is None else hashlib.sha256(",".join(channels).encode()).hexdigest()[:16]
    return f"run-{rate_hz}hz-{tag}.csv"


def _make(path: str, write: Callable, args: tuple) -> None:
    """In a pool process: write(mcap..., tmp) to a unique temporary file beside `path`, then rename it."""
    folder, name = os.path.split(path)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=f"-{name}")  # the suffix stays: asammdf
    os.close(fd)                                                                # would add its own
    try:
        write(*args, tmp)
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def _write_csv(mcap, rate_hz, channels, out) -> None:
    export_csv(mcap, out, rate_hz=rate_hz, channels=None if channels is None else list(channels))


def _write_mf4(mcap, out) -> None:
    from backend.services.exports_mf4 import export_mf4  # here: exports_mf4 imports this module (WINDOW_S)

    export_mf4(mcap, out)


def _lowest_priority() -> None:
    """Export processes run at nice 19: on a small host (the worker busy-waits on one of two cores) they take
    only the CPU time the backend leaves, so 48 exports cannot starve an e-stop's request (p99 0.8 s -> see
    benchmarks/README.md)."""
    os.nice(19)


class ExportPool:
    """Makes export files once, in worker processes (see the module docstring); thread-safe."""

    def __init__(self, workers: int = EXPORT_WORKERS):
        self.workers = workers
        self._lock = threading.RLock()  # a job done at once runs its callback (_forget) in _ensure, under it
        self._executor: concurrent.futures.ProcessPoolExecutor | None = None
        self._jobs: dict[Path, concurrent.futures.Future] = {}

    def csv(self, mcap: Path, path: Path, rate_hz: int, channels: tuple[str, ...] | None):
        return self._ensure(path, _write_csv, (str(mcap), rate_hz, channels))

    def mf4(self, mcap: Path, path: Path):
        return self._ensure(path, _write_mf4, (str(mcap),))

    def _ensure(self, path: Path, write: Callable, args: tuple) -> concurrent.futures.Future:
        """A future that is done when `path` exists (its exception: the export's, e.g. ValueError)."""
        with self._lock:
            job = self._jobs.get(path)
            if job is None:
                if path.exists():
                    job = concurrent.futures.Future()
                    job.set_result(None)
                    return job
                job = self._submit(str(path), write, args)
                self._jobs[path] = job
                job.add_done_callback(lambda _: self._forget(path))
            return job

    def _submit(self, *call) -> concurrent.futures.Future:
        if self._executor is None:
            # spawn, not fork: a fork of the backend would copy its threads' locks (zmq, logging) mid-use
            self._executor = concurrent.futures.ProcessPoolExecutor(
                self.workers, mp_context=multiprocessing.get_context("spawn"), initializer=_lowest_priority)
        try:
            return self._executor.submit(_make, *call)
        except BrokenProcessPool:  # a worker died (killed, out of memory): a fresh pool for the next ones
            self._executor = None
            return self._submit(*call)

    def _forget(self, path: Path) -> None:
        with self._lock:
            self._jobs.pop(path, None)


POOL = ExportPool()  # one per process: the processes start on the first export and end with this one
