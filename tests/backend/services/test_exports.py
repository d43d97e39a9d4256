"""MF4 and CSV exports of a run archive read back exactly."""

import csv
import io
import json
import xml.etree.ElementTree as ET

import cantools
import numpy as np
import pytest
from asammdf import MDF
from asammdf.blocks import v4_constants as v4c

from backend.services import archive, exports, exports_mf4
from rt_worker.signals import CH, N_CHANNELS, NAMES, by_name
from rt_worker.worker.can_bus import DBC
from rt_worker.worker.can_bus import TRACE_DTYPE as CAN_DTYPE

# the rates these tests were written for, pinned so that a change of the product's defaults does not change
# what they check (the defaults themselves are checked to name every topic)
TEST_RATES_HZ = {"input_dyno": 4000, "input_dyno_command": 1000, "engine": 1000, "output_dyno": 1000,
                 "transmission": 1000, "wheels": 1000, "vehicle": 100, "road": 100, "driver": 100}


@pytest.fixture(autouse=True)
def _pinned_rates(monkeypatch):
    monkeypatch.setattr(archive, "DEFAULT_RATES_HZ", TEST_RATES_HZ)


def synth_rows(n_ticks):
    """Worker-like rows (as test_archive's, which importlib mode cannot import): time_s = tick * 250e-6."""
    rng = np.random.default_rng(3)
    t = np.arange(1, n_ticks + 1) * 250e-6
    rows = 10.0 * np.arange(N_CHANNELS) + np.sin(2 * np.pi * 0.4 * t)[:, None] + 0.01 * rng.standard_normal(
        (n_ticks, N_CHANNELS))
    rows[:, CH.input_torque_airgap_nm] += 40.0 * (np.sin(2 * np.pi * 1900.0 * t) > 0.5)
    rows[:, CH.gear] = np.floor(3 * (1 + np.sin(2 * np.pi * 0.7 * t)))
    rows[::7, CH.schedule_speed_kmh] = np.nan
    rows[:, CH.time_s] = t
    return rows


def bits_equal(a, b):
    return a.shape == b.shape and np.array_equal(a.view(np.uint64), b.view(np.uint64))


@pytest.fixture
def arch(tmp_path):
    """4000 ticks (1 s) at the default rates, blocks 10..14 dropped, plus events and CAN frames."""
    rows = synth_rows(4000)
    path = tmp_path / "run.mcap"
    meta = {"scenario": "synthetic", "run_id": "r7"}
    with archive.ArchiveWriter(path, meta, start_time_ns=1_700_000_000 * 10**9) as w:
        for i, k in enumerate(range(0, 4000, 100)):
            if not 10 <= i < 15:
                w.write_block(i, rows[k:k + 100])
        w.write_event({"type": "state", "from": "ready", "to": "running", "sim_time_s": 0.0})
        frames = np.zeros(50, CAN_DTYPE)
        frames["tick"] = np.arange(0, 4000, 80)
        frames["frame_id"] = 0xB0
        frames["direction"] = 1
        frames["dlc"] = 8
        frames["data"] = np.arange(400).reshape(50, 8) % 256
        w.write_can(frames)
        w.close(summary={"shifts": 2}, end_state="completed")
    kept = np.ones(4000, bool)
    kept[1000:1500] = False
    return path, rows, kept, frames


def test_mf4_reads_back_equal_to_the_archive(arch, tmp_path, monkeypatch):
    path, rows, kept, frames = arch
    monkeypatch.setattr(exports, "WINDOW_S", 0.1)  # many windows: MDF.append once, then .extend per window
    out = exports_mf4.export_mf4(path, tmp_path / "run.mf4")
    topics = archive.read_topics(path)
    with MDF(out) as mdf:
        assert mdf.version == "4.10"
        groups = {g.channel_group.acq_name: i for i, g in enumerate(mdf.groups)}
        assert set(groups) == {archive.topic_path(t) for t in archive.TOPICS} | {"CAN"}
        for topic, a in topics.items():
            gi = groups[archive.topic_path(topic)]
            for name in a.dtype.names[1:]:
                sig = mdf.get(name, group=gi, raw=True)  # raw: the numbers under a value-to-text table
                assert bits_equal(sig.samples, a[name]) and bits_equal(sig.timestamps, a["time_s"]), name
                assert sig.unit == by_name(name).unit and sig.comment == by_name(name).description
        # events: MDF event blocks at their log time, the event as JSON in the comment's TX (lossless)
        events = archive.read_events(path, with_times=True)
        assert [json.loads(ET.fromstring(e.comment).find("TX").text) for e in mdf.events] == [e for _, e in events]
        assert [e.value for e in mdf.events] == [t for t, _ in events]
        assert mdf.events[0].value == pytest.approx(rows[1500, CH.time_s])  # the gap event first, at its block
        assert mdf.events[1].name == "state: from=ready, to=running"
        assert [e.event_type for e in mdf.events] == [v4c.EVENT_TYPE_MARKER] * 2
        # CAN: the bus-logging CAN_DataFrame structure
        can = groups["CAN"]
        cg = mdf.groups[can].channel_group
        assert cg.flags & v4c.FLAG_CG_BUS_EVENT and cg.acq_source.bus_type == v4c.BUS_TYPE_CAN
        assert np.array_equal(mdf.get("CAN_DataFrame.ID", group=can).samples, frames["frame_id"])
        assert np.array_equal(mdf.get("CAN_DataFrame.DataBytes", group=can).samples, frames["data"])
        assert np.array_equal(mdf.get("CAN_DataFrame.Dir", group=can).samples, frames["direction"])
        assert bits_equal(mdf.get("CAN_DataFrame.DLC", group=can).timestamps, frames["tick"] * 250e-6)
        comment = ET.fromstring(mdf.header.comment)
        run = {e.get("name"): e.text for e in comment.find(".//tree[@name='til.run']")}
        assert run["scenario"] == "synthetic" and run["run_id"] == "r7"
        summary = {e.get("name"): e.text for e in comment.find(".//tree[@name='til.summary']")}
        assert json.loads(summary["summary"]) == {"shifts": 2} and summary["end_state"] == "completed"
        assert mdf.header.start_time.timestamp() == 1_700_000_000


# the trace channels a frame sent on tick k carries as the trace has them at tick k (the others, set in the
# model half of tick k, are in the row stamped at its end: pedal, torque cut, turbine speed)
SAME_TICK_AS_THE_FRAME = ("engine_speed_rpm", "gear_request", "selector", "gear", "shift_phase", "lockup_state",
                          "torque_reduction_request")


@pytest.fixture(scope="module")
def real_run(tmp_path_factory):
    """5.5 s of shift-quality on the stepped clock (its CAN frames go into the archive), archived at 4 kHz for
    every topic (a trace sample on every frame's tick): launch in 1st gear, the 1-2 upshift through every
    phase, exported to MF4."""
    from backend.services.record import ArchivePublisher
    from rt_worker import scenario
    from rt_worker.worker.runner import StateMachine, WorkerRun

    folder = tmp_path_factory.mktemp("real")
    path = folder / "run.mcap"
    writer = archive.ArchiveWriter(path, {"run_id": "real"}, {t: 4000 for t in archive.TOPICS},
                                   start_time_ns=1_700_000_000 * 10**9, first_seq=0)
    pub = ArchivePublisher(writer)
    run = WorkerRun(scenario.load("shift-quality"), "stepped", "inprocess", 5.5, publisher=pub,
                    machine=StateMachine(on_event=pub.publish_event))
    try:
        summary = run.run()
    finally:
        run.close()
    writer.close(summary, summary.get("state"))
    return path, exports_mf4.export_mf4(path, folder / "run.mf4")


def test_mf4_can_decoded_with_the_dbc_through_asammdf_equals_the_frames_and_the_trace(real_run):
    """The MF4 CAN decoded with the DBC through asammdf: ECU and TCU signals equal to the trace."""
    path, out = real_run
    db = cantools.database.load_file(str(DBC))
    frames = archive.read_can(path)
    trace = {n: a for a in archive.read_topics(path).values() for n in a.dtype.names[1:]}
    trace_name = {v: k for k, v in exports_mf4.DBC_SIGNAL.items()}
    compared = set()
    with MDF(out) as mdf, mdf.extract_bus_logging({"CAN": [(DBC, 0)]}) as decoded:
        for message in db.messages:  # both directions: the ECU's frames (Tx) and the TCU's (Rx)
            sent = frames[frames["frame_id"] == message.frame_id]
            assert len(sent) > 500, message.name  # 10 ms cyclic over 5.5 s
            values = [message.decode(bytes(d), decode_choices=False) for d in sent["data"]]
            texts = [message.decode(bytes(d)) for d in sent["data"]]
            for s in message.signals:
                got = decoded.get(s.name)  # physical values as the DBC scales them, or its VAL_ texts
                assert bits_equal(got.timestamps, sent["tick"] * 250e-6), s.name
                physical = got.samples
                if s.choices:  # (gear_actual raw 2: "1")
                    assert list(got.samples) == [str(v[s.name]).encode() for v in texts], s.name
                    physical = decoded.get(s.name, raw=True).samples.astype(float) * s.scale + s.offset
                assert np.array_equal(physical, [v[s.name] for v in values]), s.name
                name = trace_name.get(s.name, s.name)
                if name in SAME_TICK_AS_THE_FRAME:
                    a = trace[name]
                    t = got.timestamps[got.timestamps >= a["time_s"][0]]  # (a tick-0 frame: before the trace)
                    at = np.searchsorted(a["time_s"], t)
                    assert bits_equal(a["time_s"][at], t)  # a trace sample on every later frame's tick
                    err = np.abs(physical[-len(t):] - a[name][at])
                    assert err.max() <= s.scale / 2, s.name  # equal within the DBC's resolution
                    compared.add(name)
        assert set(SAME_TICK_AS_THE_FRAME) == compared
        assert set(decoded.get("gear_actual").samples) == {b"1", b"2"}  # the upshift is in it, every phase of it
        assert set(decoded.get("shift_phase").samples) == {b"none", b"fill", b"torque_phase", b"inertia_phase", b"end"}
        assert np.ptp(decoded.get("engine_speed_rpm").samples) > 500.0


def test_mf4_discrete_channels_read_back_as_the_dbcs_value_texts(real_run):
    path, out = real_run
    with MDF(out) as mdf:
        tables = {c.name for g in mdf.groups for c in g.channels if c.conversion is not None
                  and c.conversion.conversion_type == v4c.CONVERSION_TYPE_TABX}
        assert tables == {"gear", "gear_request", "selector", "shift_phase", "lockup_state"}
        for name, value, text in (("gear", 2.0, b"2"), ("gear", 1.0, b"1"), ("shift_phase", 3.0, b"inertia_phase"),
                                  ("shift_phase", 0.0, b"none"), ("selector", 3.0, b"D"),
                                  ("lockup_state", 0.0, b"open")):
            raw, shown = mdf.get(name, raw=True), mdf.get(name)
            assert (raw.samples == value).any(), (name, value)
            assert set(shown.samples[raw.samples == value]) == {text}, (name, value)
        # the physical values (raw * factor + offset), not the DBC's raw ones: gear -1 R, 0 N (raw 0 R, 1 N)
        gear = mdf.get("gear", raw=True).conversion
        assert list(gear.convert(np.array([-1.0, 0.0, 6.0]))) == [b"R", b"N", b"6"]
        lockup = mdf.get("lockup_state", raw=True).conversion
        assert list(lockup.convert(np.array([1.0, 2.0]))) == [b"slipping", b"locked"]


def read_csv(text):
    lines = list(csv.reader(io.StringIO(text)))
    return lines[0], lines[1:]


def test_csv_interpolates_continuous_channels_holds_discrete_ones_and_is_empty_only_in_a_gap(arch):
    path, rows, kept, _ = arch
    buf = io.StringIO()
    cols = ["engine_speed_rpm", "vehicle_speed_kmh", "input_torque_airgap_nm", "schedule_speed_kmh", "gear"]
    n = exports.export_csv(path, buf, channels=cols)
    header, body = read_csv(buf.getvalue())
    assert header == ["time_s", *cols]
    assert n == len(body) == 4000  # default: 4 kHz (input_dyno), ticks 1..4000, gap rows included
    ticks = np.arange(1, 4001)
    assert [float(r[0]) for r in body] == (ticks * 250e-6).tolist()  # exact, not approx
    for j, name in enumerate(cols, start=1):
        rate = archive.DEFAULT_RATES_HZ[by_name(name).topic]
        sampled = kept & (ticks % (4000 // rate) == 0)
        k = ticks[sampled]
        gap = (ticks > k[k < 1001].max()) & (ticks < k[k > 1500].min())  # ticks 1001..1500 dropped
        assert [r[j] == "" for r in body] == gap.tolist(), name  # empty inside the gap only
        got = np.array([float(r[j]) if r[j] else np.nan for r in body])
        trace = rows[:, getattr(CH, name)]
        assert bits_equal(got[sampled], trace[sampled]), name  # at a sample's tick: its exact value
        between = ~sampled & ~gap
        if name == "gear":  # discrete: the earlier sample's value (ticks 1..3: the first's, at 4), never a blend
            held = trace[sampled][np.maximum(np.searchsorted(k, ticks[between], side="right") - 1, 0)]
            assert bits_equal(got[between], held) and set(got[between]) <= set(trace[sampled])
        elif name != "schedule_speed_kmh":  # (NaN every 7th tick: a NaN neighbour gives NaN)
            expect = np.interp(ticks[between], k, trace[sampled])
            assert np.allclose(got[between], expect, rtol=0, atol=1e-9), name
            assert np.abs(got[between] - trace[between]).max(initial=0) < 0.08, name  # the 4 kHz trace: noise 0.01
    assert "nan" in {r[4] for r in body}


def test_csv_holds_a_slow_topics_nearest_sample_at_the_runs_start(arch):
    path, rows, _, _ = arch
    buf = io.StringIO()
    exports.export_csv(path, buf, rate_hz=4000, channels=["input_shaft_torque_nm", "grade_pct"])
    _, body = read_csv(buf.getvalue())
    grade = [r[2] for r in body]
    # road at 100 Hz: its first sample at tick 40; the grid starts at tick 1 (input_dyno's first)
    assert grade[:40] == [repr(float(rows[39, CH.grade_pct]))] * 40


def test_csv_rate_default_channels_and_windows(arch, monkeypatch):
    path, rows, kept, _ = arch
    one = io.StringIO()
    exports.export_csv(path, one, rate_hz=1000)
    header, body = read_csv(one.getvalue())
    assert header == ["time_s", *NAMES[1:]]
    assert len(body) == 1000 and body[0][0] == repr(4 * 250e-6)  # ticks 4, 8, ..., 4000
    col = header.index("vehicle_speed_kmh")
    grid = np.arange(4, 4001, 4)  # 100 Hz samples at ticks 40, 80, ...: none from 1001 to 1519 (the gap)
    assert [r[col] == "" for r in body] == ((grid > 1000) & (grid < 1520)).tolist()
    monkeypatch.setattr(exports, "WINDOW_S", 0.013)  # window edges anywhere: the same text
    monkeypatch.setattr(exports, "CSV_PIECE_ROWS", 7)
    many = io.BytesIO()
    assert exports.export_csv(path, many, rate_hz=1000) == 1000
    assert many.getvalue().decode() == one.getvalue()


def test_csv_to_a_path(arch, tmp_path):
    path, rows, _, _ = arch
    exports.export_csv(path, tmp_path / "out.csv", rate_hz=100, channels=["gear"])
    header, body = read_csv((tmp_path / "out.csv").read_text())
    assert header == ["time_s", "gear"] and len(body) == 100


def test_csv_and_mf4_refuse_bad_arguments_and_foreign_files(arch, tmp_path):
    path = arch[0]
    for bad in (3000, 1333.5, 0, 8000):
        with pytest.raises(ValueError, match="rate_hz"):
            exports.export_csv(path, io.StringIO(), rate_hz=bad)
    with pytest.raises(ValueError, match=r"\['nope', 'gears'\]"):
        exports.export_csv(path, io.StringIO(), channels=["gear", "nope", "gears"])
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n not really")
    with pytest.raises(archive.NotAnArchiveError):
        exports.export_csv(junk, tmp_path / "x.csv")
    with pytest.raises(archive.NotAnArchiveError):
        exports_mf4.export_mf4(junk, tmp_path / "x.mf4")
    assert not (tmp_path / "x.csv").exists() and not (tmp_path / "x.mf4").exists()


def test_a_csv_request_has_one_canonical_form_that_names_its_file():
    from backend.services.catalog import BodyError

    key = (50, ("vehicle_speed_kmh", "engine_speed_rpm", "gear"))  # the signal schema's order
    for rate, chans in ((50, "gear,engine_speed_rpm,vehicle_speed_kmh"),
                        (50.0, " gear , vehicle_speed_kmh,engine_speed_rpm"),
                        (5e1, "gear,,gear,engine_speed_rpm,vehicle_speed_kmh,"),
                        (50, "time_s,engine_speed_rpm,gear,vehicle_speed_kmh")):
        assert exports.csv_request(rate, chans) == key, (rate, chans)
    assert exports.csv_request(100, None) == (100, None)
    names = {exports.csv_file_name(*k) for k in (key, (100, key[1]), (50, None), (50, ("gear",)))}
    assert len(names) == 4
    for rate, chans, field in ((3000, None, "rate_hz"), (33.5, None, "rate_hz"), (0, None, "rate_hz"),
                               (100, " , ,", "channels")):
        with pytest.raises(BodyError) as e:
            exports.csv_request(rate, chans)
        assert e.value.errors[0]["loc"] == ["query", field]


def test_the_export_pool_makes_a_file_once_for_concurrent_requests_and_leaves_no_temporary(arch, tmp_path):
    import concurrent.futures

    path = arch[0]
    pool = exports.ExportPool(workers=2)
    out = tmp_path / "one.csv"
    with concurrent.futures.ThreadPoolExecutor(4) as threads:  # 4 first requests at once
        jobs = list(threads.map(lambda _: pool.csv(path, out, 1000, ("gear",)), range(4)))
    for job in jobs:
        job.result(timeout=300)
    assert len({id(j) for j in jobs}) == 1  # one job, shared
    header, body = read_csv(out.read_text())
    assert header == ["time_s", "gear"] and len(body) == 1000
    assert pool.csv(path, out, 1000, ("gear",)).done()  # made once: later requests get the file
    bad = pool.csv(path, tmp_path / "bad.csv", 100, ("nope",))
    with pytest.raises(ValueError, match="nope"):
        bad.result(timeout=300)
    mf4 = pool.mf4(path, tmp_path / "run.mf4")
    mf4.result(timeout=300)
    with MDF(tmp_path / "run.mf4") as mdf:
        assert mdf.version == "4.10"
    assert sorted(p.name for p in tmp_path.iterdir() if p.suffix != ".mcap") == ["one.csv", "run.mf4"]
