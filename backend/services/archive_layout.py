"""CDR encodings of the run archive's trace messages (backend/services/archive.py explains the layout).

Two message kinds, told apart by their ros2msg schema (so a reader takes any archive as its own file says):
* sample: one sample a message, `int64 tick`, `float64 time_s`, then one `float64 <channel>` per channel. Every
  field is 8 bytes and 8-aligned after the 4-byte CDR header, so a message is a fixed-size record: the writer
  encodes a topic's samples of a block as one numpy structured array and slices its bytes per message, the
  reader joins the payloads and views them as that array again.
* batch: one message per worker block, `int64 first_tick`, `int32 decimation`, then one `float64[] <channel>`
  per channel (the block's samples in columns): sample i is at tick first_tick + i * decimation.
"""

from __future__ import annotations

import struct

import numpy as np

CDR_HEADER = b"\x00\x01\x00\x00"  # CDR_LE encapsulation, options 0
SAMPLE, BATCH = "sample", "batch"


class NotAnArchiveError(ValueError):
    """The file is not an MCAP file, or an MCAP file without the til.run metadata record, or its trace schemas
    and messages are not these layouts."""


def schema_name(topic: str, kind: str = SAMPLE) -> str:
    name = "".join(p.capitalize() for p in topic.split("_"))
    return f"til_msgs/msg/{name}" if kind == SAMPLE else f"til_msgs/msg/{name}Block"


def ros2msg_schema(topic: str, kind: str, signals) -> str:
    """The schema text; `signals`: the topic's rt_worker.signals entries (name, unit, description)."""
    if kind == SAMPLE:
        lines = [f"# TiL trace topic '{topic}' (rt_worker/signals.py): one message per sample at the topic's rate",
                 "# (channel metadata rate_hz); log_time = publish_time = start_time_ns + tick * 250 us.",
                 "int64 tick  # 250 us simulation tick of the sample",
                 "float64 time_s  # [s] simulation time = tick * 250e-6"]
        lines += [f"float64 {s.name}  # [{s.unit}] {s.description}" for s in signals]
    else:
        lines = [f"# TiL trace topic '{topic}' (rt_worker/signals.py): one message per worker block (25 ms), the",
                 "# block's samples at this topic's rate in columns. Sample i is at tick first_tick + i * decimation;",
                 "# sim time = tick * 250 us; log_time = start_time_ns + first_tick * 250 us.",
                 "int64 first_tick  # 250 us tick of sample 0",
                 "int32 decimation  # ticks between samples (4000 / rate_hz)"]
        lines += [f"float64[] {s.name}  # [{s.unit}] {s.description}" for s in signals]
    return "\n".join(lines) + "\n"


def parse_schema(name: str, text: bytes) -> tuple[str, list[str]]:
    """(kind, channel names) of a til trace schema, from the file itself (an older archive keeps its layout)."""
    fields = []
    for line in text.decode().splitlines():
        parts = line.split("#", 1)[0].split()
        if parts:
            if len(parts) != 2:
                raise NotAnArchiveError(f"schema {name}: unexpected line {line!r}")
            fields.append(tuple(parts))
    head = [f[1] for f in fields[:2]]
    if head == ["tick", "time_s"] and fields[0][0] == "int64" and all(t == "float64" for t, _ in fields[1:]):
        return SAMPLE, [n for _, n in fields[2:]]
    if head == ["first_tick", "decimation"] and all(t == "float64[]" for t, _ in fields[2:]):
        return BATCH, [n for _, n in fields[2:]]
    raise NotAnArchiveError(f"schema {name}: not a til trace schema")


def sample_dtype(n_fields: int) -> np.dtype:
    """One sample message as a record: header, tick, time_s, the channels (packed, all 8-aligned after byte 4)."""
    return np.dtype({"names": ["hdr", "tick", "time_s", "v"], "formats": ["V4", "<i8", "<f8", ("<f8", (n_fields,))],
                     "offsets": [0, 4, 12, 20], "itemsize": 20 + 8 * n_fields})


def encode_samples(ticks: np.ndarray, values: np.ndarray, tick_s: float) -> np.ndarray:
    """Sample messages of ticks (n,) and values (n, n fields) float64, one record each (tobytes() and slice)."""
    enc = np.empty(len(ticks), sample_dtype(values.shape[1]))
    enc["hdr"] = CDR_HEADER
    enc["tick"] = ticks
    enc["time_s"] = ticks * tick_s
    enc["v"] = values
    return enc


def decode_samples(payloads: list[bytes], n_fields: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ticks (n,), time_s (n,), values (n, n fields)) of sample messages."""
    dt = sample_dtype(n_fields)
    raw = b"".join(payloads)
    if len(raw) != dt.itemsize * len(payloads) or any(p[:2] != CDR_HEADER[:2] for p in payloads[:1]):
        raise NotAnArchiveError(f"sample message: not {dt.itemsize}-byte little-endian CDR payloads")
    enc = np.frombuffer(raw, dt)
    return enc["tick"], enc["time_s"], enc["v"]


def _batch_fields(n_fields: int, n: int) -> tuple[list[tuple[int, int]], int]:
    """CDR offsets (after the 4-byte header) of each float64[] field's length word and data for n samples:
    int64 at 0, int32 at 8, then per field a uint32 length (4-aligned) and the data (8-aligned)."""
    off, fields = 12, []
    for _ in range(n_fields):
        data = (off + 4 + 7) // 8 * 8
        fields.append((off, data))
        off = data + 8 * n
    return fields, off


def encode_batch(first_tick: int, decimation: int, values: np.ndarray) -> bytes:
    """One batch message: values (n samples, n fields) float64, column by column."""
    n, k = values.shape
    fields, size = _batch_fields(k, n)
    buf = np.zeros(4 + size, np.uint8)
    buf[:4] = np.frombuffer(CDR_HEADER, np.uint8)
    buf[4:12] = np.frombuffer(np.int64(first_tick).tobytes(), np.uint8)
    buf[12:16] = np.frombuffer(np.int32(decimation).tobytes(), np.uint8)
    cols = np.ascontiguousarray(values.T, dtype="<f8").view(np.uint8).reshape(k, 8 * n)
    length = np.frombuffer(np.uint32(n).tobytes(), np.uint8)
    for j, (lo, data) in enumerate(fields):
        buf[4 + lo:8 + lo] = length
        buf[4 + data:4 + data + 8 * n] = cols[j]
    return buf.tobytes()


def decode_batch(payload: bytes, n_fields: int) -> tuple[np.ndarray, np.ndarray]:
    """(ticks (n,), values (n, n_fields)) of one batch message."""
    if len(payload) < 16 or payload[:2] != CDR_HEADER[:2]:
        raise NotAnArchiveError("trace message: not a little-endian CDR payload")
    first, dec = struct.unpack_from("<qi", payload, 4)
    (n,) = struct.unpack_from("<I", payload, 16) if n_fields else (0,)
    fields, size = _batch_fields(n_fields, n)
    if len(payload) != 4 + size:
        raise NotAnArchiveError(f"trace message: {len(payload)} bytes, {4 + size} expected for {n} samples")
    vals = np.empty((n, n_fields))
    for j, (lo, data) in enumerate(fields):
        if struct.unpack_from("<I", payload, 4 + lo)[0] != n:
            raise NotAnArchiveError("trace message: fields of different lengths")
        vals[:, j] = np.frombuffer(payload, "<f8", n, 4 + data)
    return first + dec * np.arange(n, dtype=np.int64), vals
