"""Live traces: min/max decimation against a brute-force reference, the binary frame format (decoded by a
mirror of what the browser does), slow/stalled clients, broadcasts, and the WebSocket protocol end to end
through uvicorn."""

import asyncio
import json
import math
import socket
import struct
import threading
import time
import warnings

import numpy as np
import pytest

from backend.services.live import Decimator, LiveHub, encode_frame, live_session
from rt_worker.signals import N_CHANNELS, NAMES

DT = 250e-6
COL = {n: i for i, n in enumerate(NAMES)}


def make_rows(ticks, rng=None, fill=None):
    """Trace rows stamped like the worker: row n carries time n * DT (the end of tick n)."""
    ticks = np.asarray(ticks)
    rows = np.full((len(ticks), N_CHANNELS), 0.0) if fill is None else np.full((len(ticks), N_CHANNELS), fill)
    if rng is not None:
        rows = rng.normal(size=(len(ticks), N_CHANNELS)) * 100
    rows[:, COL["time_s"]] = ticks * DT
    return rows


def reference(rows, bucket_ticks):
    """Brute force, row by row: a bucket is a run of rows in the same (k*bt, (k+1)*bt] tick range with time
    increasing; nanmin/nanmax per run."""
    ticks = [round(t / DT) for t in rows[:, COL["time_s"]]]
    t0, mn, mx = [], [], []
    i = 0
    while i < len(ticks):
        k = (ticks[i] - 1) // bucket_ticks
        j = i + 1
        while j < len(ticks) and (ticks[j] - 1) // bucket_ticks == k and ticks[j] > ticks[j - 1]:
            j += 1
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slice -> NaN, which is what we want
            mn.append(np.nanmin(rows[i:j], axis=0))
            mx.append(np.nanmax(rows[i:j], axis=0))
        t0.append(k * bucket_ticks / 4000)  # the documented t[k]
        i = j
    return np.array(t0), np.array(mn), np.array(mx)


def run_decimator(rows, bucket_ticks, cuts):
    d = Decimator(bucket_ticks)
    outs = [d.push(b) for b in np.split(rows, cuts)] + [d.flush()]
    outs = [o for o in outs if o is not None]
    return tuple(np.concatenate([o[i] for o in outs]) for i in range(3))


# ------------------------------------------------------------------------------------------ decimation


@pytest.mark.parametrize("bucket_ticks", [1, 3, 20, 40, 137, 4000])
def test_decimation_matches_brute_force_for_any_block_split(bucket_ticks):
    rng = np.random.default_rng(bucket_ticks)
    ticks = np.r_[np.arange(1, 3001), np.arange(1, 501), np.arange(900, 1700)]  # two time resets (new runs)
    rows = make_rows(ticks, rng)
    rows[rng.random(rows.shape) < 0.05] = np.nan  # scattered NaN
    rows[100:400, COL["schedule_speed_kmh"]] = np.nan  # NaN-only buckets
    rows[:, COL["time_s"]] = ticks * DT
    want = reference(rows, bucket_ticks)
    for cuts in ([], [1], [len(rows) - 1], sorted(rng.choice(np.arange(1, len(rows)), 40, replace=False)),
                 list(range(100, len(rows), 100)), list(range(7, len(rows), 7))):
        got = run_decimator(rows, bucket_ticks, cuts)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(g, w)  # exact: min/max are not approximations; NaN == NaN here


def test_bucket_straddling_blocks_equals_one_block():
    rows = make_rows(np.arange(1, 201), np.random.default_rng(0))
    whole = Decimator(40).push(rows)
    d = Decimator(40)
    first = d.push(rows[:30])  # ticks 1..30: bucket (0, 40] still open
    assert first is None
    second = d.push(rows[30:])
    for a, b in zip(whole, second, strict=True):
        np.testing.assert_array_equal(a, b)
    assert len(whole[0]) == 5 and whole[0][1] == 40 / 4000


def test_nan_only_bucket_is_nan_and_nan_is_skipped_otherwise():
    rows = make_rows(np.arange(1, 41))
    c = COL["engine_speed_rpm"]
    rows[:, c] = np.nan
    rows[25, c] = 7.0  # bucket 2 of 20-tick buckets: (20, 40], one finite value
    t, mn, mx = Decimator(20).push(rows)
    assert list(t) == [0.0, 20 / 4000]
    assert math.isnan(mn[0, c]) and math.isnan(mx[0, c])
    assert mn[1, c] == 7.0 and mx[1, c] == 7.0


def test_a_worker_block_completes_its_own_buckets():
    # row n ends tick n (first row 0.00025 s), so 100 rows = ticks 1..100 close 5 buckets of 20 with no tail
    d = Decimator(20)
    t, _, _ = d.push(make_rows(np.arange(1, 101)))
    assert len(t) == 5 and d.flush() is None


def test_pulse_keeps_its_min_and_max_where_subsampling_loses_it():
    # a 1 kHz pulse train in the 4 kHz trace: one tick in four at 150 N m over a 100 N m mean
    ticks = np.arange(1, 4001)
    rows = make_rows(ticks)
    c = COL["input_torque_airgap_nm"]
    rows[:, c] = np.where(ticks % 4 == 1, 150.0, 100.0)
    points_per_s = 100
    bt = round(4000 / points_per_s)
    t, mn, mx = Decimator(bt).push(rows)
    assert len(t) == points_per_s
    assert (mn[:, c] == 100.0).all() and (mx[:, c] == 150.0).all()
    subsampled = rows[bt - 1::bt, c]  # plain decimation: one sample per 40 ticks, always the same phase
    assert len(subsampled) == points_per_s
    assert subsampled.max() == 100.0  # the pulse is gone: aliased to a flat line


# ---------------------------------------------------------------------------------------------- frames


def decode_frame(buf: bytes) -> dict:
    """What the JavaScript console does: DataView for the header at the documented offsets, typed-array views
    for the data."""
    assert buf[0:4] == b"TILF"
    u16 = lambda off: struct.unpack_from("<H", buf, off)[0]  # noqa: E731
    u32 = lambda off: struct.unpack_from("<I", buf, off)[0]  # noqa: E731
    f = {"version": u16(4), "n_channels": u16(6), "n_buckets": u32(8), "seq": u32(12), "frames_dropped": u32(16),
         "buckets_dropped": u32(20), "wall_time": struct.unpack_from("<d", buf, 24)[0], "subscription": u32(32),
         "bucket_ticks": u32(36)}
    n, c = f["n_buckets"], f["n_channels"]
    assert f["version"] == 1
    assert len(buf) == 40 + 8 * n + 8 * n * c
    f["t"] = np.frombuffer(buf, "<f8", n, 40)  # Float64Array(buf, 40, n): offset 40 is 8-aligned
    v = np.frombuffer(buf, "<f4", 2 * n * c, 40 + 8 * n).reshape(c, 2, n)
    f["min"], f["max"] = v[:, 0, :].T, v[:, 1, :].T  # (n, c)
    return f


def test_frame_round_trip():
    rng = np.random.default_rng(1)
    n, c = 7, 3
    t = np.arange(n) * 0.005 + 12.0
    mn = rng.normal(size=(n, c)) * 1e3
    mx = mn + 1
    mn[2, 1] = np.nan
    buf = encode_frame(9, 20, 41, 3, 17, 1_700_000_000.125, t, mn, mx)
    f = decode_frame(buf)
    assert (f["n_channels"], f["n_buckets"], f["seq"], f["frames_dropped"], f["buckets_dropped"],
            f["subscription"], f["bucket_ticks"]) == (c, n, 41, 3, 17, 9, 20)
    assert f["wall_time"] == 1_700_000_000.125
    np.testing.assert_array_equal(f["t"], t)
    np.testing.assert_array_equal(f["min"], mn.astype(np.float32))
    np.testing.assert_array_equal(f["max"], mx.astype(np.float32))
    # channel-major layout: channel 1's min at 40 + 8n + 8n*1
    assert struct.unpack_from("<f", buf, 40 + 8 * n + 8 * n)[0] == np.float32(mn[0, 1])


# ------------------------------------------------------------------------------------------------- hub


class FakeClock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def run_async(coro):
    return asyncio.run(asyncio.wait_for(coro, 30))


async def drain(sub):
    out = []
    while (item := sub.get_nowait()) is not None:
        out.append(item)
    return out


async def collect(sub, n_buckets):
    frames = []
    while sum(f["n_buckets"] for f in frames) < n_buckets:
        frames.append(decode_frame(await sub.get()))
    return frames


def test_subscribe_validation():
    async def main():
        hub = LiveHub(asyncio.get_running_loop())
        bad = [(([],), "channels"), ((["engine_speed_rpm", "nope", "zilch"],), "'nope', 'zilch'"),
               (("engine_speed_rpm",), "channels"), (([3],), "channels"),
               ((["gear", "gear"],), "twice"),
               ((["gear"], 0), "points_per_s"), ((["gear"], 4001), "points_per_s"), ((["gear"], "200"), "points_per_s"),
               ((["gear"], True), "points_per_s"), ((["gear"], math.nan), "points_per_s"),
               ((["gear"], 200, 0), "max_frame_hz"), ((["gear"], 200, 1e4), "max_frame_hz")]
        for args, word in bad:
            with pytest.raises(ValueError, match=word):
                hub.subscribe(*args)
        assert hub.stats["clients"] == 0
        s = hub.subscribe(["gear", "time_s"], 1600)
        assert s.bucket_ticks == 2 and s.points_per_s == 2000.0  # round(2.5) == 2: the effective rate is told
        assert hub.subscribe(["gear"], 1).bucket_ticks == 4000
        assert hub.stats["clients"] == 2

    run_async(main())


def test_hub_frames_carry_the_subscribed_channels():
    async def main():
        hub = LiveHub(asyncio.get_running_loop())
        chans = ["input_torque_airgap_nm", "time_s", "engine_speed_rpm"]
        sub = hub.subscribe(chans, points_per_s=200)
        rows = make_rows(np.arange(1, 401), np.random.default_rng(2))
        hub.publish_block(rows[:130], 5.0)
        hub.publish_block(rows[130:], 6.0)
        hub.flush()
        frames = []
        while sum(f["n_buckets"] for f in frames) < 20:
            frames.append(decode_frame(await sub.get()))
        t, mn, mx = reference(rows, 20)
        cols = [COL[c] for c in chans]
        np.testing.assert_array_equal(np.concatenate([f["t"] for f in frames]), t)
        np.testing.assert_array_equal(np.concatenate([f["min"] for f in frames]), mn[:, cols].astype(np.float32))
        np.testing.assert_array_equal(np.concatenate([f["max"] for f in frames]), mx[:, cols].astype(np.float32))
        assert frames[-1]["wall_time"] == 6.0 and [f["seq"] for f in frames] == list(range(len(frames)))
        assert {f["subscription"] for f in frames} == {sub.id}

    run_async(main())


def test_clients_with_other_channels_share_a_bucket_size_and_one_joins_mid_bucket():
    async def main():
        hub = LiveHub(asyncio.get_running_loop())
        a = hub.subscribe(["engine_speed_rpm", "gear"])
        b = hub.subscribe(["gear", "time_s", "vehicle_speed_kmh"])
        rows = make_rows(np.arange(1, 401), np.random.default_rng(7))
        hub.publish_block(rows[:130], 1.0)  # bucket (120, 140] is open
        c = hub.subscribe(["selector", "gear"])  # a new column joins while it is open
        hub.publish_block(rows[130:], 2.0)
        hub.flush()
        return [await collect(a, 20), await collect(b, 20), await collect(c, 14)]

    fa, fb, fc = run_async(main())
    t, mn, mx = reference(make_rows(np.arange(1, 401), np.random.default_rng(7)), 20)
    for frames, chans in ((fa, ["engine_speed_rpm", "gear"]), (fb, ["gear", "time_s", "vehicle_speed_kmh"])):
        cols = [COL[x] for x in chans]
        np.testing.assert_array_equal(np.concatenate([f["t"] for f in frames]), t)
        np.testing.assert_array_equal(np.concatenate([f["min"] for f in frames]), mn[:, cols].astype(np.float32))
        np.testing.assert_array_equal(np.concatenate([f["max"] for f in frames]), mx[:, cols].astype(np.float32))
    rows = make_rows(np.arange(1, 401), np.random.default_rng(7))
    ct = np.concatenate([f["t"] for f in fc])
    cmin = np.concatenate([f["min"] for f in fc])
    np.testing.assert_array_equal(ct, t[6:])  # from the open bucket on
    np.testing.assert_array_equal(cmin[1:], mn[7:][:, [COL["selector"], COL["gear"]]].astype(np.float32))
    assert cmin[0, 1] == np.float32(mn[6, COL["gear"]])  # gear was reduced all along: the whole bucket
    assert cmin[0, 0] == np.float32(rows[130:140, COL["selector"]].min())  # selector: since it joined


def test_frames_get_bigger_not_more_frequent():
    async def main():
        hub = LiveHub(asyncio.get_running_loop())
        sub = hub.subscribe(["engine_speed_rpm"], points_per_s=200, max_frame_hz=10)
        for k in range(20):  # batch clock: 20 blocks long before the next frame is due
            hub.publish_block(make_rows(np.arange(1, 101) + 100 * k), float(k))
        frames = [decode_frame(await sub.get()), decode_frame(await sub.get())]
        # the first block goes out at once, the other 19 wait for the frame interval and go out together
        assert [f["n_buckets"] for f in frames] == [5, 95]
        assert frames[1]["wall_time"] == 19.0
        assert sub.frames_dropped == sub.buckets_dropped == 0

    run_async(main())


def test_at_most_max_frame_buckets_per_frame_oldest_dropped_and_counted():
    async def main():
        hub = LiveHub(asyncio.get_running_loop(), max_frame_buckets=50)
        sub = hub.subscribe(["engine_speed_rpm"], points_per_s=200, max_frame_hz=10)
        for k in range(20):
            hub.publish_block(make_rows(np.arange(1, 101) + 100 * k), float(k))
        first, second = decode_frame(await sub.get()), decode_frame(await sub.get())
        assert first["n_buckets"] == 5 and second["n_buckets"] == 50
        assert second["buckets_dropped"] == 95 - 50 == sub.buckets_dropped
        np.testing.assert_array_equal(second["t"], np.arange(50, 100) * 20 / 4000)  # buckets 50..99  # the newest kept

    run_async(main())


def test_stalled_client_drops_its_oldest_frames_and_slows_nobody():
    n_blocks, max_queue = 60, 4

    async def main():
        clock = FakeClock()
        hub = LiveHub(asyncio.get_running_loop(), max_queue=max_queue, clock=clock)
        reader = hub.subscribe(["input_shaft_torque_nm"], points_per_s=200, max_frame_hz=30)
        stalled = hub.subscribe(["input_shaft_torque_nm"], points_per_s=200, max_frame_hz=30)
        got = []

        async def read():
            while (item := await reader.get()) is not None:
                got.append(decode_frame(item))

        task = asyncio.create_task(read())
        for k in range(n_blocks):
            rows = make_rows(np.arange(1, 101) + 100 * k)
            rows[:, COL["input_shaft_torque_nm"]] = k
            hub.publish_block(rows, float(k))
            clock.t += 1.0  # every block is a frame: the frame-rate limit is not what this test is about
            while len(got) < k + 1:
                await asyncio.sleep(0)
            # what the stalled client holds stays bounded whatever it does
            assert len(stalled.frames) <= max_queue and stalled._n_pending == 0
        hub.unsubscribe(reader)
        await task
        return hub, reader, stalled, got

    hub, reader, stalled, got = run_async(main())
    # the reading client: every frame, in order, every bucket, nothing dropped
    assert [f["seq"] for f in got] == list(range(n_blocks))
    assert sum(f["n_buckets"] for f in got) == 5 * n_blocks
    assert all(f["frames_dropped"] == 0 for f in got) and reader.frames_dropped == 0
    assert [f["min"][0, 0] for f in got] == list(range(n_blocks))
    # the stalled one: its newest max_queue frames, the rest dropped and counted
    assert len(stalled.frames) == max_queue and stalled.frames_dropped == n_blocks - max_queue
    last = [decode_frame(b) for b in stalled.frames]
    assert [f["seq"] for f in last] == list(range(n_blocks - max_queue, n_blocks))
    assert last[-1]["frames_dropped"] == n_blocks - max_queue
    # publish_block did the same for both (one column gather each) and woke the loop once per block,
    # however far behind the stalled client was
    assert stalled.buckets_in == reader.buckets_in == 5 * n_blocks
    assert hub.handoffs == n_blocks
    s = hub.stats
    assert s["frames_dropped"] == n_blocks - max_queue and s["frames_sent"] == n_blocks and s["clients"] == 1


def test_publish_message_reaches_every_client_before_frames_and_is_bounded():
    async def main():
        hub = LiveHub(asyncio.get_running_loop())
        a = hub.subscribe(["gear"])
        b = hub.subscribe(["gear"])
        hub.publish_block(make_rows(np.arange(1, 101)), 1.0)  # a frame is queued first...
        th = threading.Thread(target=lambda: [hub.publish_message(m) for m in (
            {"type": "run", "id": "r1", "state": "running"},
            {"type": "alarm", "level": "alarm", "channel": "input_shaft_torque_nm", "value": math.inf},
            {"type": "run", "id": "r1", "state": "stopping"})])
        th.start()
        th.join()
        await asyncio.sleep(0.01)
        for s in (a, b):
            items = await drain(s)
            texts = [json.loads(i) for i in items if isinstance(i, str)]
            assert isinstance(items[-1], bytes)  # ...but messages go before frames
            # the two states were still queued together: only the latest is kept, after the alarm
            assert [m["type"] for m in texts] == ["alarm", "run"] and texts[1]["state"] == "stopping"
            assert texts[0]["value"] is None  # inf is not JSON
        # a client subscribing later gets the current state at once
        c = hub.subscribe(["gear"])
        assert json.loads(c.get_nowait())["state"] == "stopping"
        # a client that never reads: at most 64 queued, the oldest alarms dropped and counted, state kept
        hub.publish_message({"type": "run", "id": "r1", "state": "finished"})
        for i in range(100):
            hub.publish_message({"type": "alarm", "level": "warning", "i": i})
        await asyncio.sleep(0.01)
        msgs = [json.loads(m) for m, _ in c.messages]
        assert len(msgs) == 64 and c.messages_dropped == 100 - 63
        assert msgs[0] == {"type": "run", "id": "r1", "state": "finished"} and msgs[-1]["i"] == 99
        with pytest.raises(ValueError):
            hub.publish_message({"level": "alarm"})

    run_async(main())


def test_resubscribe_keeps_messages_drops_old_frames_and_validates_first():
    async def main():
        hub = LiveHub(asyncio.get_running_loop())
        old = hub.subscribe(["gear"])
        hub.publish_block(make_rows(np.arange(1, 101)), 1.0)
        hub.publish_message({"type": "alarm", "level": "alarm"})
        await asyncio.sleep(0.01)
        with pytest.raises(ValueError):
            hub.resubscribe(old, ["nope"])
        assert not old.closed and len(old.frames) == 1
        new = hub.resubscribe(old, ["engine_speed_rpm", "gear"], 100)
        assert old.closed and hub.stats["clients"] == 1
        assert json.loads(new.get_nowait())["type"] == "alarm" and new.get_nowait() is None
        hub.publish_block(make_rows(np.arange(101, 201)), 2.0)
        f = decode_frame(await new.get())
        assert f["n_channels"] == 2 and f["bucket_ticks"] == 40 and f["subscription"] == new.id

    run_async(main())


# ------------------------------------------------------------------------------- WebSocket, end to end


@pytest.fixture(scope="module")
def server():
    """A tiny FastAPI app with the live route, served by uvicorn on 127.0.0.1 in a background thread."""
    from contextlib import asynccontextmanager

    import uvicorn
    from fastapi import FastAPI, WebSocket

    @asynccontextmanager
    async def lifespan(app):
        app.state.hub = LiveHub(asyncio.get_running_loop())
        yield

    app = FastAPI(lifespan=lifespan)

    @app.websocket("/live")
    async def live(websocket: WebSocket):
        await websocket.accept()
        await live_session(websocket, app.state.hub)

    @app.websocket("/live-first")
    async def live_first(websocket: WebSocket):  # the caller read the first message (authentication)
        await websocket.accept()
        first = await websocket.receive_json()
        await live_session(websocket, app.state.hub, first_message=first)

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))  # a free port, no race: uvicorn serves this very socket
    srv = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
    th = threading.Thread(target=srv.run, kwargs={"sockets": [sock]}, daemon=True)
    th.start()
    deadline = time.monotonic() + 20
    while not srv.started:
        assert th.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.01)
    yield f"ws://127.0.0.1:{sock.getsockname()[1]}/live", app.state.hub
    srv.should_exit = True
    th.join(10)


def on_loop(hub, fn):
    async def call():
        return fn()

    return asyncio.run_coroutine_threadsafe(call(), hub.loop).result(10)


def wait_until(pred, what):
    deadline = time.monotonic() + 10
    while not pred():
        assert time.monotonic() < deadline, what
        time.sleep(0.01)


_next_tick = [1]


def trace_blocks(n_blocks, rng):
    """Consecutive worker blocks of 100 rows, continuing the time of the previous test (the hub is shared)."""
    t0 = _next_tick[0]
    _next_tick[0] += 100 * n_blocks
    rows = make_rows(np.arange(t0, t0 + 100 * n_blocks), rng)
    return rows, np.split(rows, n_blocks)


async def recv(ws, timeout=10):
    return await asyncio.wait_for(ws.recv(), timeout)


async def recv_json(ws):
    while isinstance(m := await recv(ws), bytes):
        pass
    return json.loads(m)


def test_websocket_end_to_end(server):
    from websockets.asyncio.client import connect

    url, hub = server
    wait_until(lambda: on_loop(hub, lambda: hub.stats["clients"]) == 0, "clients left from another test")
    chans = ["input_torque_airgap_nm", "engine_speed_rpm", "time_s"]
    rows, blocks = trace_blocks(30, np.random.default_rng(3))
    ticks = np.rint(rows[:, COL["time_s"]] / DT)
    rows[:, COL["input_torque_airgap_nm"]] = np.where(ticks % 4 == 1, 400.0, 120.0)  # a 1 kHz pulse

    async def main():
        async with connect(url) as ws:
            await ws.send(json.dumps({"type": "subscribe", "channels": chans, "points_per_s": 100}))
            rep = await recv_json(ws)
            assert rep["type"] == "subscribed" and rep["bucket_ticks"] == 40 and rep["points_per_s"] == 100
            assert rep["channels"][0] == {"name": "input_torque_airgap_nm", "unit": "N m", "topic": "input_dyno"}

            def publish():
                for b in blocks:
                    hub.publish_block(b, time.time())
                    time.sleep(0.002)
                hub.publish_message({"type": "alarm", "level": "shutdown", "channel": "engine_speed_rpm"})

            th = threading.Thread(target=publish)
            th.start()
            frames, texts = [], []
            while sum(f["n_buckets"] for f in frames) < 30 * 100 // 40 or not texts:
                m = await recv(ws)  # the client sends nothing more: frames come anyway
                (frames.append(decode_frame(m)) if isinstance(m, bytes) else texts.append(json.loads(m)))
            th.join()
            return frames, texts

    frames, texts = asyncio.run(main())
    t, mn, mx = reference(rows, 40)
    cols = [COL[c] for c in chans]
    np.testing.assert_array_equal(np.concatenate([f["t"] for f in frames]), t)
    got_min = np.concatenate([f["min"] for f in frames])
    np.testing.assert_array_equal(got_min, mn[:, cols].astype(np.float32))
    np.testing.assert_array_equal(np.concatenate([f["max"] for f in frames]), mx[:, cols].astype(np.float32))
    assert (got_min[:, 0] == 120.0).all() and (np.concatenate([f["max"] for f in frames])[:, 0] == 400.0).all()
    assert [f["seq"] for f in frames] == list(range(len(frames))) and frames[-1]["frames_dropped"] == 0
    assert texts == [{"type": "alarm", "level": "shutdown", "channel": "engine_speed_rpm"}]
    # the client went away: its subscription is gone
    wait_until(lambda: on_loop(hub, lambda: hub.stats["clients"]) == 0, "subscription not cleaned up")
    assert on_loop(hub, lambda: hub.stats["sessions"]) == 0


def test_websocket_bad_messages_get_an_error_and_the_connection_stays_usable(server):
    from websockets.asyncio.client import connect

    url, hub = server
    wait_until(lambda: on_loop(hub, lambda: hub.stats["clients"]) == 0, "clients left from another test")
    _, blocks = trace_blocks(2, np.random.default_rng(4))

    async def main():
        async with connect(url) as ws:
            async def ask(msg):
                await ws.send(msg)
                return await recv_json(ws)

            cases = [("not json", "not JSON"), ("[1, 2]", "JSON object"), ('{"channels": ["gear"]}', "type"),
                     ('{"type": 5}', "type"), ('{"type": "sub"}', "'sub'"),
                     ('{"type": "subscribe", "channels": ["gear", "bogus"]}', "'bogus'"),
                     ('{"type": "subscribe", "channels": "gear"}', "channels"),
                     ('{"type": "subscribe", "channels": ["gear"], "points_per_s": "fast"}', "points_per_s"),
                     ('{"type": "subscribe", "channels": ["gear"], "max_frame_hz": -1}', "max_frame_hz"),
                     ('{"type": "subscribe", "channels": ["gear"], "rate": 5}', "rate"),
                     (b"\x00\x01", "binary")]
            for msg, word in cases:
                rep = await ask(msg)
                assert rep["type"] == "error" and word in rep["error"], (msg, rep)
            assert rep["reply_to"] is None
            rep = await ask('{"type": "subscribe", "channels": ["gear"]}')
            assert rep["type"] == "subscribed" and rep["bucket_ticks"] == 20
            sub_id = rep["subscription"]
            # a bad resubscribe leaves the good subscription running
            rep = await ask('{"type": "subscribe", "channels": []}')
            assert rep["type"] == "error" and rep["reply_to"] == "subscribe"
            hub.publish_block(blocks[0], time.time())
            f = decode_frame(await recv(ws))
            assert f["subscription"] == sub_id and f["n_channels"] == 1
            # resubscribe to other channels: the reply, then frames of the new layout only
            rep = await ask('{"type": "subscribe", "channels": ["gear", "selector"], "points_per_s": 400}')
            assert rep["type"] == "subscribed" and rep["subscription"] != sub_id
            hub.publish_block(blocks[1], time.time())
            f = decode_frame(await recv(ws))
            assert f["subscription"] == rep["subscription"] and f["n_channels"] == 2 and f["n_buckets"] == 10

    asyncio.run(main())


def test_websocket_first_message_from_the_caller(server):
    from websockets.asyncio.client import connect

    url, hub = server
    wait_until(lambda: on_loop(hub, lambda: hub.stats["clients"]) == 0, "clients left from another test")
    _, blocks = trace_blocks(1, np.random.default_rng(5))

    async def main():
        async with connect(url + "-first") as ws:
            await ws.send(json.dumps({"type": "subscribe", "channels": ["vehicle_speed_kmh"]}))
            assert (await recv_json(ws))["type"] == "subscribed"
            hub.publish_block(blocks[0], time.time())
            assert decode_frame(await recv(ws))["n_buckets"] == 5

    asyncio.run(main())


def test_websocket_stalled_client_loses_frames_the_reader_loses_nothing(server):
    """Through a real socket: a client that stops reading fills the TCP buffers, then the server's send
    blocks (uvicorn's flow control) and its own frames queue overflows; the reading client and publish_block
    are not affected."""
    from websockets.asyncio.client import connect

    url, hub = server
    wait_until(lambda: on_loop(hub, lambda: hub.stats["clients"]) == 0, "clients left from another test")
    before = on_loop(hub, lambda: hub.stats)
    n_blocks = 600
    rows, blocks = trace_blocks(n_blocks, np.random.default_rng(6))
    handoffs = []

    async def main():
        raw = socket.create_connection(("127.0.0.1", int(url.split(":")[2].split("/")[0])))
        raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # a browser tab that froze
        stalled = await connect(url, sock=raw, max_queue=1)
        await stalled.send(json.dumps({"type": "subscribe", "channels": list(NAMES), "points_per_s": 4000,
                                       "max_frame_hz": 240}))
        assert (await recv_json(stalled))["type"] == "subscribed"  # ...and it never reads again
        async with connect(url) as reader:
            await reader.send(json.dumps({"type": "subscribe", "channels": ["gear", "time_s"]}))
            assert (await recv_json(reader))["type"] == "subscribed"

            def publish():
                for b in blocks:  # 25 MB of frames for the stalled client, ~4 MB fit in the socket buffers
                    hub.publish_block(b, time.time())
                    time.sleep(0.001)
                handoffs.append(hub.handoffs)

            th = threading.Thread(target=publish)
            th.start()
            frames = []
            while sum(f["n_buckets"] for f in frames) < n_blocks * 5:
                m = await recv(reader)
                if isinstance(m, bytes):
                    frames.append(decode_frame(m))
            th.join()
            during = on_loop(hub, lambda: hub.stats)
        stalled.transport.abort()  # gone without a close handshake
        return frames, during

    frames, during = asyncio.run(main())
    t, mn, mx = reference(rows, 20)
    np.testing.assert_array_equal(np.concatenate([f["t"] for f in frames]), t)
    np.testing.assert_array_equal(np.concatenate([f["max"] for f in frames]),
                                  mx[:, [COL["gear"], COL["time_s"]]].astype(np.float32))
    assert [f["seq"] for f in frames] == list(range(len(frames))) and frames[-1]["frames_dropped"] == 0
    assert during["frames_dropped"] > before["frames_dropped"]  # all of them the stalled client's
    assert during["frames_queued"] <= 2 * hub.max_queue
    assert handoffs[0] - before["handoffs"] == n_blocks  # one loop wake-up per block, stalled client or not
    wait_until(lambda: on_loop(hub, lambda: hub.stats["sessions"]) == 0, "the aborted session did not end")


def test_websocket_client_that_never_reads_its_replies_is_closed_not_queued(server):
    """One client sends subscribe after subscribe and never reads: its replies (each ~4 kB: every channel's
    name, unit and topic) fill the socket buffers, then at most MAX_REPLIES wait on the server; past that it is
    closed with 1008, instead of its replies growing the server's memory (issue 12: RSS 505 -> 1083 MiB)."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed

    from backend.services.live import CLOSE_NOT_READING

    url, hub = server
    wait_until(lambda: on_loop(hub, lambda: hub.stats["sessions"]) == 0, "sessions left from another test")
    request = json.dumps({"type": "subscribe", "channels": list(NAMES)})

    async def main():
        raw = socket.create_connection(("127.0.0.1", int(url.split(":")[2].split("/")[0])))
        raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        ws = await connect(url, sock=raw, max_queue=1)
        sent = 0
        try:
            while sent < 20_000:  # 80 MB of replies asked for, far more than any socket buffer holds
                await asyncio.wait_for(ws.send(request), timeout=30)
                sent += 1
        except (ConnectionClosed, TimeoutError):  # the server stopped reading, or closed
            pass
        replies = 0
        with pytest.raises(ConnectionClosed) as closed:
            while True:  # now read: what was sent before the close, then the close itself
                await asyncio.wait_for(ws.recv(), timeout=30)
                replies += 1
        return sent, replies, closed.value.rcvd

    sent, replies, rcvd = asyncio.run(main())
    assert rcvd is not None and rcvd.code == CLOSE_NOT_READING and "unread" in rcvd.reason, rcvd
    assert replies < sent  # it was cut off, not served a backlog
    wait_until(lambda: on_loop(hub, lambda: hub.stats["sessions"]) == 0, "the closed session did not end")
