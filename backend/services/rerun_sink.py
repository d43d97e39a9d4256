"""Trace blocks and run events into rerun (rerun-sdk 0.41): an .rrd file per run, optionally streamed live.

What a rerun user gets (entity paths and series names come from `rt_worker/signals.py`):

- one entity per traced channel, `/<topic>/<name>`, e.g. `/engine/engine_speed_rpm`, `/input_dyno/crank_angle_rad`
  (`time_s` is the timeline, not a series). Every row carries three Scalars: [sample, min, max], drawn as the
  series line `name [unit]` plus thin, faint `min`/`max` lines: the min/max envelope of the source rows between
  this kept sample and the next. The sample is the source value at that time (plain subsampling, no
  filtering), so values read back are exact source values; the envelope keeps what subsampling hides
  visible (combustion pulses at 500 Hz, one-tick spikes, a tire-mode toggle inside 10 ms). Static metadata
  on each entity: `SeriesLines` (names, colours) and `AnyValues` unit / description / topic / rate_hz.
- one duration timeline `sim_time` (simulation time, ns resolution; no log_time / log_tick timelines).
- rates: `DEFAULT_RATES_HZ`, 25 Hz per series except the `engine` and `input_dyno` topics at 100 Hz
  (rerun's plots struggle above ~1 kHz per series, and a row costs rerun ~50 bytes: at these rates a full
  FTP-75 is ~100 MB of .rrd; the lossless record is the MCAP); the worker ticks at 4 kHz. A sample is kept at the first
  source row of every 1/rate bucket of sim time, so a 4 kHz run gives exactly duration * rate rows per series.
- `/events/<type>` `TextLog`s at the event's sim time: state changes (INFO; ERROR when the run faults),
  alarms (warning -> WARN, alarm -> ERROR, shutdown -> CRITICAL), operator commands and worker errors.
  `timing` / `summary` events are not logged (counted as ignored).
- recording id and name = run_id, application id "til", a default blueprint: one plot per topic and the
  event log.

Data is buffered and decimated every ~0.5 s of sim time (FLUSH_S) and on close. The series of a rate group
share their kept times, so they go out as Arrow record batches of up to SERIES_PER_SEND series
(`rr.send_record_batch`; rerun splits each into one chunk per entity): the columnar `send_columns` in bulk,
~4x cheaper than one send_columns per series. The sends of one cut are spread over the following
write_block calls, so no single call pays for all ~43 series.

Closing compacts the finished .rrd (`rerun rrd optimize`: a 20 s run's ~500 chunks of one send each become ~90,
one per entity and ~2 MiB) in a background thread, so the caller (the backend's run service, under its lock) does
not wait for it: the optimised file replaces the written one atomically when done (`wait_optimized`); until then,
or if it fails (counted in stats, the file kept as written), the written file is served, complete and valid.

`RerunServer` runs rerun's gRPC proxy (and by default its web viewer) bound to 127.0.0.1 only: the rerun CLI
and SDK bind 0.0.0.0 by default, which must not happen on a test-cell machine.
"""

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
from collections import deque
from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from rt_worker.signals import N_CHANNELS, SIGNALS

DEFAULT_RATES_HZ = {"*": 25.0, "engine": 100.0, "input_dyno": 100.0}  # "*": every other topic
FLUSH_S = 2.0             # sim time buffered before a send (each send is a chunk per entity, ~1 kB of
                          # overhead each: at 0.5 s a full FTP-75 was 260 MB of .rrd, at 2 s ~130 MB)
MAX_PENDING_ROWS = 20000  # also send when sim time stalls, so the buffer stays bounded
SERIES_PER_SEND = 8       # rerun takes ~40 us per series and send: pieces of 8 keep each write_block short
OPTIMIZE_TIMEOUT_S = 600.0  # `rerun rrd optimize` of the finished file (~0.1 s per 20 s of run here)
STALE_S = 60.0              # a compaction file not written for this long was left by a backend that stopped
LOOPBACK = "127.0.0.1"
ALARM_LEVELS = {"warning": "WARN", "alarm": "ERROR", "shutdown": "CRITICAL"}
_PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
            (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))
_SCALARS_META = {"rerun:archetype": "rerun.archetypes.Scalars", "rerun:component": "Scalars:scalars",
                 "rerun:component_type": "rerun.components.Scalar", "rerun:kind": "data"}


def entity_path(signal_) -> str:
    return f"/{signal_.topic}/{signal_.name}"


def _resolve_rates(rates_hz: dict[str, float] | None) -> list[float]:
    """Per-column rate: a channel key beats a topic key beats "*"."""
    rates = {**DEFAULT_RATES_HZ, **(rates_hz or {})}
    known = {"*"} | {s.topic for s in SIGNALS} | {s.name for s in SIGNALS}
    for key, hz in rates.items():
        if key not in known:
            raise ValueError(f"rates_hz: unknown topic or channel {key!r}")
        if not (np.isfinite(hz) and hz > 0):
            raise ValueError(f"rates_hz[{key!r}] must be a positive number, got {hz!r}")
    return [float(rates.get(s.name, rates.get(s.topic, rates["*"]))) for s in SIGNALS]


class _Group:
    """Series sharing one rate: they share their kept times, so they go out in shared record batches, sliced
    into pieces of SERIES_PER_SEND series (one piece is one send)."""

    def __init__(self, hz: float, cols: list[int]):
        self.hz = hz
        self.period_ns = max(1, round(1e9 / hz))
        self.cols = np.array(cols)
        self.start = 0  # buffer row where this group's unsent interval begins (a kept row)
        time_field = pa.field("sim_time", pa.duration("ns"), metadata={"rerun:kind": "index",
                                                                       "rerun:index_name": "sim_time"})
        self.pieces = []
        for j in range(0, len(cols), SERIES_PER_SEND):
            part = self.cols[j:j + SERIES_PER_SEND]
            fields = [pa.field(SIGNALS[c].name, pa.list_(pa.float64()),
                               metadata={**_SCALARS_META, "rerun:entity_path": entity_path(SIGNALS[c])})
                      for c in part]
            self.pieces.append((part, pa.schema([time_field, *fields])))


def _probe(url: str, timeout_s: float = 1.0) -> str | None:
    """None if something accepts TCP at the URL's host:port, else why not. rerun's GrpcSink would block
    set_sinks() ~5 s and then drop the data silently; a refused loopback connect answers at once."""
    try:
        parts = urllib.parse.urlsplit(url)
        port = parts.port or {"rerun+http": 80, "rerun+https": 443, "rerun": 443}.get(parts.scheme)
        if parts.hostname is None or port is None:
            return f"cannot parse live_url {url!r}"
        socket.create_connection((parts.hostname, port), timeout=timeout_s).close()
        return None
    except (OSError, ValueError) as e:
        return f"live_url {url} unreachable: {e}"


class RerunSink:
    """One run's traces and events into its own `rr.RecordingStream` (never the global one).

    Use from one thread or several (a lock serialises calls). write_block/write_event never raise for a
    rerun-side problem: it is counted and the first message kept in `stats`; the affected batch is dropped.
    """

    def __init__(self, run_id: str, rrd_path: Path | None, live_url: str | None = None,
                 rates_hz: dict[str, float] | None = None, application_id: str = "til",
                 close_timeout_s: float = 10.0):
        rates = _resolve_rates(rates_hz)
        by_rate: dict[float, list[int]] = {}
        for c, s in enumerate(SIGNALS):
            if s.name != "time_s":
                by_rate.setdefault(rates[c], []).append(c)
        self._groups = [_Group(hz, cols) for hz, cols in sorted(by_rate.items())]
        self.run_id, self.rrd_path, self.live_url = run_id, rrd_path, live_url
        self._close_timeout_s = close_timeout_s
        self._lock = threading.Lock()
        self._carry = np.empty((0, N_CHANNELS))
        self._pending: list[np.ndarray] = []
        self._pending_rows = 0
        self._queue: deque = deque()  # decimated pieces waiting for their send
        self._mark_s: float | None = None  # sim time of the last cut
        self._last_t_s = 0.0
        self._closed = False
        self._optimizer: threading.Thread | None = None
        self._stats = {"blocks": 0, "rows": 0, "samples_sent": 0, "sends": 0, "events_logged": 0,
                       "events_ignored": 0, "errors": 0, "first_error": None, "blocks_after_close": 0,
                       "live": False, "rrd_path": str(rrd_path) if rrd_path else None,
                       "optimized": False, "optimize_s": None,
                       "rates_hz": {g.hz: len(g.cols) for g in self._groups}}

        self._rec = rr.RecordingStream(application_id, recording_id=run_id)
        self._rec.set_log_time_enabled(False)  # sim_time is the only timeline a user should pick
        self._rec.set_log_tick_enabled(False)
        sinks = []
        if rrd_path is not None:
            Path(rrd_path).parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(rrd_path)))
        if live_url is not None:
            why = _probe(live_url)
            if why is None:
                sinks.append(rr.GrpcSink(live_url))
                self._stats["live"] = True
            else:
                self._error(why)
        # with no sink at all a RecordingStream buffers everything in memory: then drop data instead
        self._enabled = bool(sinks)
        if self._enabled:
            self._rec.set_sinks(*sinks, default_blueprint=self._blueprint())
            self._rec.send_recording_name(run_id)
            self._log_metadata(rates)

    # -- public API --------------------------------------------------------------------------------------------

    def write_block(self, rows) -> None:
        """Buffer a (n_rows, N_CHANNELS) float64 trace block; sends every FLUSH_S of sim time. ValueError on a
        malformed block (shape, non-numeric, non-finite time_s)."""
        try:
            a = np.array(rows, dtype=np.float64)  # a copy: the publisher may reuse its buffer
        except (TypeError, ValueError) as e:
            raise ValueError(f"trace block is not numeric: {e}") from e
        if a.ndim != 2 or a.shape[1] != N_CHANNELS:
            raise ValueError(f"trace block must be (n_rows, {N_CHANNELS}), got {a.shape}")
        if not np.isfinite(a[:, 0]).all():
            raise ValueError("trace block has a non-finite time_s")
        with self._lock:
            if self._closed:
                self._stats["blocks_after_close"] += 1
                return
            if not len(a):
                return
            self._stats["blocks"] += 1
            self._stats["rows"] += len(a)
            self._last_t_s = float(a[-1, 0])
            if not self._enabled:
                return
            self._pending.append(a)
            self._pending_rows += len(a)
            if self._mark_s is None:
                self._mark_s = float(a[0, 0])
            if self._last_t_s - self._mark_s >= FLUSH_S or self._pending_rows >= MAX_PENDING_ROWS:
                self._mark_s = self._last_t_s
                self._cut(final=False)
            elif self._queue:
                self._send_piece(self._queue.popleft())

    def write_event(self, event: dict) -> None:
        """Log a worker event as a TextLog at its sim time (the latest block's time when it has none)."""
        if not isinstance(event, dict):
            raise ValueError(f"event must be a dict, got {type(event).__name__}")
        kind = event.get("type")
        if kind == "state":
            text = f"{event.get('from')} -> {event.get('to')} ({event.get('reason')})"
            level = "ERROR" if event.get("to") == "faulted" else "INFO"
        elif kind == "alarm":
            text = (f"{event.get('level')}: {event.get('channel')} = {event.get('value')} "
                    f"(limits {event.get('low')} .. {event.get('high')})")
            level = ALARM_LEVELS.get(event.get("level"), "WARN")
        elif kind == "operator":
            text, level = f"operator {event.get('action')}: {event.get('reason')}", "INFO"
        elif kind == "error":
            text, level = str(event.get("error")), "ERROR"
        else:
            with self._lock:
                self._stats["events_ignored"] += 1
            return
        with self._lock:
            if self._closed or not self._enabled:
                self._stats["events_ignored"] += 1
                return
            try:
                t = float(event.get("sim_time_s"))
            except (TypeError, ValueError):
                t = float("nan")
            t = t if np.isfinite(t) else self._last_t_s
            try:
                self._rec.set_time("sim_time", duration=np.timedelta64(round(t * 1e9), "ns"))
                self._rec.log(f"/events/{kind}", rr.TextLog(text, level=level), strict=True)
                self._stats["events_logged"] += 1
            except Exception as e:  # rerun-side: never into the caller
                self._error(f"event: {e}")

    def close(self) -> None:
        """Send what is buffered, finish the .rrd (footer) and drop the live stream. Idempotent. A live server
        that went away is counted in stats; one that stops answering can hold this up to close_timeout_s (plus
        rerun's own ~5 s gRPC shutdown wait)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if not self._enabled:
                return
            self._cut(final=True)
            try:
                self._rec.flush(timeout_sec=self._close_timeout_s)
            except Exception as e:  # e.g. a live server that went away; the file is still finished below
                self._error(f"flush: {e}")
            try:
                self._rec.disconnect()
            except Exception as e:
                self._error(f"disconnect: {e}")
            if self.rrd_path is not None and Path(self.rrd_path).is_file():
                optimizing_path(Path(self.rrd_path)).touch()   # before close returns: wait_final sees it
                self._optimizer = threading.Thread(target=self._optimize, name="til-rrd-optimize", daemon=True)
                self._optimizer.start()

    def wait_optimized(self, timeout_s: float | None = None) -> bool:
        """After close: wait for the compaction; True once the .rrd on disk is the optimised one."""
        if self._optimizer is not None:
            self._optimizer.join(timeout_s)
        return self.stats["optimized"]

    @property
    def stats(self) -> dict:
        with self._lock:
            return dict(self._stats)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- internals ---------------------------------------------------------------------------------------------

    def _optimize(self) -> None:
        """`rerun rrd optimize` into a sibling file, then an atomic replace (a reader sees one file or the other)."""
        path = Path(self.rrd_path)
        tmp = optimizing_path(path)
        t0 = time.perf_counter()
        try:
            r = subprocess.run([_rerun_executable(), "rrd", "optimize", str(path), "-o", str(tmp)],
                               capture_output=True, text=True, timeout=OPTIMIZE_TIMEOUT_S, stdin=subprocess.DEVNULL)
            if r.returncode != 0:
                raise RuntimeError(r.stderr.strip().splitlines()[-1:] or f"exit {r.returncode}")
            os.replace(tmp, path)
        except Exception as e:  # the written file stays: complete, only not compacted
            with self._lock:
                self._error(f"optimize: {e}")
            tmp.unlink(missing_ok=True)
            return
        with self._lock:
            self._stats["optimized"], self._stats["optimize_s"] = True, round(time.perf_counter() - t0, 3)

    def _error(self, message: str) -> None:
        self._stats["errors"] += 1
        if self._stats["first_error"] is None:
            self._stats["first_error"] = message

    def _cut(self, final: bool) -> None:
        """Decimate the buffer per rate group and queue its sends. A group keeps the first row of each 1/rate
        bucket; its envelope needs the next kept row, so the last kept row and the rows after it wait for the
        next cut (all go out when final). Sending is spread: one queued piece per later write_block."""
        self._drain()  # late pieces of the previous cut first: keeps each entity in time order, bounds the queue
        x = np.concatenate([self._carry, *self._pending]) if self._pending else self._carry
        self._pending, self._pending_rows = [], 0
        t_ns = np.rint(x[:, 0] * 1e9).astype(np.int64)  # integer bucketing: no float edge at 0.01 s
        for g in self._groups:
            s = g.start
            if s >= len(x):
                continue
            b = t_ns[s:] // g.period_ns
            keep = np.empty(len(b), dtype=bool)
            keep[0] = True  # the row at g.start is a kept row (or the very first row of the run)
            np.not_equal(b[1:], b[:-1], out=keep[1:])
            idx = np.flatnonzero(keep)
            emit, end = (idx, len(b)) if final else (idx[:-1], idx[-1])
            if len(emit):
                times = pa.array(t_ns[s + emit], type=pa.duration("ns"))
                self._queue.extend((cols, schema, times, x[s:s + end], emit) for cols, schema in g.pieces)
            g.start = s + end
        m = min(g.start for g in self._groups)
        self._carry = x[m:]
        for g in self._groups:
            g.start -= m
        if final:
            self._drain()

    def _drain(self) -> None:
        while self._queue:
            self._send_piece(self._queue.popleft())

    def _send_piece(self, piece) -> None:
        cols, schema, times, rows, emit = piece
        try:
            seg = rows[:, cols]
            lo, hi = np.fmin.reduceat(seg, emit, axis=0), np.fmax.reduceat(seg, emit, axis=0)  # fmin: NaN-tolerant
            n, k = len(emit), len(cols)
            vals = np.stack([seg[emit].T, lo.T, hi.T], axis=-1).reshape(-1)  # series-major [s, min, max] triples
            # one ListArray for the piece, sliced per column (zero-copy) rather than k conversions
            lists = pa.ListArray.from_arrays(pa.array(np.arange(0, 3 * n * k + 1, 3, dtype=np.int32)),
                                             pa.array(vals))
            batch = pa.RecordBatch.from_arrays([times, *(lists.slice(j * n, n) for j in range(k))], schema=schema)
            rr.send_record_batch(batch, recording=self._rec)
            self._stats["sends"] += 1
            self._stats["samples_sent"] += n * k
        except Exception as e:  # rerun-side (or Arrow) failure: drop this piece, keep going
            self._error(f"send: {e}")

    def _log_metadata(self, rates: list[float]) -> None:
        seen: dict[str, int] = {}
        for c, s in enumerate(SIGNALS):
            if s.name == "time_s":
                continue
            j = seen[s.topic] = seen.get(s.topic, -1) + 1
            rgb = _PALETTE[j % len(_PALETTE)]
            names = [f"{s.name} [{s.unit}]", f"{s.name} min", f"{s.name} max"]
            self._rec.log(entity_path(s),
                          rr.SeriesLines(names=names, widths=[1.5, 0.5, 0.5],
                                         colors=[(*rgb, 255), (*rgb, 90), (*rgb, 90)]),
                          rr.AnyValues(unit=s.unit, description=s.description, topic=s.topic, rate_hz=rates[c]),
                          static=True)

    @staticmethod
    def _blueprint():
        topics = list(dict.fromkeys(s.topic for s in SIGNALS if s.name != "time_s"))
        plots = [rrb.TimeSeriesView(origin=f"/{t}", name=t) for t in topics]
        return rrb.Blueprint(rrb.Vertical(rrb.Grid(*plots), rrb.TextLogView(origin="/events", name="events"),
                                          row_shares=[4, 1]), collapse_panels=True)


def optimizing_path(path: Path) -> Path:
    """The sibling file a compaction writes into (it exists while one runs)."""
    return path.with_name(path.name + ".optimizing")


def wait_final(path: Path, timeout_s: float = OPTIMIZE_TIMEOUT_S) -> bool:
    """Wait until no compaction of the .rrd at path is running (a download then serves the final file); False at
    the timeout. A compaction file untouched for STALE_S is one a stopped backend left: removed, not waited on."""
    deadline = time.monotonic() + timeout_s
    tmp = optimizing_path(path)
    while tmp.exists():
        try:
            if time.time() - tmp.stat().st_mtime > STALE_S:
                tmp.unlink(missing_ok=True)
                return True
        except FileNotFoundError:   # (done meanwhile)
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def _rerun_executable() -> str:
    """The rerun CLI next to this interpreter. The bin-dir `rerun` is a Python launcher that runs the binary
    shipped in rerun_cli/ as a child; starting that binary directly saves a process and means signalling our
    child reaches the server."""
    launcher = Path(sys.executable).parent / "rerun"
    try:
        import rerun_cli

        binary = Path(rerun_cli.__file__).parent / "rerun"
        if binary.is_file() and os.access(binary, os.X_OK):
            return str(binary)
    except ImportError:
        pass
    if launcher.exists():
        return str(launcher)
    found = shutil.which("rerun")
    if found is None:
        raise FileNotFoundError("rerun CLI not found (rerun-sdk not installed in this environment?)")
    return found


class RerunServer:
    """rerun's gRPC proxy (`rerun --serve-web` or `--serve-grpc`) bound to 127.0.0.1 only, as a child process.

    `url`: what a RecordingStream (or `RerunSink(live_url=...)`) connects to. `viewer_url`: what a user opens
    on this machine: the web viewer the server hosts (web_viewer=True, works offline) or rerun.io's hosted
    viewer pointed at the local proxy. A native viewer opens `rerun <url>`. Late viewers get what the server
    buffered, up to memory_limit (oldest dropped first). Close the sinks streaming into it first (a sink outliving
    its server only counts an error, but rerun logs transport errors on stderr).
    """

    _LISTEN = re.compile(r"Listening for gRPC connections on ([0-9.]+):(\d+)")
    _WEB = re.compile(r"Hosting a web-viewer at http://([0-9.]+):(\d+)")

    def __init__(self, port: int = 0, memory_limit: str = "25%", web_viewer: bool = True,
                 startup_timeout_s: float = 20.0):
        self._dir = Path(tempfile.mkdtemp(prefix="til-rerun-"))
        self._log = self._dir / "rerun.log"  # a file, not a pipe: nobody has to drain it
        args = [_rerun_executable(), "--serve-web" if web_viewer else "--serve-grpc", "--bind", LOOPBACK,
                "--port", str(port), "--server-memory-limit", memory_limit]
        if web_viewer:
            args += ["--web-viewer-port", "0"]
        env = {**os.environ, "RUST_LOG": "info", "NO_COLOR": "1"}  # the listening line is an INFO log
        with open(self._log, "wb") as log:
            # own session: close() signals the whole group, launcher and server alike
            self._proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                          env=env, start_new_session=True)
        self.port: int | None = None
        self.web_port: int | None = None
        try:
            self._wait_ready(web_viewer, startup_timeout_s)
        except BaseException:
            self.close()
            raise

    def _wait_ready(self, web_viewer: bool, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._proc.poll() is not None:
                raise RuntimeError(f"rerun server exited with {self._proc.returncode}: {self.log_text()[-2000:]}")
            text = self.log_text()
            grpc, web = self._LISTEN.search(text), self._WEB.search(text)
            if grpc and (web or not web_viewer):
                if grpc.group(1) != LOOPBACK or (web and web.group(1) != LOOPBACK):
                    raise RuntimeError(f"rerun server did not bind {LOOPBACK}: {text[-2000:]}")
                self.port, self.web_port = int(grpc.group(2)), int(web.group(2)) if web else None
                try:
                    socket.create_connection((LOOPBACK, self.port), timeout=1.0).close()
                    return
                except OSError:
                    pass
            time.sleep(0.02)
        raise TimeoutError(f"rerun server not ready after {timeout_s} s: {self.log_text()[-2000:]}")

    @property
    def url(self) -> str:
        return f"rerun+http://{LOOPBACK}:{self.port}/proxy"

    @property
    def viewer_url(self) -> str:
        q = urllib.parse.quote(self.url, safe="")
        if self.web_port is not None:
            return f"http://{LOOPBACK}:{self.web_port}/?url={q}"
        return f"https://app.rerun.io/version/{rr.__version__}/index.html?url={q}"

    @property
    def pid(self) -> int:
        return self._proc.pid

    def log_text(self) -> str:
        try:
            return self._log.read_text(errors="replace")
        except OSError:
            return ""

    def close(self) -> None:
        """Terminate the server (SIGTERM to its process group, SIGKILL after 5 s). Idempotent."""
        proc = getattr(self, "_proc", None)
        if proc is not None and proc.poll() is None:
            for sig, wait_s in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
                try:
                    os.killpg(proc.pid, sig)
                    proc.wait(wait_s)
                    break
                except ProcessLookupError:
                    break
                except subprocess.TimeoutExpired:
                    continue
        if hasattr(self, "_dir"):
            shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown: nothing left to do
            pass
