"""The worker's ZeroMQ boundary (DESIGN 1): JSON commands on ROUTER/DEALER, trace blocks and events on
PUSH/PULL.

Commands: one request -> one reply.
    request  {"id": <any, echoed>, "cmd": "<name>", ...args}
    reply    {"id": ..., "ok": true, ...result}  or  {"id": ..., "ok": false, "error": "<message>"}
The commands and replies are the typed models of rt_worker/worker/contract.py: a request is validated by its
command's model before the worker's handler sees it, so a bad request changes nothing.

Trace: multipart [b"trace", header JSON, raw float64 rows] with header {"seq", "n_rows", "t0", "schema",
"n_channels", "run", "wall_time"}; CAN frames: [b"can", header JSON {"run", "n"}, raw can_bus.TRACE_DTYPE rows];
events: [b"event", JSON] (with "run" added). "run" is the backend's id for the run (Load's run_id), so a
receiver never files one run's data under another; wall_time (time.time() at publish) measures live latency.

Why PUSH and not PUB for the trace: the worker must never block on a send AND count what it drops, and the
receiver must see the gap. A PUB socket at its high-water mark drops silently (zmq_send still succeeds),
and with no subscriber it sends into nothing, so the worker could neither count nor report drops. A PUSH
send with NOBLOCK raises zmq.Again instead (queue full, or no receiver connected), so every dropped block is
counted, and since a block is either queued whole or not at all the receiver's seq gaps are exactly the
drops (plus whatever was queued to a receiver that went away). PUSH also has no slow-joiner loss. The price:
PUSH load-balances over its peers, so the trace has ONE consumer, the backend, which fans out to browsers,
MCAP and rerun itself. The events share the socket so they stay ordered with the blocks.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
import zmq
from pydantic import BaseModel, ValidationError

from rt_worker.signals import CH, N_CHANNELS, NAMES, TRACE_DTYPE
from rt_worker.worker import link_keys
from rt_worker.worker.contract import COMMANDS, Command
from rt_worker.worker.link_keys import LinkKeys

COMMAND_ADDRESS = "tcp://127.0.0.1:5555"
TRACE_ADDRESS = "tcp://127.0.0.1:5556"
# the largest command the worker takes (a load carrying a long cycle inline: 10 h at 10 Hz is ~7 MB of JSON);
# a bigger one is refused by the client with a clear error instead of zmq silently dropping the connection
MAX_MESSAGE_BYTES = 32 << 20

# plain ints: pyzmq's enum members cost ~0.7 us more per getsockopt (most of an idle poll) and ~4 us more per
# send_multipart, which ORs SNDMORE into the flags for every frame
_EVENTS, _POLLIN, _NOBLOCK = int(zmq.EVENTS), int(zmq.POLLIN), int(zmq.NOBLOCK)

# the receiver checks this before it views raw bytes with its own TRACE_DTYPE: a worker built from another
# signal table would otherwise be decoded into the wrong channels without any error
SCHEMA_ID = hashlib.sha256("\n".join(NAMES).encode()).hexdigest()[:16]


# ---------------------------------------------------------------------------------------------- commands


class CommandError(ValueError):
    """A request that cannot be handed to the worker; `id` is the request's id where it could be read."""

    def __init__(self, id: object, message: str):
        super().__init__(message)
        self.id = id
        self.message = message


def _describe(cmd: str, err: ValidationError) -> str:
    # one clause per argument; a union (scenario: str | dict) reports each member, joined with "or"
    by_field: dict[str, list[str]] = {}
    for e in err.errors():
        field = str(e["loc"][0]) if e["loc"] else "arguments"
        msg = "unknown argument" if e["type"] == "extra_forbidden" else e["msg"]
        if msg not in by_field.setdefault(field, []):
            by_field[field].append(msg)
    return f"{cmd}: " + "; ".join(f"{f}: {' or '.join(m)}" for f, m in by_field.items())


def parse_command(raw: bytes) -> tuple[object, Command]:
    """(id, validated command) or CommandError(id, message) naming the problem."""
    try:
        req = json.loads(raw)
    except ValueError as e:  # JSONDecodeError and UnicodeDecodeError both
        raise CommandError(None, f"invalid JSON: {e}") from None
    if not isinstance(req, dict):
        raise CommandError(None, f"a request must be a JSON object, got {type(req).__name__}")
    rid = req.pop("id", None)
    if "cmd" not in req:
        raise CommandError(rid, "missing 'cmd'")
    name = req.pop("cmd")
    model = COMMANDS.get(name) if isinstance(name, str) else None
    if model is None:
        raise CommandError(rid, f"unknown command {name!r} (known: {', '.join(COMMANDS)})")
    try:
        return rid, model.model_validate(req)
    except ValidationError as e:
        raise CommandError(rid, _describe(name, e)) from None


def _json_default(o: Any) -> Any:
    # handlers report numpy values (counters, trace samples); JSON has no numpy types
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON serializable")


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, default=_json_default).encode()


class CommandServer:
    """Worker side. ROUTER socket bound at `address` (default tcp://127.0.0.1:5555, loopback only).

    `address` may use a wildcard port ("tcp://127.0.0.1:*"); `.address` is then the endpoint actually bound.
    With `keys` it is a CURVE server: only the backend's key gets through (link_keys.Gate must be running).
    """

    def __init__(self, address: str = COMMAND_ADDRESS, context: zmq.Context | None = None,
                 keys: LinkKeys | None = None):
        self._sock = (context or zmq.Context.instance()).socket(zmq.ROUTER)
        self._sock.setsockopt(zmq.LINGER, 0)
        # a runaway peer is disconnected by zmq instead of making the loop parse an endless message
        self._sock.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE_BYTES)
        if keys is not None:
            link_keys.serve_with(self._sock, keys)
        self._sock.bind(address)
        self.address = self._sock.getsockopt_string(zmq.LAST_ENDPOINT)
        # the watchdog's grace period starts when the server does, not at the epoch
        self.last_message_monotonic = time.monotonic()

    def poll(self, handler: Callable[[Command], BaseModel | dict | None], max_requests: int | None = None) -> int:
        """Handle the waiting requests without blocking (at most max_requests: inside the tick loop a flood of
        requests must not stretch one tick; the rest wait for the next); returns how many. With nothing
        waiting it costs one getsockopt (about 1 us): cheaper than a NOBLOCK recv, whose zmq.Again exception
        costs ~3 us."""
        sock = self._sock
        n = 0
        while (max_requests is None or n < max_requests) and sock.getsockopt(_EVENTS) & _POLLIN:
            frames = sock.recv_multipart(_NOBLOCK)
            # any request, valid or not, proves the backend lives: with keys only the backend gets this far
            self.last_message_monotonic = time.monotonic()
            n += 1
            reply, bug = _handle(frames[-1], handler)
            # frames: [identity, payload] from a DEALER, [identity, b"", payload] from a REQ; echo the envelope.
            # ROUTER drops a reply to a peer that is gone or full rather than block, so NOBLOCK never raises here
            sock.send_multipart([*frames[:-1], reply], _NOBLOCK)
            if bug is not None:
                raise bug
        return n

    def close(self) -> None:
        self._sock.close(linger=0)


def _handle(raw: bytes, handler: Callable[[Command], BaseModel | dict | None]) -> tuple[bytes, Exception | None]:
    """The reply to one request, and the handler's exception when it was a bug rather than a refusal."""
    try:
        rid, command = parse_command(raw)
    except CommandError as e:
        return _dumps({"id": e.id, "ok": False, "error": e.message}), None
    try:
        result = handler(command) or {}
        if isinstance(result, BaseModel):  # the command's reply model (contract.py)
            result = result.model_dump(exclude_unset=True)
    except (ValueError, RuntimeError) as e:  # the handler's way of refusing ("no scenario loaded")
        return _dumps({"id": rid, "ok": False, "error": str(e) or type(e).__name__}), None
    except Exception as e:
        # a bug in the handler: the client still gets an answer instead of a timeout, and the worker's loop
        # gets the exception (re-raised after the reply is sent) and decides; it should stop safely
        return _dumps({"id": rid, "ok": False, "error": f"internal error: {type(e).__name__}: {e}"}), e
    try:
        return _dumps({**result, "id": rid, "ok": True}), None  # the handler cannot overwrite id or ok
    except (TypeError, ValueError) as e:
        return _dumps({"id": rid, "ok": False, "error": f"reply not JSON-serializable: {e}"}), None


# ------------------------------------------------------------------------------------------ trace, events


MAX_PENDING_EVENTS = 4096   # events waiting for room in a slow receiver's queue (TracePublisher)


class TracePublisher:
    """Worker side. PUSH socket (see the module docstring for why not PUB) bound at `address`
    (default tcp://127.0.0.1:5556, loopback only). Never blocks: a block that cannot be queued at once is dropped
    and counted, and the block seq still advances so the receiver sees the gap. An event is never dropped for a
    full queue (an e-stop's operator event, a state change: each matters, and they are few): it waits in order,
    up to MAX_PENDING_EVENTS of them, and goes out before the next message that finds room.

    `hwm` bounds the blocks queued in zmq for a slow receiver (the kernel's socket buffers add some more).
    """

    def __init__(self, address: str = TRACE_ADDRESS, context: zmq.Context | None = None, hwm: int = 64,
                 keys: LinkKeys | None = None):
        self._sock = (context or zmq.Context.instance()).socket(zmq.PUSH)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.setsockopt(zmq.SNDHWM, hwm)
        if keys is not None:  # a PULL peer without the backend's key never gets a block (PUSH would share them)
            link_keys.serve_with(self._sock, keys)
        self._sock.bind(address)
        self.address = self._sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self._seq = 0
        self.run_id: str | None = None  # stamped on every block and event (the backend's run id)
        self._blocks_sent = self._blocks_dropped = self._events_sent = self._events_dropped = 0
        self._pending_events: deque[list] = deque()

    @property
    def next_seq(self) -> int:
        return self._seq

    def publish_block(self, rows: np.ndarray, wait_s: float = 0.0) -> bool:
        """Send rows, a float64 (n, N_CHANNELS) view of the trace ring; False when dropped.

        wait_s > 0 (the batch clock, which has no deadline to keep): wait up to that long for room in the queue,
        so an unpaced run goes at the speed of its receiver instead of dropping blocks."""
        if rows.ndim != 2 or rows.shape[1] != N_CHANNELS or rows.dtype != np.float64:
            raise ValueError(f"a trace block is float64 (n, {N_CHANNELS}), got {rows.dtype} {rows.shape}")
        n = rows.shape[0]
        header = {
            "seq": self._seq,
            "n_rows": n,
            "t0": float(rows[0, CH.time_s]) if n else None,
            "schema": SCHEMA_ID,
            "n_channels": N_CHANNELS,
            "run": self.run_id,
            "wall_time": time.time(),
        }
        self._seq += 1  # sent or dropped: the gap is what tells the receiver (and the archive) about a drop
        # copy=True (the default) copies the rows into the message now: the ring is overwritten by later ticks
        # while zmq's I/O thread may still be sending. Plain json.dumps (no default=) reuses the cached encoder.
        if wait_s > 0.0:
            self._sock.poll(int(wait_s * 1000), zmq.POLLOUT)
        self._flush_events()
        if self._send([b"trace", json.dumps(header).encode(), np.ascontiguousarray(rows)]):
            self._blocks_sent += 1
            return True
        self._blocks_dropped += 1
        return False

    def publish_can(self, frames: np.ndarray) -> bool:
        """Send CAN frames (can_bus.TRACE_DTYPE rows); False when dropped (counted with the events)."""
        if not len(frames):
            return True
        if self._send([b"can", json.dumps({"run": self.run_id, "n": len(frames)}).encode(),
                       np.ascontiguousarray(frames)]):
            self._events_sent += 1
            return True
        self._events_dropped += 1
        return False

    def publish_event(self, event: dict) -> bool:
        """Send a state change, alarm or shift event (now, or once the queue has room: class doc); False only
        when MAX_PENDING_EVENTS are already waiting and it is dropped."""
        if self.run_id is not None and "run" not in event:
            event = {**event, "run": self.run_id}
        if len(self._pending_events) >= MAX_PENDING_EVENTS:
            self._events_dropped += 1
            return False
        self._pending_events.append([b"event", _dumps(event)])
        self._flush_events()
        return True

    def _flush_events(self) -> None:
        while self._pending_events and self._send(self._pending_events[0]):
            self._pending_events.popleft()
            self._events_sent += 1

    def _send(self, frames: list) -> bool:
        try:
            # a PUSH message is queued whole or not at all: zmq.Again comes on the first frame
            self._sock.send_multipart(frames, _NOBLOCK)
            return True
        except zmq.Again:  # receiver's queue full, or no receiver connected
            return False

    @property
    def stats(self) -> dict[str, int]:
        return {
            "blocks_sent": self._blocks_sent,
            "blocks_dropped": self._blocks_dropped,
            "events_sent": self._events_sent,
            "events_dropped": self._events_dropped,
            "events_pending": len(self._pending_events),
            "seq": self._seq,
        }

    def close(self, wait_s: float = 1.0) -> None:
        """Give waiting events up to wait_s to leave, then close without lingering (queued blocks for a dead
        backend must not hold up the worker's exit)."""
        end = time.monotonic() + wait_s
        while self._pending_events and time.monotonic() < end:
            self._sock.poll(50, zmq.POLLOUT)
            self._flush_events()
        self._sock.close(linger=0)  # queued blocks for a dead backend must not hold up the worker's exit


class MemoryPublisher:
    """TracePublisher's interface, keeping everything in memory: what a run would send, for tests, benchmarks and
    in-process references (WorkerRun(..., publisher=MemoryPublisher()))."""

    def __init__(self):
        self.blocks: list[np.ndarray] = []
        self.can: list[np.ndarray] = []
        self.events: list[dict] = []
        self.next_seq = 0

    def publish_block(self, rows: np.ndarray, wait_s: float = 0.0) -> bool:
        self.blocks.append(np.array(rows))
        self.next_seq += 1
        return True

    def publish_can(self, frames: np.ndarray) -> bool:
        if len(frames):
            self.can.append(np.array(frames))
        return True

    def publish_event(self, event: dict) -> bool:
        self.events.append(event)
        return True

    @property
    def rows(self) -> np.ndarray:
        return np.concatenate(self.blocks) if self.blocks else np.zeros((0, N_CHANNELS))

    @property
    def stats(self) -> dict[str, int]:
        return {"blocks_sent": len(self.blocks), "blocks_dropped": 0, "events_sent": len(self.events),
                "events_dropped": 0, "seq": self.next_seq}


# ------------------------------------------------------------------------------------------------ client


class WorkerClient:
    """Backend/test side: a DEALER for commands and, with `trace_address`, a PULL for the trace.
    The trace has one consumer (PUSH load-balances): connect one client per worker. With `keys`, a CURVE
    client holding the backend's key (a worker serving with keys answers nobody else)."""

    def __init__(
        self,
        command_address: str | None = COMMAND_ADDRESS,
        trace_address: str | None = None,
        timeout_s: float = 2.0,
        context: zmq.Context | None = None,
        keys: LinkKeys | None = None,
    ):
        ctx = context or zmq.Context.instance()
        self.timeout_s = timeout_s
        self._ids = itertools.count(1)
        self._cmd = _connected(ctx, zmq.DEALER, command_address, keys)  # None: a trace-only client
        self._trace = _connected(ctx, zmq.PULL, trace_address, keys)

    def send(self, command: Command) -> dict:
        """Send one typed command (contract.py) and return its raw reply (contract.parse_reply types it)."""
        return self._request(command.wire())

    def call(self, cmd: str, **args) -> dict:
        """Send one command by name, unchecked here (the worker validates it: tests send bad ones), and return its
        reply (ok false is returned, not raised); TimeoutError without one, MessageTooLarge (nothing sent) for a
        command over the worker's MAX_MESSAGE_BYTES."""
        return self._request({**args, "cmd": cmd})

    def _request(self, request: dict) -> dict:
        rid = next(self._ids)
        raw = _dumps({**request, "id": rid})
        cmd = request["cmd"]
        if len(raw) > MAX_MESSAGE_BYTES:
            raise MessageTooLarge(f"'{cmd}' is {len(raw) / 1e6:.1f} MB, over the worker's limit of "
                                  f"{MAX_MESSAGE_BYTES / 1e6:.1f} MB")
        self._command_socket().send(raw)
        return self._reply(lambda r: r.get("id") == rid)

    def send_raw(self, raw: bytes) -> dict:
        """Send raw bytes as a request and return the next reply, whatever its id (the id of a request that is
        not valid JSON cannot be echoed). For tests and debugging."""
        self._command_socket().send(raw)
        return self._reply(lambda r: True)

    def _command_socket(self) -> zmq.Socket:
        if self._cmd is None:
            raise RuntimeError("WorkerClient was made without a command_address")
        return self._cmd

    def _reply(self, wanted: Callable[[dict], bool]) -> dict:
        deadline = time.monotonic() + self.timeout_s
        while (left := deadline - time.monotonic()) > 0:
            if self._cmd.poll(max(1, int(left * 1000))):
                reply = json.loads(self._cmd.recv())
                if wanted(reply):
                    return reply
                # else a late reply to a call that already timed out: skip it
        raise TimeoutError(f"no reply from the worker within {self.timeout_s} s")

    def recv(self, timeout_s: float) -> tuple[str, dict, np.ndarray | None] | None:
        """("trace", header, read-only structured TRACE_DTYPE array), ("can", header, can_bus.TRACE_DTYPE rows)
        or ("event", event, None); None on timeout."""
        if self._trace is None:
            raise RuntimeError("WorkerClient was made without a trace_address")
        if not self._trace.poll(max(0, int(timeout_s * 1000))):
            return None
        topic, *rest = self._trace.recv_multipart()
        if topic == b"event":
            return "event", json.loads(rest[0]), None
        if topic == b"can":
            from rt_worker.worker.can_bus import TRACE_DTYPE as CAN_DTYPE

            return "can", json.loads(rest[0]), np.frombuffer(rest[1], dtype=CAN_DTYPE)
        if topic != b"trace":
            raise ValueError(f"unknown trace topic {topic!r}")
        header, raw = json.loads(rest[0]), rest[1]
        if header["schema"] != SCHEMA_ID:
            raise ValueError(
                f"trace schema {header['schema']} differs from ours ({SCHEMA_ID}): worker and backend "
                "were built from different signal tables"
            )
        if len(raw) != header["n_rows"] * TRACE_DTYPE.itemsize:
            raise ValueError(f"trace block {header['seq']}: {len(raw)} bytes for {header['n_rows']} rows")
        return "trace", header, np.frombuffer(raw, dtype=TRACE_DTYPE)

    def close(self) -> None:
        for sock in (self._cmd, self._trace):
            if sock is not None:
                sock.close(linger=0)


class MessageTooLarge(ValueError):
    """A command bigger than the worker takes; it was not sent."""


def _connected(ctx: zmq.Context, kind: int, address: str | None, keys: LinkKeys | None) -> zmq.Socket | None:
    if address is None:
        return None
    sock = ctx.socket(kind)
    sock.setsockopt(zmq.LINGER, 0)  # unsent requests to a dead worker must not hold up the backend's exit
    if keys is not None:
        link_keys.connect_with(sock, keys)
    sock.connect(address)
    return sock
