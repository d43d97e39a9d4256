"""CAN link: batch model == cantools encode/decode, frame timing, and a real python-can round trip."""

from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from numba import njit

from rt_worker.model.can_link import (
    ECU_TX,
    TCU_TX,
    can_link_step,
    can_link_step_spec,
    decode_frame,
    encode_frames,
    load_can_link,
    message_frame_ids,
    quantize,
)

DBC = Path(__file__).resolve().parents[2] / "maps" / "can" / "til.dbc"
DT_S = 250e-6


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(DBC), strict=True)


def _draws(rng, sig, n):
    """Random values over 1.5x the range, exact raw ties (x.5 raw), the ends, negatives and NaN."""
    lo, hi = float(sig.minimum), float(sig.maximum)
    span = hi - lo
    vals = rng.uniform(lo - 0.25 * span, hi + 0.25 * span, n)
    raw_ties = (rng.integers(0, round(span / sig.scale), n // 4) + 0.5) * sig.scale + sig.offset
    return np.concatenate([vals, raw_ties, [lo, hi, -1e9, 1e9, -0.0, -1e-3, np.nan]])


def test_dbc_strict_and_contract(db):
    assert {n.name for n in db.nodes} == {"ECU", "TCU"}
    for msg in db.messages:
        assert not msg.is_extended_frame and msg.frame_id < 0x800
        assert msg.length == 8 and msg.cycle_time == 10
    for names, sender in ((ECU_TX, "ECU"), (TCU_TX, "TCU")):
        for name in names:
            (msg,) = [m for m in db.messages if name in [s.name for s in m.signals]]
            assert msg.senders == [sender], name
    assert len({*ECU_TX, *TCU_TX}) == len(ECU_TX) + len(TCU_TX) == sum(len(m.signals) for m in db.messages)


def test_quantize_equals_cantools(db):
    rng = np.random.default_rng(1)
    for msg in db.messages:
        for sig in msg.signals:
            for v in _draws(rng, sig, 800):
                data = {s.name: float(s.minimum) for s in msg.signals}
                # the sender clamps (strict cantools refuses out-of-range values); NaN is sent as 0
                data[sig.name] = float(np.clip(0.0 if np.isnan(v) else v, sig.minimum, sig.maximum))
                got = msg.decode(msg.encode(data, strict=True), decode_choices=False)[sig.name]
                q = quantize(v, float(sig.scale), float(sig.offset), float(sig.minimum), float(sig.maximum))
                assert q == got, (sig.name, v, q, got)


def test_spec_values():
    ecu, tcu = load_can_link(DBC)
    assert ecu.factor.shape == (len(ECU_TX),) and tcu.factor.shape == (len(TCU_TX),)
    assert ecu.factor.dtype == np.float64 and ecu.sig_msg.dtype == np.int64
    assert (ecu.msg_period == 40).all() and (tcu.msg_period == 40).all()  # 10 ms / 250 us
    phases = np.concatenate([ecu.msg_phase, tcu.msg_phase])
    assert len(set(phases)) == len(phases) and (phases >= 0).all() and (phases < 40).all()
    assert (load_can_link(DBC, period_s_override=0.02)[0].msg_period == 80).all()
    assert (load_can_link(DBC, dt_s=1e-3)[1].msg_period == 10).all()
    i = ECU_TX.index("engine_torque_actual_nm")
    assert (ecu.factor[i], ecu.offset[i], ecu.minimum[i], ecu.maximum[i]) == (0.1, 0.0, -200.0, 500.0)


@pytest.mark.parametrize("direction", [0, 1])
def test_step_period_and_hold(direction):
    spec = load_can_link(DBC)[direction]
    n_sig = spec.factor.shape[0]
    rng = np.random.default_rng(2)
    rx = np.full(n_sig, -12345.0)
    n_ticks = 400
    history = np.empty((n_ticks, n_sig))
    sent_ticks = {m: [] for m in range(spec.msg_period.shape[0])}
    for tick in range(n_ticks):
        tx = rng.uniform(spec.minimum, spec.maximum)  # new values every tick, so each delivery shows
        mask = can_link_step(tick, tx, rx, *spec)
        for m in sent_ticks:
            if (mask >> m) & 1:
                sent_ticks[m].append(tick)
        for i in range(n_sig):
            m = spec.sig_msg[i]
            if (mask >> m) & 1:
                args = (spec.factor[i], spec.offset[i], spec.minimum[i], spec.maximum[i])
                assert rx[i] == quantize(tx[i], *args)
            elif tick > 0:
                assert rx[i] == history[tick - 1, i]  # sample-and-hold between frames
            else:
                assert rx[i] == -12345.0
        history[tick] = rx
    for m, ticks in sent_ticks.items():
        period, phase = spec.msg_period[m], spec.msg_phase[m]
        assert ticks == list(range(phase, n_ticks, period))


@njit
def _run_inside_njit(n_ticks, tx, rx, spec):
    n_sent = 0
    for tick in range(n_ticks):
        if can_link_step_spec(tick, tx, rx, spec):
            n_sent += 1
    return n_sent


def test_step_callable_from_njit():
    ecu, _ = load_can_link(DBC)
    rx = np.zeros(len(ECU_TX))
    assert _run_inside_njit(80, np.full(len(ECU_TX), 3.0), rx, ecu) == 4  # 2 frames x 2 periods
    assert rx[ECU_TX.index("engine_speed_rpm")] == 3.0


def test_virtual_bus_round_trip_matches_batch(db):
    """Same ticks through the batch link and over a python-can virtual bus: receivers agree exactly."""
    specs = load_can_link(DBC)
    names = (ECU_TX, TCU_TX)
    fids = [message_frame_ids(db, n) for n in names]
    rng = np.random.default_rng(3)
    ecu_bus = can.Bus(interface="virtual", channel="til_can_link_test", receive_own_messages=False)
    tcu_bus = can.Bus(interface="virtual", channel="til_can_link_test", receive_own_messages=False)
    buses = ((ecu_bus, tcu_bus), (tcu_bus, ecu_bus))  # (sender, receiver) per direction
    rx_batch = [np.zeros(len(n)) for n in names]
    rx_bus = [np.zeros(len(n)) for n in names]
    n_frames = 0
    try:
        for tick in range(300):
            for d in (0, 1):
                spec = specs[d]
                span = spec.maximum - spec.minimum
                tx = rng.uniform(spec.minimum - 0.2 * span, spec.maximum + 0.2 * span)
                if tick % 17 == 0:
                    tx[rng.integers(len(tx))] = np.nan
                mask = can_link_step(tick, tx, rx_batch[d], *spec)
                due = [f for m, f in enumerate(fids[d]) if (mask >> m) & 1]
                sender, receiver = buses[d]
                for frame in encode_frames(db, tx, names[d], frame_ids=due):
                    sender.send(frame)
                for _ in due:
                    got = receiver.recv(timeout=1.0)
                    assert got is not None and not got.is_extended_id and got.dlc == 8
                    for k, v in decode_frame(db, got).items():
                        rx_bus[d][names[d].index(k)] = v
                    n_frames += 1
                np.testing.assert_array_equal(rx_bus[d], rx_batch[d], err_msg=f"tick {tick} dir {d}")
        assert receiver.recv(timeout=0.0) is None
    finally:
        ecu_bus.shutdown()
        tcu_bus.shutdown()
    assert n_frames == sum(len(range(p, 300, 40)) for s in specs for p in s.msg_phase)
    assert decode_frame(db, can.Message(arbitration_id=0x7FF, data=bytes(8))) == {}


def test_missing_signal_names_dbc_and_signal(tmp_path):
    bad = tmp_path / "bad.dbc"
    bad.write_text("\n".join(line for line in DBC.read_text().splitlines() if "pedal_pct" not in line))
    with pytest.raises(LookupError, match=r"bad\.dbc.*pedal_pct"):
        load_can_link(bad)
