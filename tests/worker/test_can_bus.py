"""CanNode on python-can buses: bit-identical to the batch link in one process, frames on the batch schedule,
stats and errors that never raise, and an echo across processes over udp_multicast."""

import importlib.util
import random
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from rt_worker.model.can_link import ECU_TX, TCU_TX, can_link_step, load_can_link, quantize
from rt_worker.worker.can_bus import DBC, TRACE_DTYPE, BusConfig, CanNode

REPO = Path(__file__).resolve().parents[2]
ECU_SPEC, TCU_SPEC = load_can_link(DBC)
ECU_FIDS, TCU_FIDS = (0xB0, 0xB8), (0xA0, 0xC0)  # by id = the specs' message order


def _channel() -> str:
    # virtual channels are process-global in python-can: a fresh one per test keeps tests apart
    return f"til-test-{uuid.uuid4().hex[:8]}"


def _draw(rng, spec) -> np.ndarray:
    """New tx values: 1.5x the range (so clamping shows), exact raw ties (half-to-even), NaN and inf."""
    span = spec.maximum - spec.minimum
    tx = rng.uniform(spec.minimum - 0.25 * span, spec.maximum + 0.25 * span)
    ties = rng.random(tx.shape) < 0.2
    raw = rng.integers(0, np.round(span / spec.factor).astype(np.int64))
    tx[ties] = ((raw + 0.5) * spec.factor + spec.offset)[ties]
    k = rng.integers(10)
    if k < 3:
        tx[rng.integers(len(tx))] = (np.nan, np.inf, -np.inf)[k]
    return tx


@pytest.fixture
def pair():
    bus = BusConfig("virtual", _channel())
    with CanNode("ECU", bus) as ecu, CanNode("TCU", bus) as tcu:
        yield ecu, tcu


def _worker_tick(tick, ecu, tcu, ecu_tx, tcu_tx, ecu_rx, tcu_rx):
    """The RT worker's order within one tick."""
    ecu.send_due(tick, ecu_tx)
    tcu.receive_into(tcu_rx)
    tcu.send_due(tick, tcu_tx)
    ecu.receive_into(ecu_rx)


def test_bus_bit_identical_to_batch_link(pair):
    ecu, tcu = pair
    rng = np.random.default_rng(7)
    ecu_rx, tcu_rx = np.full(len(TCU_TX), -3.0), np.full(len(ECU_TX), -3.0)
    ecu_rx_b, tcu_rx_b = ecu_rx.copy(), tcu_rx.copy()
    changed = 0
    for tick in range(2000):
        ecu_tx, tcu_tx = _draw(rng, ECU_SPEC), _draw(rng, TCU_SPEC)
        before = tcu_rx.copy()
        ecu.send_due(tick, ecu_tx)
        tcu.receive_into(tcu_rx)
        can_link_step(tick, ecu_tx, tcu_rx_b, *ECU_SPEC)
        assert np.array_equal(tcu_rx, tcu_rx_b), f"TCU rx, tick {tick}: {tcu_rx} != {tcu_rx_b}"
        tcu.send_due(tick, tcu_tx)
        ecu.receive_into(ecu_rx)
        can_link_step(tick, tcu_tx, ecu_rx_b, *TCU_SPEC)
        assert np.array_equal(ecu_rx, ecu_rx_b), f"ECU rx, tick {tick}: {ecu_rx} != {ecu_rx_b}"
        changed += not np.array_equal(before, tcu_rx)
    assert changed >= 2 * 2000 // 40 - 2  # each ECU frame brought new values, not a held copy
    # quantisation and clamping really happened (the bus is not just passing floats through)
    assert not np.array_equal(tcu_rx, ecu_tx) and (tcu_rx >= ECU_SPEC.minimum).all()
    frames = 2 * 2000 // 40
    assert ecu.stats == tcu.stats == {"sent": frames, "received": frames, "errors": 0, "unknown": 0}


def test_frames_on_schedule_and_trace(pair):
    ecu, tcu = pair
    n_ticks = 400
    ecu_rx, tcu_rx = np.zeros(len(TCU_TX)), np.zeros(len(ECU_TX))
    due = {fid: [] for fid in ECU_FIDS + TCU_FIDS}  # batch model's due ticks per frame
    for tick in range(n_ticks):
        ecu_tx, tcu_tx = np.full(len(ECU_TX), tick * 0.5), np.full(len(TCU_TX), tick * 0.25)
        for tx, spec, fids in ((ecu_tx, ECU_SPEC, ECU_FIDS), (tcu_tx, TCU_SPEC, TCU_FIDS)):
            mask = can_link_step(tick, tx, np.zeros_like(tx), *spec)
            for m, fid in enumerate(fids):
                if (mask >> m) & 1:
                    due[fid].append(tick)
        _worker_tick(tick, ecu, tcu, ecu_tx, tcu_tx, ecu_rx, tcu_rx)

    for node, own, other in ((ecu, ECU_FIDS, TCU_FIDS), (tcu, TCU_FIDS, ECU_FIDS)):
        tr = node.trace
        assert tr.dtype == TRACE_DTYPE and (np.diff(tr["time_s"]) >= 0).all()
        tx, rx = tr[tr["direction"] == 1], tr[tr["direction"] == 0]
        assert len(tx) + len(rx) == len(tr) and (tr["dlc"] == 8).all()
        assert set(tx["frame_id"]) == set(own) and set(rx["frame_id"]) == set(other)
        for fid in own:
            ticks = tx["tick"][tx["frame_id"] == fid].tolist()
            assert len(ticks) == n_ticks // 40 and ticks == due[fid], hex(fid)
    # a received row carries the receiver's last send_due tick: the TCU receives before its own send_due
    et, tt = ecu.trace, tcu.trace
    for fid in TCU_FIDS:
        assert et["tick"][(et["direction"] == 0) & (et["frame_id"] == fid)].tolist() == due[fid]
    for fid in ECU_FIDS:
        assert tt["tick"][(tt["direction"] == 0) & (tt["frame_id"] == fid)].tolist() == [t - 1 for t in due[fid]]
    # what the TCU received is byte for byte what the ECU sent
    assert np.array_equal(tt[tt["direction"] == 0]["data"], et[et["direction"] == 1]["data"])


def test_trace_ring_keeps_newest():
    bus = BusConfig("virtual", _channel())
    with CanNode("ECU", bus, trace_capacity=5) as ecu:
        for tick in range(400):
            ecu.send_due(tick, np.full(len(ECU_TX), float(tick)))
        tr = ecu.trace
        assert len(tr) == 5 and ecu.stats["sent"] == 20
        assert (np.diff(tr["tick"]) > 0).all() and tr["tick"][-1] == max(ECU_SPEC.msg_phase) + 360


def test_stats_unknown_frames_and_echo_filter():
    chan = _channel()
    bus = BusConfig("virtual", chan)
    # receive_own_messages: the ECU sees its own frames back, as on udp_multicast; they must be ignored
    with (
        CanNode("ECU", BusConfig("virtual", chan, {"receive_own_messages": True})) as ecu,
        CanNode("TCU", bus) as tcu,
        can.Bus(interface="virtual", channel=chan) as raw,
    ):
        ecu_rx, tcu_rx = np.zeros(len(TCU_TX)), np.zeros(len(ECU_TX))
        for tick in range(80):
            _worker_tick(tick, ecu, tcu, np.ones(len(ECU_TX)), np.ones(len(TCU_TX)), ecu_rx, tcu_rx)
        expected = {"sent": 4, "received": 4, "errors": 0, "unknown": 0}
        assert ecu.stats == tcu.stats == expected
        assert (ecu.trace["direction"] == 1).sum() == 4  # no echo rows

        held_e, held_t = ecu_rx.copy(), tcu_rx.copy()
        raw.send(can.Message(arbitration_id=0x7FF, data=bytes(range(8)), is_extended_id=False))
        raw.send(can.Message(arbitration_id=0xA0, data=bytes(8), is_extended_id=True))  # not the DBC's 0xA0
        assert ecu.receive_into(ecu_rx) == 0 and tcu.receive_into(tcu_rx) == 0
        assert ecu.stats == tcu.stats == {**expected, "unknown": 2}
        assert np.array_equal(ecu_rx, held_e) and np.array_equal(tcu_rx, held_t)
        assert ecu.trace["frame_id"][-1] == 0xA0 and ecu.trace["direction"][-1] == 0

        raw.send(can.Message(arbitration_id=0xA0, data=b"\x01\x02", is_extended_id=False))  # too short
        assert ecu.receive_into(ecu_rx) == 0 and np.array_equal(ecu_rx, held_e)
        assert ecu.stats == {**expected, "unknown": 2, "errors": 1}

        # wait_for: returns on the frame, and on the timeout when nothing comes
        tcu.send_due(int(TCU_SPEC.msg_phase[0]), np.full(len(TCU_TX), 2.0))
        assert ecu.wait_for(1, 1.0, ecu_rx) == 1 and ecu_rx[TCU_TX.index("shift_phase")] == 2.0
        t0 = time.monotonic()
        assert ecu.wait_for(1, 0.05, ecu_rx) == 0 and 0.04 < time.monotonic() - t0 < 1.0


def test_bus_config_parse():
    assert BusConfig.parse("virtual") == BusConfig() == BusConfig("virtual", "til")
    assert BusConfig.parse(" virtual:chan ") == BusConfig("virtual", "chan")
    assert BusConfig.parse("udp_multicast") == BusConfig("udp_multicast", "239.74.163.2")
    assert BusConfig.parse("udp_multicast:239.74.163.2").channel == "239.74.163.2"
    assert BusConfig.parse("udp_multicast:ff15::1").channel == "ff15::1"  # IPv6: only the first ':' splits
    assert BusConfig.parse("socketcan:can0") == BusConfig("socketcan", "can0")
    assert BusConfig.parse("socketcan").channel is None  # python-can's own default/config
    assert BusConfig.parse(str(BusConfig("virtual", "x"))) == BusConfig("virtual", "x")
    for bad in ("", "nope", "Virtual", "nope:can0", ":can0", "virtual:", "virtual: x", "socketcan :can0"):
        with pytest.raises(ValueError, match="CAN bus"):
            BusConfig.parse(bad)


def test_bus_config_parse_any_interface_with_options():
    assert BusConfig.parse("pcan:PCAN_USBBUS1,bitrate=500000") == BusConfig("pcan", "PCAN_USBBUS1",
                                                                             {"bitrate": 500000})
    assert BusConfig.parse("socketcan:can0,bitrate=250000").options["bitrate"] == 250000
    cfg = BusConfig.parse("vector:0,app_name=CANalyzer,bitrate=500000,fd=true,sjw_abr=1.5")
    assert (cfg.interface, cfg.channel) == ("vector", "0")
    assert cfg.options == {"app_name": "CANalyzer", "bitrate": 500000, "fd": True, "sjw_abr": 1.5}
    assert BusConfig.parse("kvaser:0").options == {}
    assert BusConfig.parse("udp_multicast,port=43000") == BusConfig("udp_multicast", "239.74.163.2", {"port": 43000})
    for text in ("pcan:PCAN_USBBUS1,bitrate=500000", "udp_multicast:ff15::1,port=43000", "socketcan:can0"):
        assert str(BusConfig.parse(text)) == text  # what the summary and logs show reads back the same
    # every interface python-can has (its entry-point plugins included) parses by name
    for name in can.VALID_INTERFACES:
        assert BusConfig.parse(f"{name}:0").interface == name


def test_bus_config_parse_errors_are_clear():
    with pytest.raises(ValueError, match=r"unknown interface 'pcan_usb' \(python-can knows: .*pcan.*socketcan"):
        BusConfig.parse("pcan_usb:PCAN_USBBUS1")
    for bad, why in (("pcan:X,bitrate", "key=value"), ("pcan:X,=5", "key=value"), ("pcan:X,bit rate=5", "key=value"),
                     ("pcan:X,bitrate=", "key=value"), ("pcan:X,channel=Y", "given twice"),
                     ("pcan:X,bitrate=1,bitrate=2", "given twice"), ("pcan:X,bitrate=500k", "positive integer"),
                     ("pcan:X,bitrate=-1", "positive integer"), ("pcan:X,bitrate=5e5", "positive integer")):
        with pytest.raises(ValueError, match=why):
            BusConfig.parse(bad)


def test_worker_cli_rejects_unknown_interface(capsys):
    from rt_worker import cli

    assert cli.main(["worker", "--scenario", "ftp75", "--clock", "batch", "--can", "can0"]) == cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "unknown interface 'can0'" in err and "socketcan" in err and "Traceback" not in err


def test_open_errors_are_clear():
    with pytest.raises(RuntimeError, match=r"cannot open CAN bus nope:x for ECU"):
        CanNode("ECU", BusConfig("nope", "x"))
    # 1.2.3.4 is no multicast group: the message says what udp_multicast needs
    with pytest.raises(RuntimeError, match=r"udp_multicast:1\.2\.3\.4.*ip link set lo multicast on"):
        CanNode("TCU", BusConfig("udp_multicast", "1.2.3.4", {"port": random.randint(40000, 60000)}))
    with pytest.raises(ValueError, match="'ECU' or 'TCU'"):
        CanNode("BCM", BusConfig("virtual", _channel()))


def test_bus_error_is_counted_not_raised():
    node = CanNode("ECU", BusConfig("virtual", _channel()))
    node.close()
    phase = int(ECU_SPEC.msg_phase[0])
    assert node.send_due(phase, np.zeros(len(ECU_TX))) == 0  # closed bus: CanOperationError inside
    assert node.send_due(phase + 1, np.zeros(len(ECU_TX))) == 0  # nothing due: no send, no error
    assert node.receive_into(np.zeros(len(TCU_TX))) == 0
    assert node.stats == {"sent": 0, "received": 0, "errors": 2, "unknown": 0}
    node.close()  # twice is fine


# ---- across processes: udp_multicast --------------------------------------------------------------

_ECHO_TCU = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from rt_worker.model.can_link import ECU_TX, TCU_TX
    from rt_worker.worker.can_bus import BusConfig, CanNode

    rx, tx = np.zeros(len(ECU_TX)), np.zeros(len(TCU_TX))
    # the TCU answers with values derived from what it received (identity maps, so exact on the wire)
    echo = [(TCU_TX.index(t), ECU_TX.index(e)) for t, e in (("turbine_speed_rpm", "engine_speed_rpm"),
            ("gear_actual", "gear_request"), ("torque_reduction_limit_nm", "torque_cut_applied_nm"))]
    with CanNode("TCU", BusConfig.parse(sys.argv[1])) as node:  # the bus as `til worker --can` gives it
        print("ready", flush=True)
        t0 = last = time.monotonic()
        tick = 0
        while time.monotonic() - last < 5.0 and time.monotonic() - t0 < 30.0:  # safety net: test ends us
            if node.wait_for(1, 0.0005, rx):
                last = time.monotonic()
            for t, e in echo:
                tx[t] = rx[e]
            now = int((time.monotonic() - t0) / 250e-6)  # its own 4 kHz ticks, by the wall clock
            for t in range(tick, now + 1):
                node.send_due(t, tx)
            tick = now + 1
    """
)


def _multicast_works(port: int) -> str | None:
    """None when a frame goes round over udp_multicast here, else why not."""
    try:
        with (
            can.Bus(interface="udp_multicast", channel="239.74.163.2", port=port) as a,
            can.Bus(interface="udp_multicast", channel="239.74.163.2", port=port) as b,
        ):
            a.send(can.Message(arbitration_id=0x7FF, data=b"\x01", is_extended_id=False))
            return None if b.recv(timeout=1.0) is not None else "a frame sent over udp_multicast never arrived"
    except Exception as e:  # what python-can raises here varies (CanInitializationError, OSError, ...)
        return f"udp_multicast: {e!r}"


@pytest.fixture(scope="module")
def multicast_port():
    if importlib.util.find_spec("msgpack") is None:
        pytest.skip("udp_multicast needs msgpack (python-can[multicast]), which is not installed")
    port = random.randint(40000, 60000)  # not python-can's default: other sessions on this host may use it
    why = _multicast_works(port)
    if why is not None:
        subprocess.run(["ip", "link", "set", "lo", "multicast", "on"], capture_output=True, check=False)
        why = _multicast_works(port)
    if why is not None:
        pytest.skip(f"multicast on this machine does not work even after `ip link set lo multicast on`: {why}")
    return port


def test_udp_multicast_echo_across_processes(multicast_port):
    proc = subprocess.Popen(
        [sys.executable, "-c", _ECHO_TCU, f"udp_multicast,port={multicast_port}"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
        # (ECU signal, TCU signal it is echoed into): what comes back is the ECU value quantised twice
        pairs = {
            "speed": (ECU_TX.index("engine_speed_rpm"), TCU_TX.index("turbine_speed_rpm")),
            "gear": (ECU_TX.index("gear_request"), TCU_TX.index("gear_actual")),
            "cut": (ECU_TX.index("torque_cut_applied_nm"), TCU_TX.index("torque_reduction_limit_nm")),
        }

        def echoed(key, v):
            i, j = pairs[key]
            v = quantize(v, ECU_SPEC.factor[i], ECU_SPEC.offset[i], ECU_SPEC.minimum[i], ECU_SPEC.maximum[i])
            return quantize(v, TCU_SPEC.factor[j], TCU_SPEC.offset[j], TCU_SPEC.minimum[j], TCU_SPEC.maximum[j])

        def values(step):
            return {"speed": 1000.0 + 250.0 * step, "gear": float(step % 6 + 1), "cut": 12.5 * step}

        ecu_tx, ecu_rx = np.zeros(len(ECU_TX)), np.zeros(len(TCU_TX))
        sent = {k: {0.0} for k in pairs}  # 0 = before the TCU heard anything
        final = {k: echoed(k, v) for k, v in values(399 // 80).items()}
        seen = set()
        with CanNode("ECU", BusConfig.parse(f"udp_multicast:239.74.163.2,port={multicast_port}")) as ecu:
            t0 = time.monotonic()
            for tick in range(8000):  # 2 s at most; values change for 400 ticks, then hold until echoed
                step_values = values(min(tick, 399) // 80)
                for k, (i, _) in pairs.items():
                    ecu_tx[i] = step_values[k]
                while time.monotonic() < t0 + tick * 250e-6:  # pace to the 4 kHz wall clock
                    time.sleep(50e-6)
                if ecu.send_due(tick, ecu_tx):
                    for k, v in step_values.items():
                        sent[k].add(echoed(k, v))
                ecu.receive_into(ecu_rx)
                got = {k: ecu_rx[j] for k, (_, j) in pairs.items()}
                # every value coming back is derived from one the ECU sent before
                assert all(got[k] in sent[k] for k in pairs), (tick, got, sent)
                seen.add(got["speed"])
                if tick >= 400 and got == final:
                    break
            stats = ecu.stats
        assert got == final, (got, final)
        assert len(seen - {0.0}) >= 3  # the echo followed the changes, not only the last value
        assert stats["errors"] == 0 and stats["sent"] >= 20 and stats["received"] >= 10, stats
    finally:
        proc.terminate()
        proc.wait(timeout=5)
