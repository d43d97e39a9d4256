"""The ECU<->TCU link on a real python-can bus, for the real-time worker.

A CanNode sends its own frames on the batch link's schedule and decodes the other node's frames. Values
are clamped exactly like can_link.quantize before cantools encodes them, so with both nodes in one process
on a `virtual` bus (delivery within the tick) the receivers see bit-for-bit what can_link_step produces.

Everything here runs inside a 250 us tick: messages, signal indices and the tick schedule are resolved
once in __init__, and bus errors are counted, never raised, so a bus problem cannot stop the RT loop.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import can
import cantools
import numpy as np

from rt_worker.model.can_link import ECU_TX, TCU_TX, _signal_range, load_can_link, message_frame_ids
from rt_worker.params import MAPS_DIR

DBC = MAPS_DIR / "can" / "til.dbc"

# python-can's channel means different things per interface; these are the defaults when none is given
# (udp_multicast: python-can's IPv4 group; its own default is IPv6, which fewer containers route).
DEFAULT_CHANNEL = {"virtual": "til", "udp_multicast": "239.74.163.2"}

TRACE_DTYPE = np.dtype(
    [
        ("time_s", np.float64),
        ("tick", np.int64),
        ("direction", np.int8),
        ("frame_id", np.uint32),
        ("dlc", np.uint8),
        ("data", np.uint8, (8,)),
    ]
)
TX, RX = 1, 0

# The most ticks one schedule cycle (lcm of the frame periods) may span before the lookup table is silly.
_MAX_CYCLE = 1_000_000


@dataclass(frozen=True)
class BusConfig:
    """python-can's own arguments, so a real TCU on socketcan needs no code change.

    channel None = the interface's default (DEFAULT_CHANNEL, else python-can's configuration).
    """

    interface: str = "virtual"
    channel: str | None = None
    options: dict = field(default_factory=dict)  # extra kwargs for can.Bus (bitrate, port, ...)

    def __post_init__(self):
        if self.channel is None and self.interface in DEFAULT_CHANNEL:
            object.__setattr__(self, "channel", DEFAULT_CHANNEL[self.interface])

    @classmethod
    def parse(cls, text: str) -> BusConfig:
        """From "interface[:channel][,key=value...]", for any interface python-can knows: "virtual",
        "udp_multicast:239.74.163.2", "socketcan:can0", "pcan:PCAN_USBBUS1,bitrate=500000",
        "vector:0,app_name=CANalyzer,bitrate=500000". Values that read as integers, floats or true/false become
        those (python-can wants bitrate=500000 as an int); the rest stay strings."""
        head, *pairs = str(text).strip().split(",")
        interface, colon, channel = head.partition(":")  # first colon only: IPv6 groups have more
        if interface not in can.VALID_INTERFACES:
            known = ", ".join(sorted(can.VALID_INTERFACES))
            raise ValueError(f"CAN bus {text!r}: unknown interface {interface!r} (python-can knows: {known})")
        if colon and (not channel or channel != channel.strip()):
            raise ValueError(f"CAN bus {text!r}: empty or padded channel after ':'")
        options = {}
        for pair in pairs:
            key, eq, value = pair.partition("=")
            if not eq or not key.isidentifier() or not value or value != value.strip():
                raise ValueError(f"CAN bus {text!r}: options are key=value after commas, not {pair!r}")
            if key in ("interface", "channel") or key in options:
                raise ValueError(f"CAN bus {text!r}: {key!r} given twice (the channel goes after ':')")
            options[key] = _option_value(value)
        bitrate = options.get("bitrate")
        if bitrate is not None and (not isinstance(bitrate, int) or isinstance(bitrate, bool) or bitrate <= 0):
            raise ValueError(f"CAN bus {text!r}: bitrate must be a positive integer [bit/s], not {bitrate!r}")
        return cls(interface, channel or None, options)

    def __str__(self) -> str:
        """The text parse() reads back into this config."""
        head = self.interface if self.channel is None else f"{self.interface}:{self.channel}"
        return ",".join([head, *(f"{k}={v}" for k, v in self.options.items())])


def _option_value(text: str):
    """A python-can keyword argument's value from the command line: int, float, bool, else the string."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


class CanNode:
    """One node (ECU or TCU) on a bus: sends its own frames on the DBC schedule, decodes the other's."""

    def __init__(
        self,
        node: str,
        bus: BusConfig | None = None,
        dbc_path: str | Path = DBC,
        dt_s: float = 250e-6,
        trace_capacity: int = 100_000,
    ):
        if node not in ("ECU", "TCU"):
            raise ValueError(f"CAN node must be 'ECU' or 'TCU', not {node!r}")
        if trace_capacity < 1:
            raise ValueError(f"trace_capacity must be >= 1, not {trace_capacity}")
        self.node = node
        self.config = bus = bus or BusConfig()
        tx_names, rx_names = (ECU_TX, TCU_TX) if node == "ECU" else (TCU_TX, ECU_TX)
        self.n_tx, self.n_rx = len(tx_names), len(rx_names)

        db = cantools.database.load_file(str(dbc_path), strict=True)
        spec = load_can_link(dbc_path, dt_s=dt_s)[0 if node == "ECU" else 1]
        # (message, frame id, extended, ((signal, index into tx or -1, min, max), ...)) in the spec's message
        # order, so spec.msg_period[m] / msg_phase[m] belong to tx_msgs[m]
        tx_msgs = []
        for fid in message_frame_ids(db, tx_names):
            msg = db.get_message_by_frame_id(fid)
            sigs = tuple(
                (s.name, tx_names.index(s.name) if s.name in tx_names else -1, *_signal_range(s)) for s in msg.signals
            )
            tx_msgs.append((msg, fid, msg.is_extended_frame, sigs))
        # The schedule repeats every lcm(periods) ticks: one table lookup per tick instead of a modulo per frame.
        periods, phases = spec.msg_period.tolist(), spec.msg_phase.tolist()
        self._cycle = math.lcm(*periods)
        if self._cycle > _MAX_CYCLE:
            raise ValueError(f"{dbc_path}: frame periods {periods} ticks repeat only every {self._cycle} ticks")
        self._due = [
            tuple(m for m, p, ph in zip(tx_msgs, periods, phases, strict=True) if (k - ph) % p == 0)
            for k in range(self._cycle)
        ]
        self._due_any = np.array([bool(d) for d in self._due])
        # rx frames by (id, extended): (message, ((signal, index into rx), ...)); signals not in rx are skipped
        self._rx = {}
        for fid in message_frame_ids(db, rx_names):
            msg = db.get_message_by_frame_id(fid)
            sigs = tuple((s.name, rx_names.index(s.name)) for s in msg.signals if s.name in rx_names)
            self._rx[(fid, msg.is_extended_frame)] = (msg, sigs)
        # udp_multicast loops our own frames back to us (and virtual does with receive_own_messages)
        self._own = {(fid, ext) for _, fid, ext, _ in tx_msgs}

        self._ring = np.zeros(trace_capacity, TRACE_DTYPE)
        self._n_trace = 0
        self._tick = -1  # last tick passed to send_due, stamped on received frames
        self._sent = self._received = self._errors = self._unknown = 0

        kwargs = dict(bus.options)
        if bus.channel is not None:
            kwargs["channel"] = bus.channel
        try:
            self._bus = can.Bus(interface=bus.interface, **kwargs)
        except Exception as e:  # python-can raises anything from ImportError to OSError here
            hint = ""
            if bus.interface == "udp_multicast":
                hint = (
                    "; udp_multicast needs msgpack (python-can[multicast]) and a multicast route: on some"
                    " machines `ip link set lo multicast on` first"
                )
            raise RuntimeError(f"cannot open CAN bus {bus} for {node}: {e}{hint}") from e

    # -- the per-tick calls --------------------------------------------------------------------------

    def send_due(self, tick: int, tx_values) -> int:
        """Encode and send this node's frames due on `tick` (the batch link's schedule); returns frames sent."""
        self._tick = tick
        due = self._due[tick % self._cycle]
        if not due:
            return 0
        values = tx_values.tolist() if isinstance(tx_values, np.ndarray) else list(tx_values)
        if len(values) != self.n_tx:
            raise ValueError(f"{self.node} tx values: {len(values)} given, {self.n_tx} expected")
        sent = 0
        for msg, fid, ext, sigs in due:
            data = {}
            for name, i, lo, hi in sigs:
                v = values[i] if i >= 0 else 0.0
                # exactly quantize's clamp (NaN -> 0, then the signal's range), so the round trip is exact
                data[name] = min(max(0.0 if v != v else v, lo), hi)
            payload = msg.encode(data, scaling=True, strict=False)  # strict's range check: done just above
            try:
                self._bus.send(can.Message(arbitration_id=fid, data=payload, is_extended_id=ext), timeout=0)
            except (can.CanError, OSError):
                self._errors += 1
                continue
            sent += 1
            self._record(TX, tick, fid, payload)
        self._sent += sent
        return sent

    def due_ticks(self, tick0: int, n: int) -> np.ndarray:
        """The ticks among tick0 .. tick0 + n - 1 on which this node has frames due (send_due's schedule)."""
        ticks = np.arange(tick0, tick0 + n, dtype=np.int64)
        return ticks[self._due_any[ticks % self._cycle]]

    def receive_into(self, rx_values) -> int:
        """Drain every waiting frame (non-blocking), decode this node's rx signals into rx_values (others
        untouched); returns the frames decoded."""
        n = 0
        while True:
            try:
                frame = self._bus.recv(timeout=0)
            except (can.CanError, OSError):
                self._errors += 1
                return n
            if frame is None:
                return n
            n += self._take(frame, rx_values)

    def wait_for(self, n_frames: int, timeout_s: float, rx_values) -> int:
        """Block until n_frames rx frames were decoded into rx_values or timeout_s passed; returns frames decoded.
        For cross-process tests and tools, not the RT loop."""
        deadline = time.monotonic() + timeout_s
        n = 0
        while n < n_frames:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            try:
                frame = self._bus.recv(timeout=left)
            except (can.CanError, OSError):
                self._errors += 1
                break
            if frame is None:
                break
            n += self._take(frame, rx_values)
        return n

    def _take(self, frame: can.Message, rx_values) -> int:
        if frame.is_error_frame:
            self._errors += 1
            self._record(RX, self._tick, frame.arbitration_id, frame.data)
            return 0
        key = (frame.arbitration_id, frame.is_extended_id)
        entry = None if frame.is_remote_frame else self._rx.get(key)
        if entry is None:
            if key in self._own:
                return 0  # our own frame looped back (udp_multicast does that): already traced as tx
            self._unknown += 1
            self._record(RX, self._tick, frame.arbitration_id, frame.data)
            return 0
        msg, sigs = entry
        self._record(RX, self._tick, frame.arbitration_id, frame.data)
        try:
            decoded = msg.decode_simple(frame.data, decode_choices=False, scaling=True)
        except cantools.database.DecodeError:  # e.g. a frame shorter than the DBC says
            self._errors += 1
            return 0
        for name, i in sigs:
            rx_values[i] = decoded[name]
        self._received += 1
        return 1

    def _record(self, direction: int, tick: int, fid: int, data) -> None:
        payload = bytes(data[:8])
        self._ring[self._n_trace % len(self._ring)] = (
            time.monotonic(),
            tick,
            direction,
            fid,
            len(data),
            tuple(payload.ljust(8, b"\0")),
        )
        self._n_trace += 1

    # -- inspection and lifetime -----------------------------------------------------------------------

    @property
    def stats(self) -> dict:
        return {"sent": self._sent, "received": self._received, "errors": self._errors, "unknown": self._unknown}

    def frames_since(self, n: int) -> tuple[np.ndarray, int]:
        """(the frames recorded after the first n, the new n): what to publish since the last call. Frames that
        were overwritten in the ring meanwhile are lost (the ring holds trace_capacity)."""
        cap = len(self._ring)
        first = max(n, self._n_trace - cap)
        idx = np.arange(first, self._n_trace) % cap
        return self._ring[idx], self._n_trace

    @property
    def trace(self) -> np.ndarray:
        """The newest frames seen (up to trace_capacity), oldest first, as a copy (TRACE_DTYPE rows)."""
        cap = len(self._ring)
        if self._n_trace <= cap:
            return self._ring[: self._n_trace].copy()
        return np.roll(self._ring, -(self._n_trace % cap))

    def close(self) -> None:
        self._bus.shutdown()

    def __enter__(self) -> CanNode:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
