"""The MCAP run archive: exact round trip at each topic's rate, gaps, events, CAN, independent readers."""

import json
import re
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from backend.services import archive
from rt_worker.signals import CH, N_CHANNELS, TRACE_DTYPE, as_records
from rt_worker.worker.can_bus import TRACE_DTYPE as CAN_DTYPE

RERUN = Path(sys.executable).with_name("rerun")
DISCRETE = ("selector", "gear", "gear_request", "shift_phase", "lockup_state", "torque_reduction_request",
            "tire_mode_left", "tire_mode_right", "misfire_cylinder")



# the rates these tests were written for, pinned so that a change of the product's defaults does not change
# what they check (the defaults themselves are checked to name every topic)
TEST_RATES_HZ = {"input_dyno": 4000, "input_dyno_command": 1000, "engine": 1000, "output_dyno": 1000,
                 "transmission": 1000, "wheels": 1000, "vehicle": 100, "road": 100, "driver": 100}


@pytest.fixture(autouse=True)
def _pinned_rates(monkeypatch):
    monkeypatch.setattr(archive, "DEFAULT_RATES_HZ", TEST_RATES_HZ)


def synth_rows(n_ticks=4000, tick0=1, seed=0):
    """Worker-like rows: time_s = tick * 250e-6, smooth signals + noise, a ~2 kHz torque pulse, states."""
    rng = np.random.default_rng(seed)
    tick = np.arange(tick0, tick0 + n_ticks, dtype=np.int64)
    t = tick * 250e-6
    rows = np.empty((n_ticks, N_CHANNELS))
    for j in range(1, N_CHANNELS):
        rows[:, j] = 10.0 * j + j * np.sin(2 * np.pi * (0.3 + 0.07 * j) * t) + 0.01 * rng.standard_normal(n_ticks)
    pulse = 40.0 * (np.sin(2 * np.pi * 1900.0 * t) > 0.5)
    rows[:, CH.input_torque_airgap_nm] += pulse
    rows[:, CH.input_shaft_torque_nm] += 0.6 * pulse
    for name in DISCRETE:
        rows[:, getattr(CH, name)] = np.floor(3 * (1 + np.sin(2 * np.pi * 0.7 * t)))
    rows[::7, CH.schedule_speed_kmh] = np.nan  # no cycle: NaN must survive bit for bit
    rows[:, CH.time_s] = t
    return rows


def write(path, rows, block=100, seqs=None, **kw):
    with archive.ArchiveWriter(path, {"scenario": "synthetic", "run_id": "r1"}, **kw) as w:
        for i, k in enumerate(range(0, len(rows), block)):
            w.write_block(i if seqs is None else seqs[i], rows[k:k + block])
        stats = w.stats
    return stats


def expected(rows, topic, rate):
    ticks = np.rint(rows[:, CH.time_s] / 250e-6).astype(np.int64)
    keep = ticks % (4000 // rate) == 0
    return rows[keep][:, [CH.time_s, *archive._COLUMNS[topic]]]


def as_matrix(rec):
    return np.stack([rec[n] for n in rec.dtype.names], axis=1)


def bits_equal(a, b):
    return a.shape == b.shape and np.array_equal(a.view(np.uint64), b.view(np.uint64))


def test_round_trip_is_exact_at_each_topic_rate(tmp_path):
    rows = synth_rows(4000)
    rates = {"input_dyno": 2000, "input_dyno_command": 1000, "engine": 1000, "output_dyno": 1000,
             "transmission": 1000, "wheels": 1000, "vehicle": 100, "road": 10, "driver": 100}
    stats = write(tmp_path / "a.mcap", rows, rates_hz=rates)
    got = archive.read_topics(tmp_path / "a.mcap")
    assert set(got) == set(archive.TOPICS) and "clock" not in got
    counts = {t: len(a) for t, a in got.items()}
    # ticks 1..4000: multiples of 2 (2000 Hz), 4 (1 kHz), 40 (100 Hz), 400 (10 Hz)
    assert counts == {"input_dyno": 2000, "input_dyno_command": 1000, "engine": 1000, "output_dyno": 1000,
                      "transmission": 1000, "wheels": 1000, "vehicle": 100, "road": 10, "driver": 100}
    # above 1 kHz a topic is whole in blocks, beside a PLOT_HZ sample channel for plots
    plot = 4000 // (4000 // archive.PLOT_HZ)
    assert stats["samples"] == {**counts, "input_dyno_blocks": 2000, "input_dyno": plot}
    assert stats["blocks"] == 40 and stats["gaps"] == 0
    # one message per sample; the blocks one per block
    assert stats["messages"] == {**counts, "input_dyno_blocks": 40, "input_dyno": plot}
    for topic, a in got.items():
        assert a.dtype.names == ("time_s", *(s.name for s in archive.TOPIC_SIGNALS[topic]))
        assert bits_equal(as_matrix(a), expected(rows, topic, rates[topic])), topic


def test_time_is_tick_times_250us_bit_for_bit(tmp_path):
    rows = synth_rows(4000, tick0=7_000_000)  # near the end of an FTP-75
    tick = np.arange(7_000_000, 7_004_000)
    # the test means something: a float division would differ from tick * 250e-6 on some ticks
    assert np.any(tick / 4000 != tick * 250e-6) and np.any(tick * 250_000 / 1e9 != tick * 250e-6)
    write(tmp_path / "t.mcap", as_records(rows), start_time_ns=1_700_000_000_123_456_789)  # structured input
    got = archive.read_topics(tmp_path / "t.mcap", topics=["input_dyno", "/til/engine"])
    assert set(got) == {"input_dyno", "engine"} and set(archive.read_topics(tmp_path / "t.mcap", "road")) == {"road"}
    assert bits_equal(got["input_dyno"]["time_s"], rows[:, CH.time_s])
    assert bits_equal(got["engine"]["time_s"], rows[tick % 4 == 0, CH.time_s])


def test_log_times_channels_and_schemas_for_other_readers(tmp_path):
    rows = synth_rows(2000)
    start = 1_700_000_000_000_000_000
    stats = write(tmp_path / "m.mcap", rows, start_time_ns=start)
    counts, lts = {}, {}
    with open(tmp_path / "m.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for schema, channel, msg in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            lts.setdefault(channel.topic, []).append((msg.log_time, msg.publish_time, msg.sequence))
            assert channel.message_encoding == "cdr" and schema.encoding == "ros2msg"
            assert msg.data[:4] == b"\x00\x01\x00\x00"
            if channel.topic == "/til/road" and msg.sequence == 0:
                # ticks 1..2000 at 100 Hz: the first sample at tick 40. CDR by hand: int64 tick, float64 time_s,
                # then one float64 per channel, all 8-aligned after the 4-byte header: no padding
                tick, time_s, grade, mu_left = struct.unpack_from("<q3d", msg.data, 4)
                assert (tick, time_s) == (40, rows[39, CH.time_s])
                assert (grade, mu_left) == tuple(rows[39, [CH.grade_pct, CH.mu_left]])
                assert len(msg.data) == 4 + 8 * (2 + len(archive.TOPIC_SIGNALS["road"]))
            if channel.topic == "/til/input_dyno_blocks" and msg.sequence == 0:
                # the 4 kHz blocks: int64 first_tick, int32 decimation, then per field a uint32 length and its
                # float64s, 8-aligned after the header
                first, dec, n, a, b = struct.unpack_from("<qiI2d", msg.data, 4)
                assert (first, dec, n) == (1, 1, 100)
                assert (a, b) == tuple(rows[:2, CH.input_torque_airgap_nm])
                assert len(msg.data) == 4 + 12 + (4 + 800) + 2 * (8 + 800)  # 4 bytes of padding before fields 2, 3
    assert counts == {archive.topic_path(t): n for t, n in stats["messages"].items()}
    eng = np.array(lts["/til/engine"])
    assert np.array_equal(eng[:, 0], start + np.arange(4, 2001, 4) * 250_000)  # each sample's tick
    assert np.array_equal(eng[:, 0], eng[:, 1]) and np.array_equal(eng[:, 2], np.arange(len(eng)))
    schemas = {s.name: s for s in summary.schemas.values()}
    text = schemas["til_msgs/msg/InputDyno"].data.decode()
    assert "float64 input_torque_airgap_nm  # [N m] air-gap torque incl. the pulse" in text
    text = schemas["til_msgs/msg/InputDynoBlock"].data.decode()
    assert "float64[] input_torque_airgap_nm  # [N m] air-gap torque incl. the pulse" in text
    assert {c.topic: c.metadata.get("rate_hz") for c in summary.channels.values()}["/til/vehicle"] == "100"
    # ROS 2 field names (what Foxglove's ros2msg parser accepts): lowercase, letter first, no "__", no "_" last
    for topic in archive.TOPICS:
        for sig in archive.TOPIC_SIGNALS[topic]:
            assert re.fullmatch(r"[a-z](?:[a-z0-9]|_(?!_))*(?<!_)", sig.name), sig.name


def test_gap_and_stale_blocks_become_events(tmp_path):
    rows = synth_rows(1000)
    path = tmp_path / "g.mcap"
    with archive.ArchiveWriter(path, {}) as w:
        w.write_block(5, rows[0:100])
        w.write_block(6, rows[100:200])
        w.write_block(9, rows[200:300])  # 7 and 8 dropped
        w.write_block(9, rows[200:300])  # duplicate: skipped
        w.write_block(3, rows[300:400])  # stale: skipped
        w.write_block(10, rows[300:400])
        assert w.stats["gaps"] == 1 and w.stats["missing_blocks"] == 2 and w.stats["skipped_blocks"] == 2
    ev = archive.read_events(path)
    gap = [e for e in ev if e["type"] == "gap"]
    assert gap == [{"type": "gap", "expected_seq": 7, "got_seq": 9, "missing_blocks": 2,
                    "sim_time_s": rows[200, CH.time_s]}]
    assert [e["got_seq"] for e in ev if e["type"] == "skipped_block"] == [9, 3]
    got = archive.read_topics(path, ["input_dyno"])["input_dyno"]
    assert bits_equal(got["time_s"], rows[:400, CH.time_s])  # nothing duplicated


def test_first_seq_sets_the_expectation(tmp_path):
    with archive.ArchiveWriter(tmp_path / "f.mcap", {}, first_seq=0) as w:
        w.write_block(2, synth_rows(100))
    assert archive.read_events(tmp_path / "f.mcap")[0]["missing_blocks"] == 2


def test_events_round_trip_odd_content_and_monotonic_log_times(tmp_path):
    path = tmp_path / "e.mcap"

    class Odd:
        def __str__(self):
            return "odd"

    class Broken:
        def __str__(self):
            raise RuntimeError("no")

    with archive.ArchiveWriter(path, {}, start_time_ns=1000) as w:
        w.write_event({"type": "state", "from": "idle", "to": "running", "reason": "start", "sim_time_s": 2.0,
                       "wall_time": 1.7e9})
        w.write_event({"type": "alarm", "sim_time_s": np.float64(1.0), "value": np.float32(0.5),
                       "limits": np.array([1, 2]), "bad": float("nan"), "obj": Odd(), 3: {1, 2}})
        w.write_event({"type": "operator", "user": "ada", "sim_time_s": None})
        w.write_event({"type": "summary"})
        w.write_event({"sim_time_s": 5.0, "no": "type"})
        w.write_event("not a dict")
        w.write_event({"type": "error", "what": Broken()})
    ev = archive.read_events(path)
    assert ev[0] == {"type": "state", "from": "idle", "to": "running", "reason": "start", "sim_time_s": 2.0,
                     "wall_time": 1.7e9}
    assert ev[1] == {"type": "alarm", "sim_time_s": 1.0, "value": 0.5, "limits": [1, 2], "bad": "nan", "obj": "odd",
                     "3": [1, 2]}
    assert ev[2]["user"] == "ada" and ev[3] == {"type": "summary"}
    assert ev[4]["type"] == "unknown" and ev[5] == {"type": "unknown", "value": "not a dict"}
    assert ev[6] == {"type": "error", "what": "<unprintable Broken>"}
    with open(path, "rb") as f:
        lts = [m.log_time for _, _, m in make_reader(f).iter_messages(topics=["/til/events"], log_time_order=False)]
    # 2 s; 1 s clamped to 2 s; no time -> last; last; 5 s; last
    assert lts == [1000 + 2_000_000_000] * 4 + [1000 + 5_000_000_000] * 3


def test_can_frames_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    frames = np.zeros(200, CAN_DTYPE)
    frames["time_s"] = 12345.0  # wall clock: not stored
    frames["tick"] = np.sort(rng.integers(0, 10**7, 200))
    frames["direction"] = rng.integers(0, 2, 200)
    frames["frame_id"] = rng.integers(0, 2**29, 200)
    frames["dlc"] = rng.integers(0, 9, 200)
    frames["data"] = rng.integers(0, 256, (200, 8))
    path = tmp_path / "c.mcap"
    with archive.ArchiveWriter(path, {}) as w:
        w.write_can(frames[:120])
        w.write_can(frames[120:])
        assert w.stats["can_frames"] == 200
    got = archive.read_can(path)
    assert got.dtype == CAN_DTYPE
    for f in ("tick", "direction", "frame_id", "dlc", "data"):
        assert np.array_equal(got[f], frames[f]), f
    assert bits_equal(got["time_s"], frames["tick"] * 250e-6)
    # the CDR layout by hand ("<" = no implicit padding): after the header tick@0 frame_id@8 direction@12
    # dlc@13 data@14, each primitive aligned to its own size from byte 4, as a ROS 2 decoder reads it
    with open(path, "rb") as f:
        msg = next(m for _, _, m in make_reader(f).iter_messages(topics=["/til/can"]))
    hdr, tick, frame_id, direction, dlc, data = struct.unpack("<4sqIBB8s", msg.data)
    assert (hdr, tick, frame_id, direction, dlc) == (b"\x00\x01\x00\x00", frames["tick"][0], frames["frame_id"][0],
                                                     frames["direction"][0], frames["dlc"][0])
    assert data == frames["data"][0].tobytes() and msg.log_time == frames["tick"][0] * 250_000
    with pytest.raises(ValueError, match="CAN frames"):
        archive.ArchiveWriter(tmp_path / "x.mcap", {}).write_can(np.zeros(3))


def test_metadata_summary_and_idempotent_close(tmp_path):
    path = tmp_path / "md.mcap"
    w = archive.ArchiveWriter(path, {"scenario": "ftp75", "parameter_set_sha256": "ab12", "users": "ada,bob"},
                              start_time_ns=42)
    w.write_block(0, synth_rows(100))
    w.close(summary={"shifts": 3, "max_slip": np.float64(0.25)}, end_state="completed")
    w.close(summary={"ignored": True})
    md = archive.read_metadata(path)
    run = md["til.run"]
    assert run["scenario"] == "ftp75" and run["users"] == "ada,bob" and run["start_time_ns"] == "42"
    assert json.loads(run["rates_hz"]) == archive.DEFAULT_RATES_HZ
    assert json.loads(md["til.summary"]["summary"]) == {"shifts": 3, "max_slip": 0.25}
    assert md["til.summary"]["end_state"] == "completed"
    assert json.loads(md["til.summary"]["stats"])["blocks"] == 1
    with pytest.raises(ValueError, match="closed"):
        w.write_block(1, synth_rows(100))


def test_rerun_mcap_check_passes(tmp_path):
    path = tmp_path / "r.mcap"
    rows = synth_rows(4000)
    with archive.ArchiveWriter(path, {}, chunk_size=64 * 1024) as w:  # several chunks
        for k in range(0, 4000, 100):
            w.write_block(k // 100, rows[k:k + 100])
            w.write_event({"type": "timing", "sim_time_s": rows[k, CH.time_s]})
        frames = np.zeros(100, CAN_DTYPE)
        frames["tick"] = np.arange(0, 4000, 40)
        w.write_can(frames)
    out = subprocess.run([str(RERUN), "mcap", "check", str(path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    # rerun exits 0 even for problems: read its table, one status line per checked topic
    table = [ln.split() for ln in out.stdout.splitlines() if ln.split()[:1] in (["ok"], ["PROBLEM"])]
    # every trace topic, the input_dyno blocks beside its plot channel, CAN and events
    assert "PROBLEM" not in out.stdout and len(table) == len(archive.TOPICS) + 3, out.stdout
    assert all(r[0] == "ok" and r[-1] == "—" for r in table), out.stdout


def test_unclosed_file_is_readable_up_to_its_last_chunk(tmp_path):
    path = tmp_path / "crash.mcap"
    rows = synth_rows(8000)
    w = archive.ArchiveWriter(path, {"scenario": "crash"}, chunk_size=32 * 1024)
    try:
        for k in range(0, 8000, 100):
            w.write_block(k // 100, rows[k:k + 100])
        w.write_event({"type": "error", "sim_time_s": 0.5})
        w.flush()  # as far as the OS has it; no summary, no footer: a killed writer
        got = archive.read_topics(path)
        md = archive.read_metadata(path)
        assert md["til.run"]["scenario"] == "crash" and "til.summary" not in md
        n = len(got["input_dyno"])
        assert 0 < n <= 8000 and 0 < len(got["engine"]) < 2000  # the open chunk is lost, the rest is there
        assert bits_equal(as_matrix(got["input_dyno"]), expected(rows, "input_dyno", 4000)[:n])
        assert bits_equal(as_matrix(got["engine"]), expected(rows, "engine", 1000)[:len(got["engine"])])
        assert archive.topic_layout(path)["engine"][0] == 1000
        cut = tmp_path / "cut.mcap"
        data = path.read_bytes()
        cut.write_bytes(data[:-100])  # cut in the last message indexes: every chunk is still whole
        assert len(archive.read_topics(cut)["input_dyno"]) == n
        cut.write_bytes(data[:len(data) * 2 // 3])  # cut inside a chunk: that chunk and later ones are lost
        assert 0 < len(archive.read_topics(cut)["input_dyno"]) < n
    finally:
        w.close()
    assert len(archive.read_topics(path)["input_dyno"]) == 8000  # and once closed, all of it


@pytest.mark.parametrize("rates, match", [
    ({"engine": 3000}, "'engine'"), ({"engine": 4000 / 3}, "'engine'"), ({"wheels": 0}, "'wheels'"),
    ({"road": -100}, "'road'"), ({"driver": float("nan")}, "'driver'"), ({"vehicle": 8000}, "'vehicle'"),
    ({"vehicle": "fast"}, "'vehicle'"), ({"clock": 100}, "unknown topic 'clock'"), ({"pump": 100}, "'pump'"),
])
def test_bad_rates_raise(tmp_path, rates, match):
    with pytest.raises(ValueError, match=match):
        archive.ArchiveWriter(tmp_path / "b.mcap", {}, rates_hz=rates)


@pytest.mark.parametrize("block, match", [
    (np.zeros((10, N_CHANNELS - 1)), r"\(10, 43\)"), (np.zeros((10, N_CHANNELS), np.float32), "float32"),
    (np.zeros(N_CHANNELS), r"\(44,\)"), ([[0.0] * N_CHANNELS], "list"),
    (np.zeros(3, [("time_s", "f8")]), "TRACE_DTYPE"), (np.full((2, N_CHANNELS), np.nan), "time_s"),
    (as_records(np.full((2, N_CHANNELS), -1.0)), "time_s"),
])
def test_bad_blocks_raise_saying_what_is_wrong(tmp_path, block, match):
    with archive.ArchiveWriter(tmp_path / "b.mcap", {}) as w:
        with pytest.raises(ValueError, match=match):
            w.write_block(0, block)
        w.write_block(0, np.zeros(0, TRACE_DTYPE))  # an empty block is fine


def test_not_an_archive(tmp_path):
    (tmp_path / "junk.mcap").write_bytes(b"hello, not mcap at all")
    with pytest.raises(archive.NotAnArchiveError):
        archive.read_topics(tmp_path / "junk.mcap")
    from mcap.writer import Writer
    with open(tmp_path / "other.mcap", "wb") as f:
        wr = Writer(f)
        wr.start()
        wr.finish()
    with pytest.raises(archive.NotAnArchiveError, match="til.run"):
        archive.read_metadata(tmp_path / "other.mcap")
    with pytest.raises(ValueError, match="unknown topics"):
        write(tmp_path / "ok.mcap", synth_rows(100))
        archive.read_topics(tmp_path / "ok.mcap", ["clock"])


def test_short_block_off_every_grid_and_empty_topics(tmp_path):
    path = tmp_path / "s.mcap"
    with archive.ArchiveWriter(path, {}, rates_hz={t: 100 for t in archive.TOPICS}) as w:
        w.write_block(0, synth_rows(10))  # ticks 1..10: no topic samples at 100 Hz
        assert sum(w.stats["messages"].values()) == 0 and w.stats["rows"] == 10
    got = archive.read_topics(path)
    assert set(got) == set(archive.TOPICS) and all(len(a) == 0 for a in got.values())
    assert got["engine"].dtype.names == ("time_s", "engine_speed_rpm", "engine_torque_mean_nm", "torque_cut_nm",
                                         "misfire_cylinder")


def test_rate_presets_are_valid():
    for preset in (archive.DEFAULT_RATES_HZ, archive.COMPACT_RATES_HZ):
        assert set(preset) == set(archive.TOPICS) and archive._resolve_rates(preset) == preset
