"""RerunSink and RerunServer against the installed rerun: .rrd files are checked with `rerun rrd verify` and read
back with rerun.chunk.RrdReader (decimation rows, exact sample values, min/max envelope, events, metadata); the
server's sockets are checked in /proc/net; live data is pulled back from the server with `rerun download`."""

import os
import socket
import subprocess
import time
import urllib.request
import warnings
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from backend.services import rerun_sink
from backend.services.rerun_sink import DEFAULT_RATES_HZ, FLUSH_S, RerunServer, RerunSink, _rerun_executable
from rt_worker.signals import N_CHANNELS, NAMES, SIGNALS

DT = 250e-6
COL = {n: i for i, n in enumerate(NAMES)}
ENGINE_EVERY = int(4000 // DEFAULT_RATES_HZ["engine"])  # ticks between kept engine samples
SPIKE_TICK = 4013  # one-tick spike off the 100 Hz grid (t = 1.00325 s)


def make_rows(ticks: np.ndarray, offset: float = 0.0) -> np.ndarray:
    """Worker-like rows: slow ramps, a 200 Hz sine on the input-dyno channels, a NaN schedule (no cycle),
    a gear step and a one-tick torque spike."""
    t = ticks * DT
    x = np.zeros((len(ticks), N_CHANNELS))
    x[:, COL["time_s"]] = t
    for c in range(1, N_CHANNELS):
        x[:, c] = 0.1 * c + 0.01 * c * t  # every channel distinct and moving
    x[:, COL["vehicle_speed_kmh"]] = 20 + 3 * t
    x[:, COL["schedule_speed_kmh"]] = np.nan
    x[:, COL["engine_speed_rpm"]] = 1500 + 200 * np.sin(2 * np.pi * 0.5 * t) + offset
    sine = np.sin(2 * np.pi * 200 * t)
    for c, s in enumerate(SIGNALS):
        if s.topic == "input_dyno":
            x[:, c] = 100 + 40 * sine * (1 + 0.1 * c)
    x[:, COL["crank_angle_rad"]] = (2 * np.pi * 25 * t) % (4 * np.pi)
    x[:, COL["gear"]] = np.where(t < 1.5, 1.0, 2.0)
    x[ticks == SPIKE_TICK, COL["halfshaft_torque_left_nm"]] = 5000.0
    return x


def feed(sink: RerunSink, seconds: float, block: int = 100, offset: float = 0.0) -> np.ndarray:
    n = int(round(seconds / DT))
    src = make_rows(np.arange(n), offset)
    for i in range(0, n, block):
        sink.write_block(src[i:i + block])
    return src


def verify(path: Path) -> None:
    assert rerun_sink.wait_final(path, 60.0)   # as a download does: not while the compaction replaces the file
    r = subprocess.run([_rerun_executable(), "rrd", "verify", str(path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]


def read_rrd(path: Path):
    """{entity: (time_ns, values (n, 3))}, {entity: static columns}, recording entries. Tolerates a file
    without footer (a live download)."""
    assert rerun_sink.wait_final(path, 60.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = RrdReader(path)
        recordings = reader.recordings()
        chunks = list(reader.stream())
    series, static = {}, {}
    for c in chunks:
        b = c.to_record_batch()
        if c.is_static:
            static.setdefault(c.entity_path, {}).update({k: v[-1] for k, v in b.to_pydict().items()})
        elif "Scalars:scalars" in b.schema.names:
            t = b.column("sim_time").cast("int64").to_numpy()
            v = np.array(b.column("Scalars:scalars").to_pylist(), dtype=float)
            series.setdefault(c.entity_path, []).append((t, v))
        elif "TextLog:text" in b.schema.names:
            t = b.column("sim_time").cast("int64").to_numpy()
            rows = zip(t, b.column("TextLog:text").to_pylist(), b.column("TextLog:level").to_pylist(), strict=True)
            series.setdefault(c.entity_path, []).extend((ti, txt[0], lvl[0]) for ti, txt, lvl in rows)
    out = {}
    for path_, parts in series.items():
        if parts and isinstance(parts[0], tuple) and len(parts[0]) == 2:
            t = np.concatenate([p[0] for p in parts])
            v = np.concatenate([p[1] for p in parts])
            order = np.argsort(t, kind="stable")
            out[path_] = (t[order], v[order])
        else:
            out[path_] = sorted(parts)
    return out, static, recordings


def rate(s) -> float:
    return DEFAULT_RATES_HZ.get(s.topic, DEFAULT_RATES_HZ["*"])


def test_rrd_decimation_values_envelope_events(tmp_path):
    path = tmp_path / "run.rrd"
    sink = RerunSink("run-a", path)
    sink.write_event({"type": "state", "from": "ready", "to": "running", "reason": "start", "sim_time_s": None})
    duration = 3.0
    src = feed(sink, duration)
    sink.write_event({"type": "alarm", "level": "shutdown", "channel": "engine_speed_rpm", "value": 7100.0,
                      "low": 0.0, "high": 7000.0, "sim_time_s": 1.2})
    sink.write_event({"type": "timing", "sim_time_s": 2.0, "p99_us": 12.0})
    sink.write_event({"type": "state", "from": "running", "to": "stopping", "reason": "end of scenario"})
    before_close = sink.stats
    sink.close()
    sink.close()  # idempotent
    assert sink.wait_optimized(60.0)
    st = sink.stats
    assert st["errors"] == 0, st["first_error"]
    assert st["rows"] == len(src) and st["events_logged"] == 3 and st["events_ignored"] == 1
    verify(path)
    # sent every FLUSH_S of sim time while running, not only at close: one chunk per entity and send
    assert 0 < before_close["samples_sent"] < st["samples_sent"]

    series, static, recordings = read_rrd(path)
    assert [r.recording_id for r in recordings] == ["run-a"]
    t_src = np.rint(src[:, 0] * 1e9).astype(np.int64)
    for c, s in enumerate(SIGNALS):
        ep = f"/{s.topic}/{s.name}"
        if s.name == "time_s":
            assert not any(k.endswith("/time_s") for k in series)
            continue
        t, v = series[ep]
        hz = rate(s)
        assert abs(len(t) - duration * hz) <= 1, (ep, len(t))
        step = int(round(1 / (hz * DT)))  # source ticks per kept sample
        kept = np.arange(0, len(src), step)
        np.testing.assert_array_equal(t, t_src[kept])
        np.testing.assert_array_equal(v[:, 0], src[kept, c])  # the sample is the source value, NaN included
        bounds = np.append(kept, len(src))
        lo = [np.fmin.reduce(src[a:b, c]) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        hi = [np.fmax.reduce(src[a:b, c]) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        np.testing.assert_array_equal(v[:, 1], lo)
        np.testing.assert_array_equal(v[:, 2], hi)
        assert static[ep]["SeriesLines:names"][0] == f"{s.name} [{s.unit}]"
        assert static[ep]["unit"] == [s.unit] and static[ep]["description"] == [s.description]

    # the one-tick spike is lost by subsampling but kept by the envelope
    t, v = series["/output_dyno/halfshaft_torque_left_nm"]
    k = np.searchsorted(t, t_src[SPIKE_TICK], side="right") - 1
    assert v[:, 0].max() < 100 and v[k, 2] == 5000.0 and (v[:, 2] == 5000.0).sum() == 1
    # the 200 Hz sine: 100 Hz samples miss the crests, the envelope holds the full amplitude
    _, v = series["/input_dyno/input_torque_airgap_nm"]
    src_air = src[:, COL["input_torque_airgap_nm"]]
    assert v[:, 2].max() == src_air.max() and v[:, 1].min() == src_air.min()

    state = series["/events/state"]
    assert state[0] == (0, "ready -> running (start)", "INFO")  # no sim time before any block: 0
    assert state[1][0] == t_src[-1] and state[1][2] == "INFO"   # missing sim time: the latest block's
    alarm = series["/events/alarm"]
    assert len(alarm) == 1 and alarm[0][0] == 1_200_000_000 and alarm[0][2] == "CRITICAL"
    assert "engine_speed_rpm" in alarm[0][1] and "7100" in alarm[0][1]
    assert "/events/timing" not in series


def test_rates_override_and_validation(tmp_path):
    path = tmp_path / "r.rrd"
    with RerunSink("rates", path, rates_hz={"*": 50.0, "wheels": 200.0, "gear": 1000.0}) as sink:
        feed(sink, 1.0)
    series, _, _ = read_rrd(path)
    assert len(series["/vehicle/vehicle_speed_kmh"][0]) == 50
    assert len(series["/wheels/wheel_speed_left_rad_s"][0]) == 200
    assert len(series["/transmission/gear"][0]) == 1000
    assert len(series["/engine/engine_speed_rpm"][0]) == DEFAULT_RATES_HZ["engine"]  # defaults kept elsewhere
    with pytest.raises(ValueError):
        RerunSink("bad", None, rates_hz={"enigne": 10.0})
    with pytest.raises(ValueError):
        RerunSink("bad", None, rates_hz={"engine": 0.0})


def test_two_sinks_write_separate_valid_files(tmp_path):
    a, b = RerunSink("run-1", tmp_path / "1.rrd"), RerunSink("run-2", tmp_path / "2.rrd")
    n = int(2.0 / DT)
    src_a, src_b = make_rows(np.arange(n)), make_rows(np.arange(n), offset=1000.0)
    for i in range(0, n, 100):  # interleaved, as two runs would be
        a.write_block(src_a[i:i + 100])
        b.write_block(src_b[i:i + 100])
    a.write_event({"type": "state", "from": "ready", "to": "running", "reason": "a only", "sim_time_s": 0.5})
    a.close()
    b.close()
    for path, run_id, src in ((tmp_path / "1.rrd", "run-1", src_a), (tmp_path / "2.rrd", "run-2", src_b)):
        verify(path)
        series, _, recordings = read_rrd(path)
        assert [r.recording_id for r in recordings] == [run_id]
        _, v = series["/engine/engine_speed_rpm"]
        np.testing.assert_array_equal(v[:, 0], src[::ENGINE_EVERY, COL["engine_speed_rpm"]])
        assert ("/events/state" in series) == (run_id == "run-1")


def test_garbage_blocks_raise_value_error(tmp_path):
    sink = RerunSink("garbage", tmp_path / "g.rrd")
    good = make_rows(np.arange(100))
    for bad in (good[:, :-1], good[0], np.zeros((3, N_CHANNELS, 2)), [["a"] * N_CHANNELS],
                np.where(np.arange(N_CHANNELS) == 0, np.nan, 1.0)[None, :]):
        with pytest.raises(ValueError):
            sink.write_block(bad)
    with pytest.raises(ValueError):
        sink.write_event("not a dict")
    assert sink.stats["blocks"] == 0
    sink.write_block(good)
    sink.write_block(good[:0])  # an empty block is fine
    sink.close()
    sink.write_block(good)  # after close: dropped and counted, not raised
    assert sink.stats["blocks"] == 1 and sink.stats["blocks_after_close"] == 1 and sink.stats["errors"] == 0
    verify(tmp_path / "g.rrd")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_dead_live_url_does_not_raise_and_file_is_complete(tmp_path):
    sink = RerunSink("dead", tmp_path / "d.rrd", live_url=f"rerun+http://127.0.0.1:{_free_port()}/proxy")
    src = feed(sink, 1.0)
    sink.write_event({"type": "state", "from": "ready", "to": "running", "reason": "start", "sim_time_s": 0.0})
    sink.close()
    st = sink.stats
    assert st["live"] is False and st["errors"] == 1 and "unreachable" in st["first_error"]
    assert st["rows"] == len(src)
    verify(tmp_path / "d.rrd")
    assert len(read_rrd(tmp_path / "d.rrd")[0]["/engine/engine_speed_rpm"][0]) == DEFAULT_RATES_HZ["engine"]


def test_rerun_side_failure_is_counted_not_raised(tmp_path, monkeypatch):
    sink = RerunSink("boom", tmp_path / "b.rrd")

    def boom(*args, **kwargs):
        raise RuntimeError("boom from rerun")

    monkeypatch.setattr(rerun_sink.rr, "send_record_batch", boom)
    monkeypatch.setattr(sink._rec, "log", boom)
    feed(sink, 2.0)
    sink.write_event({"type": "alarm", "level": "alarm", "channel": "gear", "value": 1.0, "sim_time_s": 1.0})
    sink.close()
    st = sink.stats
    assert st["errors"] > 0 and "boom from rerun" in st["first_error"] and st["samples_sent"] == 0
    assert st["rows"] == int(2.0 / DT) and st["events_logged"] == 0


def _listeners(port: int) -> set[str]:
    """Local addresses (hex, as in /proc/net) listening on TCP port `port`, IPv4 and IPv6."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.rsplit(":", 1)
            if state == "0A" and int(p, 16) == port:
                found.add(addr)
    return found


def _non_loopback_ip() -> str | None:
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("192.0.2.1", 9))  # UDP connect sends nothing; it picks the outgoing interface
            ip = s.getsockname()[0]
    except OSError:
        return None
    return None if ip.startswith("127.") else ip


@pytest.mark.parametrize("web_viewer", [True, False])
def test_server_listens_on_loopback_only(web_viewer):
    if not Path("/proc/net/tcp").exists():
        pytest.skip("needs /proc/net/tcp")
    with RerunServer(web_viewer=web_viewer) as srv:
        assert srv.url == f"rerun+http://127.0.0.1:{srv.port}/proxy"
        ports = [srv.port] + ([srv.web_port] if web_viewer else [])
        if web_viewer:
            assert srv.viewer_url.startswith(f"http://127.0.0.1:{srv.web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1")
            with urllib.request.urlopen(srv.viewer_url, timeout=10) as page:  # the bundled viewer, offline
                assert page.status == 200 and b"<html" in page.read().lower()
        else:
            assert srv.web_port is None and "url=rerun%2Bhttp%3A%2F%2F127.0.0.1" in srv.viewer_url
        for port in ports:
            assert _listeners(port) == {"0100007F"}  # 127.0.0.1 only: not 0.0.0.0, not ::
            socket.create_connection(("127.0.0.1", port), timeout=2).close()
            ip = _non_loopback_ip()
            if ip is not None:
                with pytest.raises(OSError):
                    socket.create_connection((ip, port), timeout=2).close()
        proc = srv._proc
    assert proc.poll() is not None  # terminated by close()
    for port in ports:
        assert _listeners(port) == set()


def test_live_stream_reaches_server(tmp_path):
    with RerunServer(web_viewer=False) as srv:
        sink = RerunSink("live-run", tmp_path / "l.rrd", live_url=srv.url)
        assert sink.stats["live"] is True
        feed(sink, 1.0)
        sink.write_event({"type": "state", "from": "ready", "to": "running", "reason": "start", "sim_time_s": 0.0})
        sink.close()
        assert sink.stats["errors"] == 0, sink.stats["first_error"]
        want = len(read_rrd(tmp_path / "l.rrd")[0]["/engine/engine_speed_rpm"][0])
        # `rerun download` pulls what the server buffered; it never ends on a live proxy, so poll its output
        out = tmp_path / "dl"
        dl = subprocess.Popen([_rerun_executable(), "download", srv.url, "-o", str(out)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        got, deadline = None, time.monotonic() + 60
        try:
            while time.monotonic() < deadline:
                files = list(out.glob("*.rrd"))
                if files:
                    try:
                        series, _, recordings = read_rrd(files[0])
                        got = series.get("/engine/engine_speed_rpm")
                        if got is not None and len(got[0]) >= want and "/events/state" in series:
                            break
                    except Exception:  # partially written message: read again
                        pass
                time.sleep(0.2)
        finally:
            dl.terminate()
            dl.wait(10)
    assert got is not None, "no data came back from the server"
    assert [r.recording_id for r in recordings] == ["live-run"]
    assert len(got[0]) == want == DEFAULT_RATES_HZ["engine"]


def test_live_server_dying_mid_run_is_counted_not_raised(tmp_path):
    srv = RerunServer(web_viewer=False)
    sink = RerunSink("dies", tmp_path / "x.rrd", live_url=srv.url, close_timeout_s=5.0)
    n = int(2.0 / DT)
    src = make_rows(np.arange(n))
    for i in range(0, n, 100):
        if i == n // 2:
            srv.close()
        sink.write_block(src[i:i + 100])
    sink.close()
    assert sink.stats["errors"] >= 1 and sink.stats["rows"] == n
    verify(tmp_path / "x.rrd")  # the file is complete regardless
    _, v = read_rrd(tmp_path / "x.rrd")[0]["/engine/engine_speed_rpm"]
    np.testing.assert_array_equal(v[:, 0], src[::ENGINE_EVERY, COL["engine_speed_rpm"]])


def _chunks(path: Path, entity: str) -> list:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return [c for c in RrdReader(path).stream() if c.entity_path == entity and not c.is_static]


def _stats(path: Path) -> str:
    r = subprocess.run([_rerun_executable(), "rrd", "stats", str(path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


def test_the_closed_rrd_is_compacted_and_keeps_every_value(tmp_path, monkeypatch):
    """While the run goes, the sink sends every FLUSH_S (one chunk per entity and send: `rerun rrd stats` calls
    that unoptimised); once closed, the file is replaced by its compaction, with the same samples."""
    path = tmp_path / "run.rrd"
    sink = RerunSink("compact", path)
    src = feed(sink, 20.0)
    sink._rec.flush(timeout_sec=10.0)
    streamed = len(_chunks(path, "/engine/engine_speed_rpm"))
    assert streamed >= 20.0 / FLUSH_S - 1           # sent while running, not only at close
    written = tmp_path / "written.rrd"
    monkeypatch.setattr(RerunSink, "_optimize", lambda self: None)   # the same run's file as written, for comparison
    raw = RerunSink("compact", written)
    feed(raw, 20.0)
    raw.close()
    monkeypatch.undo()
    assert "may be unoptimized" in _stats(written)
    sink.close()
    assert rerun_sink.optimizing_path(path).exists() or sink.stats["optimized"]   # visible to a download at once
    assert sink.wait_optimized(60.0) and rerun_sink.wait_final(path, 1.0)
    st = sink.stats
    assert st["errors"] == 0 and st["optimize_s"] is not None, st
    assert not rerun_sink.optimizing_path(path).exists()
    verify(path)
    assert "may be unoptimized" not in _stats(path)
    assert len(_chunks(path, "/engine/engine_speed_rpm")) < streamed
    series, _, _ = read_rrd(path)
    t, v = series["/engine/engine_speed_rpm"]
    keep = np.searchsorted(np.rint(src[:, 0] * 1e9).astype(np.int64), t)
    assert len(t) == 20.0 * DEFAULT_RATES_HZ["engine"]
    np.testing.assert_array_equal(v[:, 0], src[keep, COL["engine_speed_rpm"]])


def test_a_failed_compaction_keeps_the_written_file(tmp_path, monkeypatch):
    path = tmp_path / "run.rrd"
    sink = RerunSink("keep", path)
    feed(sink, 3.0)
    monkeypatch.setattr(rerun_sink, "_rerun_executable", lambda: "/nonexistent/rerun")
    sink.close()
    assert sink.wait_optimized(30.0) is False
    st = sink.stats
    assert st["errors"] == 1 and "optimize" in st["first_error"], st
    assert not rerun_sink.optimizing_path(path).exists()
    verify(path)


def test_a_compaction_file_a_stopped_backend_left_is_not_waited_on(tmp_path):
    """A download waits for a running compaction, but not for one whose backend stopped mid-way (its file no
    longer written): that file is removed and the .rrd as written is served."""
    path = tmp_path / "run.rrd"
    path.write_bytes(b"rrd")
    tmp = rerun_sink.optimizing_path(path)
    tmp.write_bytes(b"")
    assert rerun_sink.wait_final(path, 0.3) is False            # fresh: a compaction still running
    old = time.time() - rerun_sink.STALE_S - 1
    os.utime(tmp, (old, old))
    assert rerun_sink.wait_final(path, 30.0) is True              # (a wait to the timeout would be False)
    assert not tmp.exists() and path.read_bytes() == b"rrd"
