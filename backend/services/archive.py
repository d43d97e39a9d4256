"""The run archive: one MCAP file per run, written while the worker publishes, read by the exports and the API.

File layout (what a Foxglove / rerun / `mcap` CLI user gets)
-------------------------------------------------------------
* Header profile "" (the file mixes ros2msg/CDR and JSON channels, so no single well-known profile fits);
  library "til-archive/2 mcap-python/<version>". zstd chunks of about 1 MiB uncompressed (a crashed
  writer loses at most the open chunk, ~4 s of data at the default rates; 4 MiB chunks would be 2 %
  smaller and lose ~17 s), with message indexes, chunk indexes, statistics and summary offsets, so
  indexed readers (Foxglove, `mcap info`) seek by time.
* One channel per trace topic of the signal schema `rt_worker/signals.py` except `clock`:
  `/til/vehicle`, `/til/road`, `/til/driver`, `/til/engine`, `/til/input_dyno`, `/til/input_dyno_command`,
  `/til/transmission`, `/til/output_dyno`, `/til/wheels`: one message per sample at the topic's rate, so
  Foxglove's Plot shows `/til/engine.engine_speed_rpm` against time. Schema encoding "ros2msg", message
  encoding "cdr", schema name `til_msgs/msg/<Topic>` (e.g. `til_msgs/msg/Engine`): `int64 tick`,
  `float64 time_s` (= tick * 250e-6, to plot against sim seconds), then one `float64 <channel>  # [unit]
  description` per channel in schema order (all 8-aligned: 4 + 8 * (2 + channels) bytes, no padding).
  log_time = publish_time = start_time_ns + tick * 250_000 ns. Channel metadata: rate_hz, decimation,
  tick_s, layout ("sample"), topic.
* A topic above BLOCKS_ABOVE_HZ (1 kHz; by default input_dyno at 4 kHz, the torque pulse) is whole on
  `/til/<topic>_blocks`, one message per worker block (25 ms), schema `til_msgs/msg/<Topic>Block`:
  `int64 first_tick`, `int32 decimation`, then one `float64[] <channel>` per channel holding the block's
  samples (sample i at tick first_tick + i * decimation; log_time from first_tick; layout "batch"); beside
  it `/til/<topic>` one message per sample at PLOT_HZ (100 Hz). Foxglove plots the 4 kHz pulse of one block
  as `/til/input_dyno_blocks.input_torque_airgap_nm[:]`; the readers here read the blocks (lossless).
  Why: a sample message costs its record header (31 bytes, compressed to a few) and a 16-byte message
  index (not compressed; Foxglove's indexed reader needs it) beside 8 bytes a value that float64 physics
  barely compresses, and ~5 us of Python in mcap's add_message. Measured on a whole FTP-75 with its CAN
  frames (benchmarks/archive_layout.py, benchmarks/README.md "Archive layout (issue 15)"): every topic per
  sample, 4 kHz included, 515 MB and 67 ms CPU per second of run; with a 500 Hz plot channel 290 MB, 42 ms;
  250 Hz 269 MB (over the issue's 250 MB: the CAN frames alone are ~26 MB); so the plot channel is 100 Hz and
  the engine and output dynos 200 Hz (a 124 s stretch scaled to the cycle: 238 MB, against 262 MB for the 250 Hz
  layout in the same run).
  Files of til-archive/1 (every topic in blocks, on `/til/<topic>`) read as well: the readers take each
  channel's layout from its schema.
* Rates (DEFAULT_RATES_HZ): a topic at rate r keeps the worker rows whose tick is a multiple of 4000 / r;
  the samples are exact (no averaging), so every topic is lossless at its own rate.
* `/til/can`: ros2msg/CDR `til_msgs/msg/CanFrame` (int64 tick, uint32 frame_id, uint8 direction,
  uint8 dlc, uint8[8] data; fields ordered so that CDR alignment needs no padding: 26 payload bytes).
  log_time from the frame's tick (its wall-clock time_s is not stored).
* `/til/events`: JSON messages, schema encoding "jsonschema" (`til.Event`: an object with a string
  "type" and any other keys). log_time from event["sim_time_s"] when it is a number, else the last
  log_time of the channel; never earlier than the previous event (clamped). The writer adds its own
  events: {"type": "gap", expected_seq, got_seq, missing_blocks, sim_time_s} before a block that
  follows dropped blocks, {"type": "skipped_block", ...} for a duplicate / out-of-order block (not
  written), {"type": "archive_warning", ...} once if time_s is not exactly tick * 250e-6.
* Metadata records: "til.run" (the caller's keys, all str, plus archive_format = "til-archive/2",
  start_time_ns, tick_s, rates_hz (JSON: each topic's lossless rate), channel_rates_hz (JSON: each trace
  channel's rate, `input_dyno_blocks` and the plot channel included), which win over caller keys of the
  same name), written first;
  "til.summary" at close (summary: JSON of the run summary, end_state, stats: JSON of the writer's
  counters). A file without "til.run" is not an archive.

API: ArchiveWriter (write_block, write_can, write_event, stats, flush, close, context manager);
readers read_topics, iter_topics (windows, bounded memory), read_events, read_can, read_metadata,
topic_layout. Readers take closed files (indexed) and unclosed ones (streamed up to the last whole chunk).

Checked with: mcap's own reader, a CDR decode from the schema text alone (tests/backend/services/test_record.py;
mcap_ros2 is not in the environment), and `rerun mcap convert`,
which decodes every topic by ROS 2 reflection into one struct per message (e.g. component
`til_msgs.msg.Engine:message`) on the message_log_time timeline; `rerun mcap check` finds no issues.
Foxglove shows log times as dates: start_time_ns = 0 puts the run at 1970-01-01 (sim time = seconds
since the epoch); pass the run's wall-clock start to see real dates.
"""

from __future__ import annotations

import io
import json
import math
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from backend.services.archive_layout import (
    BATCH,
    CDR_HEADER,
    SAMPLE,
    NotAnArchiveError,
    decode_batch,
    decode_samples,
    encode_batch,
    encode_samples,
    parse_schema,
    ros2msg_schema,
    schema_name,
)
from rt_worker.signals import N_CHANNELS, SIGNALS, TRACE_DTYPE
from rt_worker.worker.can_bus import TRACE_DTYPE as CAN_DTYPE
from rt_worker.worker.contract import TICK_HZ, TICK_PERIOD_S

FORMAT = "til-archive/2"
READABLE_FORMATS = ("til-archive/1", FORMAT)  # /1: every trace topic in blocks, read as its schemas say
TICK_S = TICK_PERIOD_S
TICK_NS = round(TICK_PERIOD_S * 1e9)

# Hz per topic, for long cycles (a full FTP-75 within 250 MB with CAN): input_dyno (air-gap and shaft torque, crank
# angle) carries the torque pulse (orders 2/4/6, up to 600 Hz at 6000 rpm), so it keeps the full tick rate; engine
# speed and the half-shaft torques 200 Hz; shift states, wheels, what the model commands the drive (a slow
# mean setpoint and the k_c factors) and the vehicle 100 Hz; the road schedule 10 Hz. A scenario asks for
# more where it needs it (`recording.archive_hz`, e.g. 1 kHz half-shaft torques for shift quality). A topic
# this table does not name is kept at the full tick rate.
# Sizes of the layouts tried: benchmarks/README.md "Archive layout (issue 15)". input_dyno's blocks are ~130 MB
# of a FTP-75: three float64 channels at 4 kHz are 96 kB/s raw and float64 physics barely compresses (zstd
# level 3 to 15 changes it by 2 %). (The blocks-only layout before, til-archive/1, without CAN frames: 192 MB
# at these rates, 221 MB with engine/output_dyno at 500 Hz and transmission/wheels at 200 Hz.)
DEFAULT_RATES_HZ = {
    "input_dyno": 4000, "engine": 200, "output_dyno": 200, "transmission": 100, "wheels": 100,
    "input_dyno_command": 100, "vehicle": 100, "driver": 100, "road": 10,
}
COMPACT_RATES_HZ = {
    "input_dyno": 1000, "input_dyno_command": 100, "engine": 200, "output_dyno": 200, "transmission": 200,
    "wheels": 200, "vehicle": 100, "road": 10, "driver": 100,
}

# A topic above BLOCKS_ABOVE_HZ is stored whole in blocks on /til/<topic>_blocks, beside a PLOT_HZ one-message-
# a-sample channel /til/<topic> (measured in benchmarks/README.md, "Archive layout (issue 15)": a sample message
# costs its record header and a 16-byte message index, so 4 kHz per sample would not fit a FTP-75 in 250 MB)
BLOCKS_ABOVE_HZ = 1000
PLOT_HZ = 100
BLOCKS_SUFFIX = "_blocks"

TOPICS = tuple(dict.fromkeys(s.topic for s in SIGNALS if s.topic != "clock"))
TOPIC_SIGNALS = {t: tuple(s for s in SIGNALS if s.topic == t) for t in TOPICS}
_COLUMNS = {t: np.array([i for i, s in enumerate(SIGNALS) if s.topic == t]) for t in TOPICS}
_TIME_COL = [s.name for s in SIGNALS].index("time_s")
CAN_TOPIC, EVENTS_TOPIC = "/til/can", "/til/events"

# CAN payload layout after the 4-byte header: each primitive sits at a multiple of its own size
# relative to byte 4 (tick 0, frame_id 8, direction 12, dlc 13, data 14..21), hence this field order.
_CAN_CDR = np.dtype({"names": ["hdr", "tick", "frame_id", "direction", "dlc", "data"],
                     "formats": ["V4", "<i8", "<u4", "u1", "u1", ("u1", 8)],
                     "offsets": [0, 4, 12, 16, 17, 18], "itemsize": 26})
_CAN_SCHEMA = """# TiL CAN frame between ECU and TCU (rt_worker/worker/can_bus.py), one message per frame
int64 tick  # 250 us simulation tick of the frame: sim time = tick * 250e-6 s
uint32 frame_id  # CAN arbitration id
uint8 direction  # 1 TX, 0 RX, as seen by the ECU node
uint8 dlc  # data length code
uint8[8] data  # payload bytes
"""
_EVENT_SCHEMA = {
    "title": "til.Event", "type": "object", "required": ["type"], "additionalProperties": True,
    "properties": {
        "type": {"type": "string", "description": "state, alarm, operator, timing, summary, error, gap, ..."},
        "sim_time_s": {"type": ["number", "null"], "description": "simulation time of the event"},
        "wall_time": {"description": "wall-clock time as the publisher gave it"},
    },
}


# what mcap's parsers raise on a file cut mid-record (EndOfFile is an McapError; a cut message index
# reaches struct.unpack short)
_TRUNCATED = (McapError, struct.error)


def topic_path(topic: str) -> str:
    return f"/til/{topic}"


def _resolve_rates(rates_hz: dict | None) -> dict[str, int]:
    """Rates merged over the defaults, validated: known topic, integer Hz dividing 4000."""
    rates = {t: DEFAULT_RATES_HZ.get(t, TICK_HZ) for t in TOPICS}  # lossless for a topic added later
    for topic, r in (rates_hz or {}).items():
        if topic not in TOPIC_SIGNALS:
            raise ValueError(f"unknown topic {topic!r} in rates_hz (topics: {', '.join(TOPICS)})")
        rates[topic] = r
    for topic, r in rates.items():
        ok = isinstance(r, int | float) and math.isfinite(r) and float(r).is_integer() and 0 < r <= TICK_HZ
        if not ok or TICK_HZ % int(r):
            raise ValueError(f"rate {r!r} Hz for topic {topic!r} does not divide the {TICK_HZ} Hz tick rate")
        rates[topic] = int(r)
    return rates


def _str(x) -> str:
    try:
        return str(x)
    except Exception:  # an event must never take the writer down, not even with a broken __str__
        return f"<unprintable {type(x).__name__}>"


def _jsonable(x, depth=0):
    """Anything -> JSON-safe: numpy -> python, non-finite floats -> str, unknown objects -> str."""
    if depth > 32:
        return _str(x)
    if isinstance(x, np.generic | np.ndarray):
        x = x.tolist()
    if x is None or isinstance(x, bool | int | str):
        return x
    if isinstance(x, float):
        return x if math.isfinite(x) else str(x)
    if isinstance(x, dict):
        return {_str(k): _jsonable(v, depth + 1) for k, v in x.items()}
    if isinstance(x, list | tuple | set | frozenset):
        return [_jsonable(v, depth + 1) for v in x]
    return _str(x)


class ArchiveWriter:
    """Writes one run to an MCAP file at `path` (see the module docstring for the layout). One thread."""

    def __init__(self, path, metadata: dict[str, str], rates_hz: dict[str, float] | None = None,
                 start_time_ns: int = 0, *, first_seq: int | None = None, chunk_size: int = 1 << 20,
                 blocks_above_hz: int = BLOCKS_ABOVE_HZ, plot_hz: int = PLOT_HZ):
        self.rates_hz = _resolve_rates(rates_hz)
        self.start_time_ns = int(start_time_ns)
        if self.start_time_ns < 0:
            raise ValueError(f"start_time_ns must be >= 0, got {start_time_ns}")
        if TICK_HZ % plot_hz:
            raise ValueError(f"plot_hz {plot_hz!r} does not divide the {TICK_HZ} Hz tick rate")
        self.path = Path(path)
        self._expected_seq = None if first_seq is None else int(first_seq)
        self._file = open(self.path, "wb")
        self._closed = False
        self._warned_time = False
        w = self._w = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        w.start(profile="", library=f"{FORMAT} {LIBRARY_IDENTIFIER}")
        # what each topic goes out as: (kind, channel key, topic, rate): one message per sample at the topic's
        # rate, or above blocks_above_hz its blocks at that rate and a plot_hz sample channel beside them
        plan = []
        for t in TOPICS:
            r = self.rates_hz[t]
            if r > blocks_above_hz:
                plan += [(BATCH, t + BLOCKS_SUFFIX, t, r), (SAMPLE, t, t, min(r, plot_hz))]
            else:
                plan.append((SAMPLE, t, t, r))
        run = {str(k): str(v) for k, v in (metadata or {}).items()}
        # the writer's own keys win: the reader depends on them
        run.update(archive_format=FORMAT, start_time_ns=str(self.start_time_ns), tick_s=repr(TICK_S),
                   rates_hz=json.dumps(self.rates_hz),
                   channel_rates_hz=json.dumps({key: r for _, key, _, r in plan}))
        w.add_metadata("til.run", run)
        self._streams = []  # (kind, channel id, channel key, decimation, columns)
        for kind, key, t, r in plan:
            sid = w.register_schema(schema_name(t, kind), "ros2msg",
                                    ros2msg_schema(t, kind, TOPIC_SIGNALS[t]).encode())
            meta = {"rate_hz": str(r), "decimation": str(TICK_HZ // r), "tick_s": repr(TICK_S), "layout": kind,
                    "topic": t}
            self._streams.append((kind, w.register_channel(topic_path(key), "cdr", sid, meta), key,
                                  TICK_HZ // r, _COLUMNS[t]))
        sid = w.register_schema("til_msgs/msg/CanFrame", "ros2msg", _CAN_SCHEMA.encode())
        self._can_chan = w.register_channel(CAN_TOPIC, "cdr", sid)
        sid = w.register_schema("til.Event", "jsonschema", json.dumps(_EVENT_SCHEMA).encode())
        self._ev_chan = w.register_channel(EVENTS_TOPIC, "json", sid)
        self._seq = {c: 0 for c in [*(s[1] for s in self._streams), self._can_chan, self._ev_chan]}
        self._last_event_ns = self.start_time_ns
        self._counts = {"blocks": 0, "rows": 0, "gaps": 0, "missing_blocks": 0, "skipped_blocks": 0,
                        "events": 0, "can_frames": 0}
        self._samples = {s[2]: 0 for s in self._streams}
        self._msgs = {s[2]: 0 for s in self._streams}

    # -- trace blocks ----------------------------------------------------------------------------------
    def write_block(self, seq: int, rows) -> None:
        """One worker block: float64 (n, N_CHANNELS) or structured TRACE_DTYPE, rows in tick order."""
        block = self._as_block(rows)
        self._check_open()
        seq = int(seq)
        t0 = float(block[0, _TIME_COL]) if len(block) else None
        if self._expected_seq is not None and seq != self._expected_seq:
            if seq < self._expected_seq:
                self._counts["skipped_blocks"] += 1
                self.write_event({"type": "skipped_block", "expected_seq": self._expected_seq, "got_seq": seq,
                                  "reason": "duplicate or out of order", "sim_time_s": None})
                return
            missing = seq - self._expected_seq
            self._counts["gaps"] += 1
            self._counts["missing_blocks"] += missing
            self.write_event({"type": "gap", "expected_seq": self._expected_seq, "got_seq": seq,
                              "missing_blocks": missing, "sim_time_s": t0})
        self._expected_seq = seq + 1
        self._counts["blocks"] += 1
        self._counts["rows"] += len(block)
        if len(block):
            self._write_rows(block)

    def _as_block(self, rows) -> np.ndarray:
        if not isinstance(rows, np.ndarray):
            raise ValueError(f"trace block must be a numpy array, got {type(rows).__name__}")
        if rows.dtype.names is not None:
            if rows.dtype != TRACE_DTYPE or rows.ndim != 1:
                raise ValueError(f"structured trace block must be 1-D TRACE_DTYPE, got shape {rows.shape} "
                                 f"with fields {rows.dtype.names[:3]}... ({len(rows.dtype.names)} fields)")
            rows = np.ascontiguousarray(rows).view(np.float64).reshape(len(rows), N_CHANNELS)
        elif rows.dtype != np.float64 or rows.ndim != 2 or rows.shape[1] != N_CHANNELS:
            raise ValueError(f"trace block must be float64 (n, {N_CHANNELS}), got {rows.dtype} {rows.shape}")
        t = rows[:, _TIME_COL]
        if not np.all(np.isfinite(t)) or (len(t) and (t.min() < 0 or t.max() > 1e9)):
            raise ValueError("trace block has a time_s that is not finite or outside 0..1e9 s")
        return rows

    def _write_rows(self, block: np.ndarray) -> None:
        time_s = block[:, _TIME_COL]
        ticks = np.rint(time_s / TICK_S).astype(np.int64)
        if not self._warned_time and not np.array_equal(ticks * TICK_S, time_s):
            self._warned_time = True  # the reader rebuilds time_s as tick * 250e-6: say once that it will differ
            bad = int(np.flatnonzero(ticks * TICK_S != time_s)[0])
            self.write_event({"type": "archive_warning", "sim_time_s": float(time_s[bad]),
                              "message": "time_s is not tick * 250e-6; the archive stores the rounded tick"})
        # every message of the block encoded into one byte string, then written in time order (a batch message
        # at its first sample; ties in stream order): per message only the slice and add_message
        raws, lts, chans, seqs, sizes = [], [], [], [], []
        for kind, c, key, decim, cols in self._streams:
            keep = np.flatnonzero(ticks % decim == 0)
            n = len(keep)
            if not n:
                continue
            if kind == SAMPLE:
                enc = encode_samples(ticks[keep], block[keep][:, cols], TICK_S)
                raws.append(enc.tobytes())
                lts.append(ticks[keep])
                sizes.append(np.full(n, enc.itemsize))
            else:
                raws.append(encode_batch(int(ticks[keep[0]]), decim, block[keep][:, cols]))
                lts.append(ticks[keep[:1]])
                sizes.append(np.array([len(raws[-1])]))
            m = len(sizes[-1])
            chans.append(np.full(m, c))
            seqs.append((self._seq[c] + np.arange(m)) & 0xFFFFFFFF)
            self._seq[c] = (self._seq[c] + m) & 0xFFFFFFFF
            self._samples[key] += n
            self._msgs[key] += m
        if not raws:
            return
        raw, size = b"".join(raws), np.concatenate(sizes)
        ends = np.cumsum(size)
        lt = self.start_time_ns + np.concatenate(lts) * TICK_NS
        order = np.argsort(lt, kind="stable")
        add = self._w.add_message
        for c, t, a, b, s in zip(np.concatenate(chans)[order].tolist(), lt[order].tolist(),
                                 (ends - size)[order].tolist(), ends[order].tolist(),
                                 np.concatenate(seqs)[order].tolist(), strict=True):
            add(c, t, raw[a:b], t, s)

    # -- CAN and events --------------------------------------------------------------------------------
    def write_can(self, frames) -> None:
        """CAN frames (rt_worker.worker.can_bus.TRACE_DTYPE), stored in tick order within the batch."""
        self._check_open()
        if not isinstance(frames, np.ndarray) or frames.dtype.names is None or not set(
                ("tick", "direction", "frame_id", "dlc", "data")) <= set(frames.dtype.names):
            got = getattr(frames, "dtype", type(frames).__name__)
            raise ValueError(f"CAN frames must be a can_bus.TRACE_DTYPE array, got {got!r}")
        frames = frames.reshape(-1)
        if not len(frames):
            return
        if frames["tick"].min() < 0:
            raise ValueError("CAN frames with a negative tick")
        frames = frames[np.argsort(frames["tick"], kind="stable")]
        enc = np.zeros(len(frames), _CAN_CDR)
        enc["hdr"] = CDR_HEADER
        for f in ("tick", "frame_id", "direction", "dlc", "data"):
            enc[f] = frames[f]
        raw, width = enc.tobytes(), _CAN_CDR.itemsize
        c, add = self._can_chan, self._w.add_message
        lts = (self.start_time_ns + frames["tick"].astype(np.int64) * TICK_NS).tolist()
        for k, lt in enumerate(lts):
            add(c, lt, raw[k * width:(k + 1) * width], lt, self._seq[c])
            self._seq[c] = (self._seq[c] + 1) & 0xFFFFFFFF
        self._counts["can_frames"] += len(frames)

    def write_event(self, event: dict) -> None:
        """One event; never raises for odd content (it is converted to JSON-safe values)."""
        self._check_open()
        ev = _jsonable(event) if isinstance(event, dict) else {"type": "unknown", "value": _jsonable(event)}
        if not isinstance(ev.get("type"), str):
            ev = {**ev, "type": str(ev.get("type", "unknown"))}
        lt = self._last_event_ns
        st = ev.get("sim_time_s")
        if isinstance(st, int | float) and not isinstance(st, bool) and math.isfinite(st) and abs(st) < 1e9:
            lt = max(lt, self.start_time_ns + round(st * 1e9))  # clamp: a channel's log times never go back
        self._last_event_ns = lt
        c = self._ev_chan
        self._w.add_message(c, lt, json.dumps(ev, allow_nan=False).encode(), lt, self._seq[c])
        self._seq[c] = (self._seq[c] + 1) & 0xFFFFFFFF
        self._counts["events"] += 1

    # -- bookkeeping -----------------------------------------------------------------------------------
    @property
    def stats(self) -> dict:
        out = dict(self._counts, samples=dict(self._samples), messages=dict(self._msgs))
        out["bytes_written"] = self._file.tell() if not self._file.closed else self.path.stat().st_size
        return out

    def flush(self) -> None:
        """Push what the writer has handed to the file to the OS (the open chunk stays in memory)."""
        if not self._closed:
            self._file.flush()

    def close(self, summary: dict | None = None, end_state: str | None = None) -> None:
        """Write til.summary and the MCAP summary section, close the file. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._w.add_metadata("til.summary", {
                "summary": json.dumps(_jsonable(summary or {}), allow_nan=False),
                "end_state": "" if end_state is None else str(end_state),
                "stats": json.dumps(dict(self._counts, samples=self._samples, messages=self._msgs)),
            })
            self._w.finish()
        finally:
            self._file.close()

    def _check_open(self):
        if self._closed:
            raise ValueError(f"archive {self.path} is closed")

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close(end_state=None if exc is None else f"error: {exc_type.__name__}")


# ---- reader ----------------------------------------------------------------------------------------------
def _open(path) -> tuple[io.BufferedReader, object | None]:
    """(file, summary or None). None: no usable summary (writer killed before close): stream the chunks."""
    f = open(path, "rb")
    try:
        reader = make_reader(f)
    except McapError as e:
        f.close()
        raise NotAnArchiveError(f"{path}: not an MCAP file ({e})") from e
    try:
        summary = reader.get_summary()
    except Exception:  # a truncated file ends in chunk bytes, not a footer: any parse error means "no summary"
        summary = None
    return f, (reader if summary is not None and summary.chunk_indexes else None)


def _stream_records(f) -> Iterator:
    f.seek(0)
    try:
        yield from StreamReader(f, emit_chunks=True).records
    except _TRUNCATED:  # the tail of an unclosed file: stop at the last complete record
        return


def read_metadata(path) -> dict[str, dict[str, str]]:
    """All metadata records by name ("til.run", "til.summary" once closed)."""
    f, reader = _open(path)
    with f:
        if reader is not None:
            recs = list(reader.iter_metadata())
        else:
            recs = [r for r in _stream_records(f) if isinstance(r, Metadata)]
    out = {r.name: dict(r.metadata) for r in recs}
    if out.get("til.run", {}).get("archive_format") not in READABLE_FORMATS:
        raise NotAnArchiveError(f"{path}: MCAP file without a {FORMAT} til.run metadata record")
    return out


def _messages(path, topics=None) -> Iterator:
    """(schema, channel, message) in file order (= time order for the trace topics), either file state.

    A closed file is read chunk by chunk with mcap's own record parsers: the SeekingReader's unordered
    mode queues every chunk's messages before yielding the first (memory grows with the file), and its
    time-ordered mode is bounded but three times slower (a Python heap). One chunk at a time is both
    bounded and the fastest (~2.5 us a message); chunks without a wanted channel are skipped."""
    f, reader = _open(path)
    with f:
        if reader is not None:
            s = reader.get_summary()
            ids = None if topics is None else {c.id for c in s.channels.values() if c.topic in topics}
            for ci in sorted(s.chunk_indexes, key=lambda c: c.chunk_start_offset):
                if ids is not None and ci.message_index_offsets and not ids & ci.message_index_offsets.keys():
                    continue
                f.seek(ci.chunk_start_offset + 1 + 8)  # past the opcode and the record length
                for rec in breakup_chunk(Chunk.read(ReadDataStream(f))):
                    if isinstance(rec, Message) and (ids is None or rec.channel_id in ids):
                        c = s.channels[rec.channel_id]
                        yield s.schemas.get(c.schema_id), c, rec
            return
        f.seek(0)
        try:
            yield from NonSeekingReader(f).iter_messages(topics=topics, log_time_order=False)
        except _TRUNCATED:  # the open chunk of an unclosed file
            return


def _topic_key(t: str) -> str:
    return t[len("/til/"):] if t.startswith("/til/") else t


def _channels(path) -> list[tuple[Channel, Schema | None]]:
    """(channel, schema) of every channel the file declares, either file state."""
    f, reader = _open(path)
    with f:
        if reader is not None:
            s = reader.get_summary()
            return [(c, s.schemas.get(c.schema_id)) for c in s.channels.values()]
        f.seek(0)  # unclosed file: schemas and channels lead its first chunk
        schemas, pairs = {}, []
        try:
            for r in StreamReader(f).records:
                if isinstance(r, Schema):
                    schemas[r.id] = r
                elif isinstance(r, Channel):
                    pairs.append((r, schemas.get(r.schema_id)))
                elif isinstance(r, Message):
                    break
        except _TRUNCATED:
            pass
        return pairs


def _sources(path) -> dict[str, tuple[str, str, int, list[str]]]:
    """{topic: (channel topic, kind, rate_hz, channel names)}: where each trace topic is whole, at its til.run rate
    (a topic with blocks: the blocks, not the plot channel beside them; an til-archive/1 file: blocks only)."""
    rates = json.loads(read_metadata(path)["til.run"]["rates_hz"])
    out = {}
    for c, schema in _channels(path):
        if c.message_encoding != "cdr" or c.topic == CAN_TOPIC or schema is None:
            continue
        kind, names = parse_schema(schema.name, schema.data)
        t = c.metadata.get("topic", _topic_key(c.topic))
        if t in rates and (t not in out or kind == BATCH):
            out[t] = (c.topic, kind, int(rates[t]), names)
    return out


def topic_layout(path) -> dict[str, tuple[int, list[str]]]:
    """{topic: (rate_hz, channel names)} of the trace topics as this file declares them."""
    return {t: (rate, names) for t, (_, _, rate, names) in _sources(path).items()}


def iter_topics(path, topics=None, window_s: float = 10.0) -> Iterator[dict[str, np.ndarray]]:
    """Trace topics in windows of `window_s` sim seconds: per window {topic: structured array} (time_s +
    the topic's channels), every sample of a window before every sample of the next. Bounded memory: the
    exports stream with it; read_topics concatenates it."""
    start_ns = int(read_metadata(path)["til.run"]["start_time_ns"])
    sources = _sources(path)
    if isinstance(topics, str):
        topics = [topics]
    if topics is not None:
        unknown = [t for t in topics if _topic_key(t) not in set(TOPIC_SIGNALS) | set(sources)]
        if unknown:
            raise ValueError(f"unknown topics {unknown} (topics: {', '.join(TOPICS)})")
    keys = list(sources) if topics is None else [k for k in map(_topic_key, topics) if k in sources]
    by_channel = {sources[t][0]: t for t in keys}
    win = max(1, int(window_s / TICK_S))
    pending = {t: ([], []) for t in keys}  # log times and payloads since the last window
    carry = {}  # decoded samples at or after the last window's end (a batch message runs past its log time)
    hi = None

    def cut(end):
        out = {}
        for t, (lts, payloads) in pending.items():
            parts = [carry.pop(t)] if t in carry else []
            if lts:
                parts.append(_decode(t, sources[t], lts, payloads, start_ns))
                lts.clear()
                payloads.clear()
            if not parts:
                continue
            ticks, a = (np.concatenate(x) for x in zip(*parts, strict=True)) if len(parts) > 1 else parts[0]
            k = len(ticks) if end is None else int(np.searchsorted(ticks, end))
            if k < len(ticks):
                carry[t] = (ticks[k:], a[k:])
            if k:
                out[t] = a[:k]
        return out

    for _, channel, msg in _messages(path, list(by_channel)):
        t = by_channel[channel.topic]   # (_messages reads only these topics)
        tick = (msg.log_time - start_ns) // TICK_NS
        if hi is None:
            hi = tick + win
        elif tick >= hi:  # file order is time order: every later sample is at or after tick
            out = cut(hi)
            if out:
                yield out
            hi = tick + win
        pending[t][0].append(msg.log_time)
        pending[t][1].append(msg.data)
    out = cut(None)
    if out:
        yield out


def _decode(topic, source, log_times, payloads, start_ns) -> tuple[np.ndarray, np.ndarray]:
    """(ticks, structured array time_s + channels) of one topic's messages."""
    _, kind, _, names = source
    firsts = np.array(log_times, dtype=np.int64) - start_ns
    if kind == SAMPLE:
        ticks, time_s, vals = decode_samples(payloads, len(names))
        ok = np.array_equal(firsts, ticks * TICK_NS)
    else:
        parts = [decode_batch(p, len(names)) for p in payloads]
        ticks = np.concatenate([t for t, _ in parts])
        vals = np.concatenate([v for _, v in parts])
        time_s = ticks * TICK_S  # exactly how the worker computes time_s from its integer tick
        ok = not np.any(firsts % TICK_NS) and np.array_equal(firsts // TICK_NS, [t[0] for t, _ in parts if len(t)])
    if not ok:
        raise NotAnArchiveError(f"/til/{topic}: a log_time is not its message's tick")
    out = np.empty(len(ticks), np.dtype([("time_s", np.float64), *[(n, np.float64) for n in names]]))
    out["time_s"] = time_s
    for j, n in enumerate(names):
        out[n] = vals[:, j]
    return ticks, out


def read_topics(path, topics=None) -> dict[str, np.ndarray]:
    """Whole trace topics: {topic: structured array (time_s, channels...)}; topics like "engine" or
    "/til/engine", None = all in the file."""
    parts: dict[str, list] = {}
    for window in iter_topics(path, topics, window_s=60.0):
        for t, a in window.items():
            parts.setdefault(t, []).append(a)
    out = {t: np.concatenate(p) for t, p in parts.items()}
    wanted = None if topics is None else {_topic_key(t) for t in ([topics] if isinstance(topics, str) else topics)}
    for t, (_, names) in topic_layout(path).items():  # a declared topic without samples: empty, not absent
        if t not in out and (wanted is None or t in wanted):
            out[t] = np.zeros(0, np.dtype([("time_s", np.float64), *[(n, np.float64) for n in names]]))
    return out


def read_events(path, with_times: bool = False) -> list:
    """Events as written; with_times: (log time in sim seconds, event) pairs (the MF4 export's time base)."""
    start_ns = int(read_metadata(path)["til.run"]["start_time_ns"])  # raises for a file that is not an archive
    msgs = [m for _, _, m in _messages(path, [EVENTS_TOPIC])]
    if with_times:
        return [((m.log_time - start_ns) * 1e-9, json.loads(m.data)) for m in msgs]
    return [json.loads(m.data) for m in msgs]


def read_can(path) -> np.ndarray:
    """CAN frames as can_bus.TRACE_DTYPE with time_s = sim time (tick * 250e-6), in file order."""
    read_metadata(path)
    payloads = [m.data for _, _, m in _messages(path, [CAN_TOPIC])]
    enc = np.frombuffer(b"".join(payloads), _CAN_CDR) if payloads else np.zeros(0, _CAN_CDR)
    out = np.zeros(len(enc), CAN_DTYPE)
    for f in ("tick", "frame_id", "direction", "dlc", "data"):
        out[f] = enc[f]
    out["time_s"] = out["tick"] * TICK_S
    return out
