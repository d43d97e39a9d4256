"""`til sim --out FILE.mcap`: the batch run through the worker's loop, archived in the backend's format."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cantools
import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from backend.services import archive
from backend.services.record import record
from rt_worker import scenario, sim
from rt_worker.model import can_link
from rt_worker.worker import can_bus


def test_sim_out_archives_the_same_run_as_til_sim(tmp_path):
    sc = scenario.load("shift-quality")
    summary, result = record(sc, tmp_path / "sq.mcap", duration_s=3.0, rrd_path=tmp_path / "sq.rrd")
    ref = sim.simulate(sc, duration_s=3.0)
    for key in ("distance_km", "shifts", "gears_used", "max_slip", "energy_balance_error"):
        assert summary[key] == ref.summary[key], key
    got = archive.read_topics(tmp_path / "sq.mcap")
    # til sim's recording and the archive's 4 kHz topic agree sample for sample at every recorded time
    fast = got["input_dyno"]
    common, i_ref, i_got = np.intersect1d(ref.trace["time_s"], fast["time_s"], return_indices=True)
    assert len(common) == len(ref.trace)
    for name in ("input_torque_airgap_nm", "input_shaft_torque_nm", "crank_angle_rad"):
        np.testing.assert_array_equal(fast[name][i_got], ref.trace[name][i_ref])
    assert len(got["input_dyno"]) == summary["timing"]["ticks"]  # every tick, teardown included
    meta = archive.read_metadata(tmp_path / "sq.mcap")
    assert meta["til.run"]["scenario_name"] == "shift-quality" and "til.summary" in meta
    # the scenario's own archive rates over the defaults (shift quality wants 1 kHz half-shaft torques)
    assert json.loads(meta["til.run"]["rates_hz"])["output_dyno"] == sc.recording.archive_hz["output_dyno"] == 1000
    assert len(got["output_dyno"]) == summary["timing"]["ticks"] // 4
    assert [e["to"] for e in archive.read_events(tmp_path / "sq.mcap") if e["type"] == "state"][-1] == "finished"
    assert (tmp_path / "sq.rrd").stat().st_size > 0
    assert not list(tmp_path.glob("*.partial"))


def test_sim_out_needs_an_mcap_name(tmp_path):
    p = subprocess.run([sys.executable, "-m", "til_cli", "sim", "coastdown", "--out", str(tmp_path / "x.txt")],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "MCAP" in p.stderr
    assert not (tmp_path / "x.txt").exists()


_CDR = {"float64": ("<d", 8), "int64": ("<q", 8), "int32": ("<i", 4), "uint32": ("<I", 4), "uint8": ("<B", 1)}


def test_a_20_s_batch_archive_reads_per_sample_in_standard_tools_with_can_frames(tmp_path):
    """What Foxglove's Plot needs: every trace channel one message per sample at its documented rate, log times
    strictly rising, values equal to til sim's trace; the 4 kHz blocks beside; CAN frames of both nodes at the DBC
    periods, though the batch clock's link is the compiled model."""
    sc = scenario.load("shift-quality")
    path = tmp_path / "sq.mcap"
    summary, _ = record(sc, path, duration_s=20.0)
    ref = sim.simulate(sc, duration_s=20.0, record_rate_hz=4000)  # every tick
    ref_ticks = np.rint(ref.trace["time_s"] / 250e-6).astype(np.int64)
    ticks = summary["timing"]["ticks"]  # the run, its closing stop included
    start_ns = int(archive.read_metadata(path)["til.run"]["start_time_ns"])
    msgs: dict[str, list] = {}
    with open(path, "rb") as f:   # each message decoded by mcap_ros2's ros2msg/CDR decoder, as Foxglove does
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        cdr = [c.topic for c in reader.get_summary().channels.values() if c.message_encoding == "cdr"]
        for schema, channel, msg, dec in reader.iter_decoded_messages(topics=cdr, log_time_order=False):
            m = msgs.setdefault(channel.topic, [schema, channel, [], []])
            m[2].append(msg.log_time)
            m[3].append({k: getattr(dec, k) for k in dec.__slots__})
    layout = {c.topic: c.metadata for _, c, _, _ in msgs.values()}
    assert set(layout) == {archive.topic_path(t) for t in archive.TOPICS} | {"/til/input_dyno_blocks", "/til/can"}
    for topic, (_, channel, lts, decoded) in msgs.items():
        lts = np.array(lts)
        assert np.all(np.diff(lts) > 0), topic  # strictly monotonic per channel
        if topic == "/til/can":
            continue
        rate = int(channel.metadata["rate_hz"])
        if channel.metadata["layout"] == "batch":  # the blocks: sample i at first_tick + i * decimation
            names = [s.name for s in archive.TOPIC_SIGNALS["input_dyno"]]
            t = np.concatenate([m["first_tick"] + m["decimation"] * np.arange(len(m[names[0]])) for m in decoded])
            assert np.array_equal(lts, start_ns + t[::100] * 250_000)  # one message per 25 ms block
            cols = {n: np.concatenate([m[n] for m in decoded]) for n in names}
        else:
            t = np.array([m["tick"] for m in decoded])
            assert np.array_equal(lts, start_ns + t * 250_000)  # log time = the sample's time
            assert [m["time_s"] for m in decoded] == (t * 250e-6).tolist()
            cols = {s.name: np.array([m[s.name] for m in decoded]) for s in archive.TOPIC_SIGNALS[
                channel.metadata["topic"]]}
        assert abs(len(t) - ticks / 4000 * rate) <= 1, (topic, len(t), rate)
        assert np.array_equal(t, np.arange(4000 // rate, ticks + 1, 4000 // rate)), topic  # rows end their tick
        # values equal to til sim's trace up to the scenario's end (where til sim stops)
        common, i_ref, i_got = np.intersect1d(ref_ticks, t, return_indices=True)
        assert len(common) == np.count_nonzero(t <= ref_ticks[-1]) > 0, topic
        for name, v in cols.items():
            np.testing.assert_array_equal(v[i_got], ref.trace[name][i_ref], err_msg=f"{topic} {name}")
    # CAN: each node's frames at its DBC period and phase, over the whole run
    frames = {}
    for m in msgs["/til/can"][3]:
        frames.setdefault((m["frame_id"], m["direction"]), []).append(m["tick"])
    db = cantools.database.load_file(str(can_bus.DBC))
    ecu_spec, tcu_spec = can_link.load_can_link(can_bus.DBC)
    for names, spec, direction in ((can_link.ECU_TX, ecu_spec, can_bus.TX), (can_link.TCU_TX, tcu_spec, can_bus.RX)):
        for fid, period, phase in zip(can_link.message_frame_ids(db, names), spec.msg_period, spec.msg_phase,
                                      strict=True):
            got = np.array(frames[(fid, direction)])
            assert np.array_equal(got, np.arange(phase, ticks, period)), hex(fid)
    assert sum(map(len, frames.values())) == len(archive.read_can(path))
    out = subprocess.run([str(Path(sys.executable).with_name("rerun")), "mcap", "check", str(path)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "PROBLEM" not in out.stdout, out.stdout
