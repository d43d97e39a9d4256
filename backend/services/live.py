"""Live traces to browsers (DESIGN 7): min/max-decimated binary frames and JSON messages over a WebSocket.

The worker's trace reaches the backend in one receiver thread as blocks of 4 kHz rows (`rt_worker.signals`
column order). `LiveHub.publish_block` decimates each block for every subscription there, in numpy, and hands
the result to the asyncio loop; everything per client (frame rate, queues, sending) happens on the loop. A
slow or stalled client loses its own oldest frames and never slows the receiver thread or another client.

Wire protocol (one WebSocket per client, after the caller has authenticated and accepted it)
==========================================================================================

Client -> server: JSON text messages, one object each.

    {"type": "subscribe", "channels": ["engine_speed_rpm", ...], "points_per_s": 200, "max_frame_hz": 30}

    channels      required, a non-empty list of distinct signal names (rt_worker/signals.py), in the order the
                  frames will carry them
    points_per_s  optional, default 200, a number in 1..4000: buckets per second of SIMULATION time
    max_frame_hz  optional, default 30, a number in 0.1..240: at most this many binary frames per second of
                  WALL time
    No other keys. May be sent again at any time to change the subscription: it replaces the previous one.

Server -> client, text (JSON objects, always with a "type"):

    {"type": "subscribed", "subscription": 3, "channels": [{"name", "unit", "topic"}, ...],
     "bucket_ticks": 20, "points_per_s": 200.0, "max_frame_hz": 30.0}
        The reply to a good subscribe. bucket_ticks = round(4000 / points_per_s) ticks of 250 us per bucket;
        points_per_s is the effective rate 4000 / bucket_ticks. Every binary frame after this reply belongs to
        this subscription (its header repeats the subscription id); frame seq and drop counters restart at 0.
    {"type": "error", "error": "channels: unknown channel(s): 'foo'", "reply_to": "subscribe"}
        The reply to a bad message (not JSON, a binary message, not an object, unknown type, bad or unknown
        field; the text starts with the field's name, or "message:" / "type:"). The connection stays open
        and the previous subscription, if any, stays in force. reply_to is the request's "type" when it was
        a string, else null; a message of type "error" WITHOUT a reply_to key is a broadcast (below), e.g.
        the worker's error event, which the run service forwards as it is.
    Broadcasts: whatever the backend passes to `LiveHub.publish_message` (run state changes, alarms with their
    level, timing figures...), unchanged except that NaN/inf become null. Only sent to clients with a
    subscription. Each client has its own queue of these, separate from the frames, and they are sent before
    any queued frame. Types "run" (the run service's run state: {"type": "run", "id", "state", "reason"})
    and "timing" are coalesced per type: a newer one replaces an older one
    still queued for that client (so a slow client ends with the current state, not a backlog; a client that
    keeps up sees every one), and the latest of each is sent to a client right after it subscribes. Other
    types (alarms, errors, operator events) are never coalesced; when a client's queue (64) is full the
    oldest of those is dropped and counted in `LiveHub.stats`.

Server -> client, binary frames (little-endian; offsets in bytes; all arrays are aligned for typed-array
views on the frame's ArrayBuffer: new Float64Array(buf, 40, n) and new Float32Array(buf, 40 + 8n, 2 n C)):

    off  type     field
    0    4 bytes  magic b"TILF"
    4    u16      version (1)
    6    u16      C: number of channels (the subscription's, in its order)
    8    u32      n: number of buckets in this frame (>= 1)
    12   u32      seq: frame number within the subscription, 0, 1, 2... (a gap = frames dropped in between)
    16   u32      frames dropped so far for this subscription (queue full: the oldest frame went)
    20   u32      buckets dropped so far for this subscription (more than the per-frame maximum were waiting)
    24   f64      wall time (Unix s, time.time()) at which the worker published the newest block included:
                  latency = Date.now() / 1000 - this
    32   u32      subscription id (as in "subscribed")
    36   u32      bucket_ticks
    40   f64[n]   t: start of each bucket, simulation time in s (= k * bucket_ticks / 4000 for an integer k);
                  it increases within a run and goes back to 0 when the next run starts
    40+8n         for each channel c in order: f32 min[n], then f32 max[n]
                  (so channel c's min starts at 40 + 8n + 8nc, its max at 40 + 8n + 8nc + 4n)
    total 40 + 8n + 8nC bytes

Decimation: buckets are aligned to multiples of bucket_ticks in simulation time, so the output is the same
however the trace was cut into blocks. The worker stamps each row with the time at the END of its tick
(the first row of a run is 0.00025 s), so bucket k holds the rows with
k*bucket_ticks < round(time_s * 4000) <= (k+1)*bucket_ticks, and t[k] = k*bucket_ticks / 4000 is the start of
the time the bucket covers; this way a 100-row block completes its own buckets instead of leaving the last
one open until the next block. Per channel and bucket: the min and the max, ignoring NaN (a bucket of NaN
only gives NaN); a torque pulse shorter than a bucket keeps its peaks, where plain subsampling would alias
it away. A bucket also ends where time does not increase (a new run starting at 0). A bucket is sent once
it is complete (its last tick has arrived or a later bucket has started; `LiveHub.flush` ends the open one
at the end of a run), so a frame lags the trace by at most one bucket plus 1 / max_frame_hz. The first
bucket after a subscription can hold fewer ticks (for channels no other client with the same bucket size was
watching already). A frame
holds every bucket completed since the previous frame: in batch clock (~50x real time) frames get bigger,
not more frequent, up to `max_frame_buckets` (4096) buckets; beyond that the oldest are dropped and counted.

A stalled client: its frames wait in a queue of max_queue (4) frames; a new frame past that drops the
oldest, counted in the header. The frame gap the client sees in seq is exactly those drops.

Close codes (the server closes the WebSocket with these; 4000-4999 are the application's own):

    4401  no valid token when connecting (backend/api/routes/live.py), or the session's token was revoked
          (DELETE /api/tokens/{id}: the session is closed at once, reason "token revoked")
    1008  policy violation: the client sent requests and did not read the replies (more than MAX_REPLIES = 64
          waiting); its replies are bounded, so one such client cannot grow the server's memory
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import math
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, Literal

import numpy as np
from pydantic import Field
from pydantic.json_schema import models_json_schema

from backend.schemas import LIVE_MESSAGES, Strict
from rt_worker.signals import N_CHANNELS, NAMES, SIGNALS
from rt_worker.worker.contract import TICK_HZ

_TIME_COL = NAMES.index("time_s")
_COL = {n: i for i, n in enumerate(NAMES)}
_SIG = {s.name: s for s in SIGNALS}

FRAME_MAGIC = b"TILF"
FRAME_VERSION = 1
FRAME_HEADER = struct.Struct("<4sHHIIIIdII")  # 40 bytes, see the docstring
assert FRAME_HEADER.size == 40

POINTS_PER_S_RANGE = (1.0, float(TICK_HZ))
MAX_FRAME_HZ_RANGE = (0.1, 240.0)
MAX_MESSAGES = 64
MAX_REPLIES = 64  # replies (subscribed, error) waiting for one client; past that it is closed (1008)
CLOSE_UNAUTHORIZED = 4401
CLOSE_NOT_READING = 1008
COALESCED_TYPES = frozenset({"run", "timing"})
_U32 = 0xFFFFFFFF


class LiveSubscribe(Strict):
    """Client -> server: (re)subscribe; replaces the previous subscription."""
    type: Literal["subscribe"]
    channels: list[str] = Field(min_length=1, description="distinct signal names (GET /api/signals), in the order "
                                                          "the binary frames carry them")
    points_per_s: float = Field(200.0, ge=POINTS_PER_S_RANGE[0], le=POINTS_PER_S_RANGE[1],
                                description="buckets per second of simulated time [1/s]")
    max_frame_hz: float = Field(30.0, ge=MAX_FRAME_HZ_RANGE[0], le=MAX_FRAME_HZ_RANGE[1],
                                description="binary frames per second of wall time at most [Hz]")


def describe() -> dict:
    """The WebSocket for the OpenAPI document (its `x-websocket`): URL, auth, close codes, frame layout and the
    JSON Schema of every text message, from the models the protocol uses (backend/schemas.py)."""
    ref = "#/x-websocket/$defs/{model}"
    models = [(LiveSubscribe, "validation"), *((m, "serialization") for m in LIVE_MESSAGES.values())]
    keys, defs = models_json_schema(models, ref_template=ref)
    return {
        "url": "/api/live",
        "auth": "?token=<token> (browsers cannot set headers on a WebSocket) or Authorization: Bearer <token>; "
                "any role",
        "close_codes": {str(CLOSE_UNAUTHORIZED): "no valid token, or the session's token was revoked",
                        str(CLOSE_NOT_READING): f"the client did not read its replies (more than {MAX_REPLIES})"},
        "client_messages": {"subscribe": keys[(LiveSubscribe, "validation")]},
        "server_messages": {t: keys[(m, "serialization")] for t, m in LIVE_MESSAGES.items()},
        "coalesced": sorted(COALESCED_TYPES),
        "binary_frames": {"header": f"little-endian struct {FRAME_HEADER.format!r} ({FRAME_HEADER.size} bytes): "
                                    "magic, version, channels C, buckets n, seq, frames dropped, buckets dropped, "
                                    "wall time [Unix s], subscription, bucket_ticks",
                          "magic": FRAME_MAGIC.decode(), "version": FRAME_VERSION,
                          "body": "f64 t[n] (bucket start, simulated time [s]), then per channel f32 min[n], "
                                  "f32 max[n]; values in the channel's unit"},
        "$defs": defs["$defs"],
    }


# -------------------------------------------------------------------------------------------- decimation


class Decimator:
    """Min/max per aligned bucket of `bucket_ticks` ticks, over the given columns of the blocks pushed.

    Only the open (possibly incomplete) last bucket is carried between blocks, as its running min and max,
    so the state is one row whatever the bucket size. np.fmin/fmax skip NaN unless both are NaN, which is
    exactly "NaN-aware, NaN-only gives NaN", and min/max are associative, so merging the carried bucket with
    the next block gives the same values as one big block.
    """

    def __init__(self, bucket_ticks: int):
        self.bucket_ticks = int(bucket_ticks)
        # bucket, last tick, min and max over ALL columns (NaN where not reduced): the column set may change
        # between blocks (a client joins), and the carried values of the columns kept stay valid
        self._open: tuple[int, int, np.ndarray, np.ndarray] | None = None

    def push(self, rows: np.ndarray, columns: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Completed buckets as (t_start[n], min[n, len(columns)], max[n, len(columns)]) (all columns when
        None), or None when no bucket completed."""
        t = rows[:, _TIME_COL]
        finite = np.isfinite(t)
        if not finite.all():  # a row without a time has no bucket; the worker never sends one
            rows, t = rows[finite], t[finite]
        if len(t) == 0:
            return None
        if columns is None:
            columns = np.arange(rows.shape[1])
        bt = self.bucket_ticks
        ticks = np.rint(t * TICK_HZ).astype(np.int64)  # rint: time_s is n * 250e-6 up to rounding
        b = (ticks - 1) // bt  # row n ends tick n: bucket k is (k*bt, (k+1)*bt], see the module docstring
        brk = np.empty(len(b), dtype=bool)
        brk[0] = True
        np.not_equal(b[1:], b[:-1], out=brk[1:])
        brk[1:] |= ticks[1:] <= ticks[:-1]  # time went back (new run) or repeated: a new bucket
        starts = np.flatnonzero(brk)
        # only the columns someone subscribed to: fmin.reduceat over all 50 columns costs ~10x more than over 8
        data = rows[:, columns]
        mn = np.fmin.reduceat(data, starts, axis=0)
        mx = np.fmax.reduceat(data, starts, axis=0)
        kb = b[starts]
        lead = None
        if self._open is not None:
            ob, olast, omin, omax = self._open
            if kb[0] == ob and ticks[0] > olast:  # the same rule as brk across the block boundary
                np.fmin(mn[0], omin[columns], out=mn[0])
                np.fmax(mx[0], omax[columns], out=mx[0])
            else:
                lead = (ob, omin[columns], omax[columns])
            self._open = None
        if ticks[-1] % bt != 0:  # the last bucket may go on in the next block: keep it open
            omin = np.full(rows.shape[1], np.nan)
            omax = omin.copy()
            omin[columns], omax[columns] = mn[-1], mx[-1]
            self._open = (int(kb[-1]), int(ticks[-1]), omin, omax)
            mn, mx, kb = mn[:-1], mx[:-1], kb[:-1]
        if lead is not None:
            kb = np.concatenate(([lead[0]], kb))
            mn = np.concatenate((lead[1][None], mn))
            mx = np.concatenate((lead[2][None], mx))
        if len(kb) == 0:
            return None
        return (kb * bt) / TICK_HZ, mn, mx  # k * bt / 4000: correctly rounded, unlike k * bt * 250e-6

    def flush(self, columns: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """End the open bucket (end of a run): it is returned as complete."""
        if self._open is None:
            return None
        ob, _, omin, omax = self._open
        self._open = None
        if columns is None:
            columns = np.arange(len(omin))
        return np.array([ob * self.bucket_ticks / TICK_HZ]), omin[columns][None], omax[columns][None]


# ------------------------------------------------------------------------------------------------ frames


def encode_frame(sub_id: int, bucket_ticks: int, seq: int, frames_dropped: int, buckets_dropped: int,
                 wall_time: float, t: np.ndarray, mn: np.ndarray, mx: np.ndarray) -> bytes:
    """One binary frame; mn, mx are (n_buckets, n_channels)."""
    n, c = mn.shape
    head = FRAME_HEADER.pack(FRAME_MAGIC, FRAME_VERSION, c, n, seq & _U32, min(frames_dropped, _U32),
                             min(buckets_dropped, _U32), wall_time, sub_id & _U32, bucket_ticks)
    body = np.empty((c, 2, n), dtype="<f4")  # channel-major: min[n] then max[n] per channel
    body[:, 0, :] = mn.T
    body[:, 1, :] = mx.T
    return b"".join((head, np.ascontiguousarray(t, dtype="<f8").tobytes(), body.tobytes()))


def _finite_json(x: Any) -> Any:
    # JSON.parse in the browser rejects NaN/Infinity, which json.dumps writes by default
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite_json(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite_json(v) for v in x]
    return x


# ---------------------------------------------------------------------------------------- subscription


class Subscription:
    """One client's subscription. Its queues are touched on the loop only; the receiver thread only reaches
    it through `LiveHub.publish_block`, which hands over arrays by `call_soon_threadsafe`."""

    def __init__(self, hub: LiveHub, sub_id: int, channels: tuple[str, ...], bucket_ticks: int,
                 max_frame_hz: float, max_queue: int, max_frame_buckets: int):
        self.hub, self.id, self.channels, self.bucket_ticks = hub, sub_id, channels, bucket_ticks
        self.points_per_s = TICK_HZ / bucket_ticks
        self.max_frame_hz = max_frame_hz
        self.columns = np.array([_COL[c] for c in channels], dtype=np.intp)
        self.frames: deque[bytes] = deque()
        self.messages: deque[tuple[str, str | None]] = deque()  # (json text, coalescing type or None)
        self.wake = asyncio.Event()  # set on every enqueue; a session may replace it with its own
        self.closed = False
        self.seq = self.frames_dropped = self.buckets_dropped = self.frames_sent = 0
        self.messages_sent = self.messages_dropped = self.buckets_in = 0
        self._max_queue, self._max_buckets = max_queue, max_frame_buckets
        self._interval = 1.0 / max_frame_hz
        self._pending: deque[tuple[np.ndarray, np.ndarray, np.ndarray]] = deque()
        self._n_pending = 0
        self._pending_wall = 0.0
        self._last_frame = -math.inf
        self._timer: asyncio.TimerHandle | None = None

    # ---- loop side: buckets -> frames at <= max_frame_hz -> bounded queue

    def _on_buckets(self, t: np.ndarray, mn: np.ndarray, mx: np.ndarray, wall_time: float) -> None:
        if self.closed:  # handed over just before unsubscribe
            return
        self.buckets_in += len(t)
        self._pending.append((t, mn, mx))
        self._n_pending += len(t)
        self._pending_wall = wall_time
        while self._n_pending > self._max_buckets:  # drop the oldest buckets beyond one frame's worth
            extra = self._n_pending - self._max_buckets
            pt, pmn, pmx = self._pending[0]
            if len(pt) <= extra:
                self._pending.popleft()
                k = len(pt)
            else:
                self._pending[0] = (pt[extra:], pmn[extra:], pmx[extra:])
                k = extra
            self._n_pending -= k
            self.buckets_dropped += k
        if self._timer is None:
            wait = self._last_frame + self._interval - self.hub._clock()
            if wait <= 0:
                self._make_frame()
            else:  # within 1 / max_frame_hz of the last frame: gather until then
                self._timer = self.hub.loop.call_later(wait, self._on_timer)

    def _on_timer(self) -> None:
        self._timer = None
        if not self.closed and self._pending:
            self._make_frame()

    def _make_frame(self) -> None:
        parts = list(self._pending)
        self._pending.clear()
        self._n_pending = 0
        t = np.concatenate([p[0] for p in parts])
        mn = np.concatenate([p[1] for p in parts])
        mx = np.concatenate([p[2] for p in parts])
        if len(self.frames) >= self._max_queue:  # stalled client: the oldest frame goes
            self.frames.popleft()
            self.frames_dropped += 1
        self.frames.append(encode_frame(self.id, self.bucket_ticks, self.seq, self.frames_dropped,
                                        self.buckets_dropped, self._pending_wall, t, mn, mx))
        self.seq += 1
        self._last_frame = self.hub._clock()
        self.wake.set()

    def _on_message(self, text: str, kind: str | None) -> None:
        if self.closed:
            return
        if kind is not None:  # coalesce: drop the queued one of the same type, the newest goes to the end
            for i, (_, k) in enumerate(self.messages):
                if k == kind:
                    del self.messages[i]
                    break
        elif len(self.messages) >= MAX_MESSAGES:
            # drop the oldest alarm/other message; the coalesced ones (at most one per type) stay
            for i, (_, k) in enumerate(self.messages):
                if k is None:
                    del self.messages[i]
                    self.messages_dropped += 1
                    break
        self.messages.append((text, kind))
        self.wake.set()

    # ---- consumer side (live_session, tests)

    def get_nowait(self) -> bytes | str | None:
        """The next thing to send: a queued message (text) before a queued frame (bytes); None if nothing."""
        if self.messages:
            self.messages_sent += 1
            return self.messages.popleft()[0]
        if self.frames:
            self.frames_sent += 1
            return self.frames.popleft()
        return None

    async def get(self) -> bytes | str | None:
        """Wait for the next message or frame; None once unsubscribed."""
        while True:
            item = self.get_nowait()
            if item is not None or self.closed:
                return item
            self.wake.clear()  # no race: every enqueue runs on this loop, between our awaits
            await self.wake.wait()

    def _close(self) -> None:
        self.closed = True
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self.frames.clear()
        self._pending.clear()
        self.wake.set()


# ------------------------------------------------------------------------------------------------- hub


class _Group:
    """The subscriptions with one bucket size share one Decimator: the decimation is done once per block per
    bucket size, and each subscription only picks its columns."""

    def __init__(self, bucket_ticks: int):
        self.decimator = Decimator(bucket_ticks)
        self.subs: tuple[Subscription, ...] = ()
        self.columns = np.zeros(0, dtype=np.intp)  # the union of the subs' columns
        # per sub: its columns' positions in self.columns, None when that is all of them in order (the
        # common case of clients watching the same channels): then the subs share the arrays, no gather
        self.picks: tuple[np.ndarray | None, ...] = ()

    def set_subs(self, subs: tuple[Subscription, ...]) -> None:
        pos: dict[int, int] = {}
        for s in subs:  # the union in first-seen order, so a sub whose channels are all of them needs no pick
            for c in s.columns.tolist():
                pos.setdefault(c, len(pos))
        self.columns = np.array(list(pos), dtype=np.intp)
        self.picks = tuple(None if np.array_equal(s.columns, self.columns) else
                           np.array([pos[c] for c in s.columns.tolist()], dtype=np.intp) for s in subs)
        self.subs = subs


class LiveHub:
    """Fans the trace and the broadcast messages out to the live clients of one backend.

    publish_block / publish_message / flush: any thread (normally the one receiver thread).
    subscribe / resubscribe / unsubscribe / stats / live_session: on `loop`.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, max_queue: int = 4, *, max_frame_buckets: int = 4096,
                 clock: Callable[[], float] | None = None):
        if max_queue < 1 or max_frame_buckets < 1:
            raise ValueError("max_queue and max_frame_buckets must be >= 1")
        self.loop = loop
        self.max_queue, self.max_frame_buckets = int(max_queue), int(max_frame_buckets)
        self._clock = clock or loop.time  # wall clock for the frame rate; a fake one in tests
        # taken by publish_block (decimation state) and by (un)subscribe (group table) for microseconds; never
        # held while anything waits on a client
        self._lock = threading.Lock()
        self._groups: dict[int, _Group] = {}
        self._subs: set[Subscription] = set()
        self._ids = itertools.count(1)
        self._latest: dict[str, str] = {}  # coalesced type -> latest text, replayed to new subscriptions
        self.sessions = 0
        self._by_token: dict[int, set[asyncio.Event]] = {}  # token id -> its sessions' "revoked" events
        self._revoked: set[int] = set()  # for a session registered after the revocation it missed (tokens stay revoked)
        self._closed_totals = dict.fromkeys(("frames_sent", "frames_dropped", "buckets_dropped",
                                             "messages_sent", "messages_dropped"), 0)
        self.blocks_published = self.handoffs = 0

    # ---- receiver thread

    def publish_block(self, rows: np.ndarray, wall_time: float) -> None:
        """Decimate one trace block (n_rows, N_CHANNELS) for every subscription and hand the completed
        buckets to the loop in ONE call_soon_threadsafe. Never blocks on a client: the per-client work here
        is a column gather, and the queues are bounded on the loop side."""
        rows = np.asarray(rows, dtype=np.float64)
        if rows.ndim != 2 or rows.shape[1] != N_CHANNELS:
            raise ValueError(f"trace block must be (n_rows, {N_CHANNELS}), got {rows.shape}")
        with self._lock:
            self.blocks_published += 1
            items = self._decimate(lambda g: g.decimator.push(rows, g.columns))
        self._hand_over(items, wall_time)

    def flush(self, wall_time: float | None = None) -> None:
        """End every open bucket now (end of a run), so the last few ms reach the clients."""
        with self._lock:
            items = self._decimate(lambda g: g.decimator.flush(g.columns))
        self._hand_over(items, time.time() if wall_time is None else wall_time)

    def _decimate(self, step) -> list:
        items = []
        for g in self._groups.values():
            out = step(g)
            if out is None:
                continue
            t, mn, mx = out
            for s, pick in zip(g.subs, g.picks, strict=True):
                # shared arrays are never written to again (neither here nor on the loop)
                items.append((s, t, mn, mx) if pick is None else (s, t, mn[:, pick], mx[:, pick]))
        return items

    def _hand_over(self, items: list, wall_time: float) -> None:
        if not items:
            return
        # one wake-up of the loop per block, not one per subscription: each call_soon_threadsafe writes to the
        # loop's self-pipe, and in batch clock there are ~2000 blocks/s
        try:
            self.loop.call_soon_threadsafe(self._deliver, items, wall_time)
            self.handoffs += 1
        except RuntimeError:  # loop closed (shutdown): nobody to deliver to
            pass

    @staticmethod
    def _deliver(items: list, wall_time: float) -> None:
        for s, t, mn, mx in items:
            s._on_buckets(t, mn, mx, wall_time)

    def publish_message(self, msg: dict) -> None:
        """Send a JSON object (it must have a "type") to every subscribed client; see the module docstring
        for the queueing. Encoded once, here, so a bad message fails in the caller."""
        if not isinstance(msg, dict) or msg.get("type") not in LIVE_MESSAGES:
            raise ValueError(f"a live message is a dict with a 'type' of {', '.join(LIVE_MESSAGES)} "
                             "(backend/schemas.py LIVE_MESSAGES, which the OpenAPI documents)")
        text = json.dumps(_finite_json(msg), allow_nan=False, separators=(",", ":"))
        kind = msg["type"] if msg["type"] in COALESCED_TYPES else None
        try:
            self.loop.call_soon_threadsafe(self._deliver_message, text, kind)
        except RuntimeError:
            pass

    def _deliver_message(self, text: str, kind: str | None) -> None:
        if kind is not None:
            self._latest[kind] = text
        for s in list(self._subs):
            s._on_message(text, kind)

    def revoke_token(self, token_id: int) -> None:
        """Close every live session of a revoked token (4401). Any thread: the revoking route runs in one."""
        try:
            self.loop.call_soon_threadsafe(self._revoke, token_id)
        except RuntimeError:  # loop closed (shutdown): no session left to close
            pass

    def _revoke(self, token_id: int) -> None:
        self._revoked.add(token_id)
        for ev in self._by_token.pop(token_id, ()):
            ev.set()

    # ---- loop

    def subscribe(self, channels: list[str], points_per_s: float = 200.0, max_frame_hz: float = 30.0
                  ) -> Subscription:
        """A new subscription; ValueError (its text starts with the field's name) for bad arguments."""
        chans, bt, hz = _validate(channels, points_per_s, max_frame_hz)
        sub = Subscription(self, next(self._ids), chans, bt, hz, self.max_queue, self.max_frame_buckets)
        for kind in sorted(self._latest):  # the current state at once, not at the next change
            sub._on_message(self._latest[kind], kind)
        self._add(sub)
        return sub

    def resubscribe(self, old: Subscription | None, channels: list[str], points_per_s: float = 200.0,
                    max_frame_hz: float = 30.0) -> Subscription:
        """Replace `old` (if any): validated first, so a bad request leaves `old` running; the new one takes
        over old's queued messages (an alarm must not get lost by changing channels), not its frames."""
        if old is None:
            return self.subscribe(channels, points_per_s, max_frame_hz)
        chans, bt, hz = _validate(channels, points_per_s, max_frame_hz)
        sub = Subscription(self, next(self._ids), chans, bt, hz, self.max_queue, self.max_frame_buckets)
        sub.messages.extend(old.messages)
        old.messages.clear()
        self._add(sub)  # before the unsubscribe: a bucket size group that stays keeps its open bucket
        self.unsubscribe(old)
        return sub

    def _add(self, sub: Subscription) -> None:
        with self._lock:
            g = self._groups.get(sub.bucket_ticks)
            if g is None:
                g = self._groups[sub.bucket_ticks] = _Group(sub.bucket_ticks)
            g.set_subs((*g.subs, sub))  # copy on write, under the lock publish_block holds
            self._subs.add(sub)

    def unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            if sub not in self._subs:
                return
            self._subs.discard(sub)
            g = self._groups[sub.bucket_ticks]
            g.set_subs(tuple(s for s in g.subs if s is not sub))
            if not g.subs:
                del self._groups[sub.bucket_ticks]
        for k in self._closed_totals:
            self._closed_totals[k] += getattr(sub, k)
        sub._close()

    @property
    def stats(self) -> dict:
        """For a health endpoint: sessions (open live WebSockets), clients (subscriptions), blocks published and
        loop hand-overs, frames/buckets/messages sent and dropped (ended subscriptions included), frames queued."""
        subs = list(self._subs)
        out = {"sessions": self.sessions, "clients": len(subs), "blocks_published": self.blocks_published,
               "handoffs": self.handoffs}
        for k, v in self._closed_totals.items():
            out[k] = v + sum(getattr(s, k) for s in subs)
        out["frames_queued"] = sum(len(s.frames) for s in subs)
        return out


def _validate(channels: Any, points_per_s: Any, max_frame_hz: Any) -> tuple[tuple[str, ...], int, float]:
    if not isinstance(channels, list | tuple) or not all(isinstance(c, str) for c in channels):
        raise ValueError("channels: must be a list of signal names")
    if not channels:
        raise ValueError("channels: must not be empty")
    unknown = [c for c in channels if c not in _COL]
    if unknown:
        raise ValueError("channels: unknown channel(s): " + ", ".join(repr(c) for c in unknown))
    if len(set(channels)) != len(channels):
        raise ValueError("channels: listed twice: " + ", ".join(sorted({c for c in channels
                                                                          if channels.count(c) > 1})))
    for name, v, (lo, hi) in (("points_per_s", points_per_s, POINTS_PER_S_RANGE),
                              ("max_frame_hz", max_frame_hz, MAX_FRAME_HZ_RANGE)):
        if isinstance(v, bool) or not isinstance(v, int | float) or not lo <= v <= hi:  # NaN fails too
            raise ValueError(f"{name}: must be a number in {lo:g}..{hi:g}, got {v!r}")
    return tuple(channels), max(1, round(TICK_HZ / points_per_s)), float(max_frame_hz)


# --------------------------------------------------------------------------------------------- session

_SUBSCRIBE_KEYS = set(LiveSubscribe.model_fields)


class _NotReading(Exception):
    """More than MAX_REPLIES replies wait for a client that keeps sending."""


async def live_session(websocket, hub: LiveHub, first_message: dict | None = None,
                       token_id: int | None = None) -> None:
    """The whole live protocol on an accepted starlette WebSocket, until the client goes away or is closed
    (see the close codes in the module docstring).

    first_message: a message the caller has already read (e.g. a subscribe sent with the authentication),
    handled as if it had been received here. token_id: the token the caller authenticated, so that its
    revocation closes the session. Receiving and sending run as two tasks, so a client that sends nothing
    still gets its frames; every send goes through the sender task (one writer per socket), replies before
    broadcasts before frames.
    """
    wake = asyncio.Event()
    revoked = asyncio.Event()
    replies: deque[str] = deque()
    sub: Subscription | None = None
    hub.sessions += 1
    if token_id is not None:
        hub._by_token.setdefault(token_id, set()).add(revoked)
        if token_id in hub._revoked:  # revoked between the caller's check of the token and now
            revoked.set()

    def reply(obj: dict) -> None:
        if len(replies) >= MAX_REPLIES:
            raise _NotReading
        replies.append(json.dumps(obj))
        wake.set()

    def handle(msg: Any) -> None:
        nonlocal sub
        if not isinstance(msg, dict):
            return reply({"type": "error", "error": "message: must be a JSON object", "reply_to": None})
        kind = msg.get("type")
        reply_to = kind if isinstance(kind, str) else None
        if kind != "subscribe":
            what = "missing" if kind is None else f"unknown message type {kind!r} (expected 'subscribe')"
            return reply({"type": "error", "error": f"type: {what}", "reply_to": reply_to})
        extra = sorted(set(msg) - _SUBSCRIBE_KEYS)
        if extra:
            return reply({"type": "error", "error": "unknown field(s): " + ", ".join(extra), "reply_to": reply_to})
        try:
            new = hub.resubscribe(sub, msg.get("channels"), *(msg.get(k, LiveSubscribe.model_fields[k].default)
                                                              for k in ("points_per_s", "max_frame_hz")))
        except ValueError as e:
            return reply({"type": "error", "error": str(e), "reply_to": reply_to})
        sub = new
        sub.wake = wake
        reply({"type": "subscribed", "subscription": sub.id,
               "channels": [{"name": c, "unit": _SIG[c].unit, "topic": _SIG[c].topic} for c in sub.channels],
               "bucket_ticks": sub.bucket_ticks, "points_per_s": sub.points_per_s, "max_frame_hz": sub.max_frame_hz})

    async def receiver() -> tuple[int, str] | None:
        """None when the client went away; (code, reason) to close it with."""
        try:
            if first_message is not None:
                handle(first_message)
            while True:
                m = await websocket.receive()
                if m["type"] == "websocket.disconnect":
                    return None
                received(m)
        except _NotReading:
            return CLOSE_NOT_READING, f"more than {MAX_REPLIES} replies unread: read what you asked for"

    async def on_revoke() -> tuple[int, str]:
        await revoked.wait()
        return CLOSE_UNAUTHORIZED, "token revoked"

    def received(m: dict) -> None:
        text = m.get("text")
        if text is None:
            return reply({"type": "error", "error": "message: binary messages are not understood, send JSON text",
                          "reply_to": None})
        try:
            msg = json.loads(text)
        except ValueError as e:
            return reply({"type": "error", "error": f"message: not JSON ({e})", "reply_to": None})
        handle(msg)

    async def sender() -> None:
        while True:
            if replies:
                item: bytes | str | None = replies.popleft()
            else:
                item = sub.get_nowait() if sub is not None else None
            if item is None:
                wake.clear()  # every enqueue runs on this loop, so nothing can slip in between check and clear
                await wake.wait()
                continue
            if isinstance(item, bytes):
                await websocket.send_bytes(item)
            else:
                await websocket.send_text(item)

    try:
        tasks = [asyncio.ensure_future(receiver()), asyncio.ensure_future(sender()),
                 asyncio.ensure_future(on_revoke())]
        try:
            done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
        for t in done:  # a send or receive on a socket the client closed ends the session quietly
            exc = t.exception()
            if exc is not None and not _is_disconnect(exc):
                raise exc
            if exc is None and t.result() is not None:  # the sender is cancelled: the close is the last write
                code, reason = t.result()
                with contextlib.suppress(Exception):  # the client may be gone meanwhile
                    await websocket.close(code=code, reason=reason)
    finally:
        hub.sessions -= 1
        if token_id is not None and (watching := hub._by_token.get(token_id)) is not None:
            watching.discard(revoked)
            if not watching:
                del hub._by_token[token_id]
        if sub is not None:
            hub.unsubscribe(sub)


def _is_disconnect(exc: BaseException) -> bool:
    from starlette.websockets import WebSocketDisconnect

    # starlette raises WebSocketDisconnect, or RuntimeError once the socket is closed; the server's own
    # connection-closed errors (websockets, wsproto) are OSError/ConnectionError subclasses or named so
    return isinstance(exc, WebSocketDisconnect | RuntimeError | OSError) or "Closed" in type(exc).__name__
