"""ECU<->TCU CAN link: the batch model (quantize + sample-and-hold per frame) and a thin real-bus helper.

Batch and real-time runs must see the same numbers, so the batch link reproduces exactly what a receiver
decodes after cantools encodes a value (same clamp, same rounding, same float operations), at the DBC's
frame period. Transport delay is not modelled: a frame is received on the tick it is sent.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import NamedTuple

import can
import cantools
import numpy as np

from rt_worker.jit import helper

# The contract with the models: the ECU model writes a float64 array in ECU_TX order, the TCU (emulation)
# one in TCU_TX order; the receiving side reads the same orders.
ECU_TX = (
    "engine_speed_rpm",
    "engine_torque_actual_nm",
    "engine_torque_requested_nm",
    "pedal_pct",
    "gear_request",
    "selector",
    "torque_reduction_ack",
    "torque_cut_applied_nm",
)
TCU_TX = (
    "gear_actual",
    "shift_target_gear",
    "shift_phase",
    "turbine_speed_rpm",
    "lockup_state",
    "torque_reduction_request",
    "torque_reduction_limit_nm",
)


class CanLinkSpec(NamedTuple):
    """One direction of the link. Field order = can_link_step's arguments (*spec from Python; in njit code
    use can_link_step_spec)."""

    factor: np.ndarray  # float64 per signal
    offset: np.ndarray  # float64 per signal
    minimum: np.ndarray  # float64 per signal (physical)
    maximum: np.ndarray  # float64 per signal (physical)
    sig_msg: np.ndarray  # int64 per signal: index of its message in this spec
    msg_period: np.ndarray  # int64 per message: period in ticks
    msg_phase: np.ndarray  # int64 per message: tick offset, in [0, period)


def _signal_range(sig) -> tuple[float, float]:
    """Physical range; falls back to what the raw field can hold when the DBC gives none."""
    n = sig.length
    raw_lo, raw_hi = (-(2 ** (n - 1)), 2 ** (n - 1) - 1) if sig.is_signed else (0, 2**n - 1)
    ends = sorted((raw_lo * sig.scale + sig.offset, raw_hi * sig.scale + sig.offset))
    lo = ends[0] if sig.minimum is None else float(sig.minimum)
    hi = ends[1] if sig.maximum is None else float(sig.maximum)
    if lo < ends[0] - 1e-9 * abs(ends[0]) or hi > ends[1] + 1e-9 * abs(ends[1]):
        # cantools would raise OverflowError at encode time; catch it when the DBC is loaded instead
        raise ValueError(f"signal {sig.name!r}: range [{lo}, {hi}] does not fit its {n}-bit field")
    return lo, hi


def _locate(db, names: Sequence[str], where: str) -> tuple[list, dict]:
    """(messages carrying `names` sorted by frame id = a spec's message order, {name: (message, signal)})."""
    found, twice = {}, set()
    for m in db.messages:
        for s in m.signals:
            twice |= {s.name} if s.name in found else set()
            found[s.name] = (m, s)
    missing = [n for n in names if n not in found]
    if missing:
        raise LookupError(f"CAN database {where}: required signal(s) missing: {', '.join(missing)}")
    if twice & set(names):
        raise ValueError(f"CAN database {where}: signal(s) in several frames: {sorted(twice & set(names))}")
    msgs = {found[n][0].frame_id: found[n][0] for n in names}
    return [msgs[k] for k in sorted(msgs)], found


def message_frame_ids(db, names: Sequence[str]) -> tuple[int, ...]:
    """Frame id of each message index of the spec built for `names` (bit m of can_link_step's result)."""
    return tuple(m.frame_id for m in _locate(db, names, "<db>")[0])


def load_can_link(
    dbc_path: str | Path, period_s_override: float | None = None, dt_s: float = 250e-6
) -> tuple[CanLinkSpec, CanLinkSpec]:
    """Build (ECU_TX spec, TCU_TX spec) from the DBC. Raises naming the DBC and any missing signal."""
    db = cantools.database.load_file(str(dbc_path), strict=True)
    ecu_msgs, found = _locate(db, ECU_TX, str(dbc_path))
    tcu_msgs, _ = _locate(db, TCU_TX, str(dbc_path))
    mixed = {m.frame_id for m in ecu_msgs} & {m.frame_id for m in tcu_msgs}
    if mixed:
        raise ValueError(f"{dbc_path}: frame(s) {sorted(mixed)} carry both ECU_TX and TCU_TX signals")
    if max(len(ecu_msgs), len(tcu_msgs)) > 63:
        raise ValueError(f"{dbc_path}: more than 63 frames in one direction (can_link_step's int64 mask)")

    def period_ticks(msg) -> int:
        period_s = period_s_override if period_s_override is not None else (msg.cycle_time or 0) * 1e-3
        if period_s <= 0:
            raise ValueError(f"{dbc_path}: message {msg.name} has no GenMsgCycleTime and no override")
        return max(1, round(period_s / dt_s))

    # Spread all link frames over the period (k-th of n frames by id at k/n of its period) so they don't
    # all land on the same tick; deterministic, and independent of which direction is asked for.
    all_msgs = sorted(ecu_msgs + tcu_msgs, key=lambda m: m.frame_id)
    period = {m.frame_id: period_ticks(m) for m in all_msgs}
    phase = {m.frame_id: (k * period[m.frame_id]) // len(all_msgs) for k, m in enumerate(all_msgs)}

    def build(names, msgs) -> CanLinkSpec:
        index = {m.frame_id: i for i, m in enumerate(msgs)}
        sigs = [(found[n][1], found[n][0].frame_id) for n in names]
        ranges = [_signal_range(s) for s, _ in sigs]
        return CanLinkSpec(
            factor=np.array([float(s.scale) for s, _ in sigs]),
            offset=np.array([float(s.offset) for s, _ in sigs]),
            minimum=np.array([r[0] for r in ranges]),
            maximum=np.array([r[1] for r in ranges]),
            sig_msg=np.array([index[fid] for _, fid in sigs], dtype=np.int64),
            msg_period=np.array([period[m.frame_id] for m in msgs], dtype=np.int64),
            msg_phase=np.array([phase[m.frame_id] for m in msgs], dtype=np.int64),
        )

    return build(ECU_TX, ecu_msgs), build(TCU_TX, tcu_msgs)


@helper
def quantize(value, factor, offset, minimum, maximum):
    """What a receiver decodes after cantools encodes `value` (scaling=True, decode_choices=False).

    cantools: raw = round((value - offset) / factor) with Python's round (half to even), decoded as
    raw * factor + offset. np.rint is also half-to-even and the float operations are the same, so the
    results are bit-identical. Out-of-range values are clamped first (cantools' strict mode would refuse
    them); NaN becomes 0 clamped into range (neutral: N gear, no torque) rather than poisoning the receiver.
    """
    if value != value:
        value = 0.0
    value = min(max(value, minimum), maximum)
    raw = np.rint((value - offset) / factor)
    return raw * factor + offset


@helper
def can_link_step(tick, tx, rx, factor, offset, minimum, maximum, sig_msg, msg_period, msg_phase):
    """Deliver every frame due on `tick`: rx[i] = quantize(tx[i]) for its signals; rx holds otherwise.

    Same function for both directions (pass one direction's spec as *spec). Returns a bit mask of the
    message indices sent on this tick (bit m: message m of the spec), for logging or a real bus.
    """
    sent = 0
    for m in range(msg_period.shape[0]):
        if (tick - msg_phase[m]) % msg_period[m] == 0:
            sent |= 1 << m
    if sent:
        for i in range(tx.shape[0]):
            if (sent >> sig_msg[i]) & 1:
                rx[i] = quantize(tx[i], factor[i], offset[i], minimum[i], maximum[i])
    return sent


@helper
def can_link_step_spec(tick, tx, rx, spec):
    """can_link_step taking the CanLinkSpec itself: numba cannot star-unpack a NamedTuple inside njit code."""
    return can_link_step(
        tick,
        tx,
        rx,
        spec.factor,
        spec.offset,
        spec.minimum,
        spec.maximum,
        spec.sig_msg,
        spec.msg_period,
        spec.msg_phase,
    )


def encode_frames(
    db, tx_values: Sequence[float], names: Sequence[str], frame_ids: Iterable[int] | None = None
) -> list[can.Message]:
    """Frames carrying `names` (values in that order), optionally only those in `frame_ids`, by id.

    Values are clamped like quantize so that cantools' strict encode accepts them; signals of a frame
    that are not in `names` are sent as 0 clamped into range.
    """
    values = dict(zip(names, (float(v) for v in tx_values), strict=True))
    wanted = None if frame_ids is None else set(frame_ids)
    frames = []
    for msg in _locate(db, names, "<db>")[0]:
        if wanted is not None and msg.frame_id not in wanted:
            continue
        data = {}
        for sig in msg.signals:
            lo, hi = _signal_range(sig)
            v = values.get(sig.name, 0.0)
            data[sig.name] = min(max(0.0 if v != v else v, lo), hi)
        payload = msg.encode(data, scaling=True, strict=True)
        frames.append(can.Message(arbitration_id=msg.frame_id, data=payload, is_extended_id=False))
    return frames


def decode_frame(db, msg: can.Message) -> dict[str, float]:
    """Signal values (numbers, not value-table names) of a received frame; {} for a frame not in the DBC."""
    try:
        decoded = db.decode_message(msg.arbitration_id, msg.data, decode_choices=False, scaling=True)
    except KeyError:
        return {}
    return {k: float(v) for k, v in decoded.items()}
