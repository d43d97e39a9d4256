"""The worker's ZeroMQ boundary: command round trips and validation, trace blocks, drops and their gaps."""

import json
import statistics
import threading
import time

import numpy as np
import pytest
import zmq

from rt_worker.signals import N_CHANNELS, NAMES, TRACE_DTYPE
from rt_worker.worker.ipc import COMMANDS, CommandServer, TracePublisher, WorkerClient, parse_command

ANY_PORT = "tcp://127.0.0.1:*"  # zmq picks a free port; .address is the bound endpoint

EXAMPLES = {
    "load": {"scenario": "ftp75-etp", "clock": "batch", "duration_s": 12.5, "bench": "udp"},
    "start": {},
    "stop": {"reason": "end of test"},
    "estop": {"reason": "smoke", "user": "ana"},
    "reset": {"user": "ana"},
    "set": {"name": "mu_left", "value": 0.3},
    "status": {},
    "heartbeat": {},
    "shutdown": {},
}


class Served:
    """A CommandServer polled in a thread, as the worker loop would, with a handler that records its calls."""

    def __init__(self):
        self.server = CommandServer(ANY_PORT)
        self.client = WorkerClient(self.server.address, timeout_s=2.0)
        self.calls = []
        self.respond = lambda cmd: {"echo": cmd.cmd}
        self.errors = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _handler(self, cmd):
        self.calls.append(cmd)
        return self.respond(cmd)

    def _loop(self):
        while not self._stop.is_set():
            try:
                self.server.poll(self._handler)
            except Exception as e:  # surfaced by the test, not lost in the thread
                self.errors.append(e)
            time.sleep(0.0002)

    def close(self):
        self._stop.set()
        self._thread.join(2.0)
        self.client.close()
        self.server.close()  # after the join: a zmq socket is used by one thread at a time


@pytest.fixture
def served():
    s = Served()
    yield s
    s.close()
    assert not s.errors


def test_examples_cover_every_command():
    assert set(EXAMPLES) == set(COMMANDS)


@pytest.mark.parametrize("name", list(EXAMPLES))
def test_command_round_trip(served, name):
    reply = served.client.call(name, **EXAMPLES[name])
    assert reply["ok"] is True, reply
    assert reply["echo"] == name
    [got] = served.calls
    assert type(got) is COMMANDS[name]
    for arg, value in EXAMPLES[name].items():
        assert getattr(got, arg) == value


def test_defaults():
    _, load = parse_command(b'{"cmd": "load", "scenario": {"name": "inline", "duration_s": 5}}')
    assert (load.scenario, load.clock, load.duration_s, load.bench) == (
        {"name": "inline", "duration_s": 5},
        "realtime",
        None,
        "inprocess",
    )
    _, estop = parse_command(b'{"cmd": "estop"}')
    assert (estop.reason, estop.user) == ("operator", None)
    rid, stop = parse_command(b'{"id": 3, "cmd": "stop"}')
    assert (rid, stop.reason) == (3, "operator")


@pytest.mark.parametrize("rid", [7, "abc-1", {"run": 4, "tag": ["x"]}, None])
def test_reply_echoes_id(served, rid):
    reply = served.client.send_raw(json.dumps({"id": rid, "cmd": "status"}).encode())
    assert reply == {"id": rid, "ok": True, "echo": "status"}


BAD = [
    (b'{"id": 1, "cmd": "launch"}', 1, ["unknown command", "launch"]),
    (b'{"id": 1, "cmd": "start"', None, ["invalid JSON"]),
    (b"\xff\xfe garbage", None, ["invalid JSON"]),
    (b"[1, 2]", None, ["JSON object", "list"]),
    (b'{"id": 1}', 1, ["missing 'cmd'"]),
    (b'{"id": 1, "cmd": 5}', 1, ["unknown command"]),
    (b'{"id": 1, "cmd": "set", "name": "grade_pct", "value": 1.0, "valu": 2}', 1, ["valu", "unknown argument"]),
    (b'{"id": 1, "cmd": "start", "force": true}', 1, ["force", "unknown argument"]),
    (b'{"id": 1, "cmd": "set", "name": "grade_pct", "value": "high"}', 1, ["value", "number"]),
    (b'{"id": 1, "cmd": "set", "name": "grade_pct", "value": NaN}', 1, ["value", "finite"]),
    (b'{"id": 1, "cmd": "set", "value": 1.0}', 1, ["name", "required"]),
    (b'{"id": 1, "cmd": "load"}', 1, ["scenario", "required"]),
    (b'{"id": 1, "cmd": "load", "scenario": 3}', 1, ["scenario", "string", "dictionary"]),
    (b'{"id": 1, "cmd": "load", "scenario": "x", "clock": "fast"}', 1, ["clock", "realtime"]),
    (b'{"id": 1, "cmd": "load", "scenario": "x", "duration_s": -1}', 1, ["duration_s", "greater than 0"]),
    (b'{"id": 1, "cmd": "estop", "user": 42}', 1, ["user"]),
]


@pytest.mark.parametrize("raw,rid,fragments", BAD, ids=[b[0].decode(errors="replace")[:40] for b in BAD])
def test_bad_request_is_refused_and_never_handled(served, raw, rid, fragments):
    reply = served.client.send_raw(raw)
    print(reply["error"])
    assert reply["ok"] is False and reply["id"] == rid
    for f in fragments:
        assert f in reply["error"]
    assert served.calls == []
    assert served.client.call("heartbeat")["ok"]  # still serving


def test_handler_refusal(served):
    def refuse(cmd):
        if cmd.cmd == "start":
            raise ValueError("no scenario loaded")
        if cmd.cmd == "set":
            raise RuntimeError(f"'{cmd.name}' cannot be set")
        return {"state": "idle"}

    served.respond = refuse
    assert served.client.call("start") == {"id": 1, "ok": False, "error": "no scenario loaded"}
    assert served.client.call("set", name="bogus", value=1.0)["error"] == "'bogus' cannot be set"
    assert served.client.call("status") == {"id": 3, "ok": True, "state": "idle"}


def test_result_cannot_overwrite_id_or_ok_and_numpy_values_serialize(served):
    served.respond = lambda cmd: {"id": "spoof", "ok": False, "lateness_us": np.float64(2.5), "n": np.int64(3)}
    assert served.client.call("status") == {"id": 1, "ok": True, "lateness_us": 2.5, "n": 3}


def _dealer(server):
    s = zmq.Context.instance().socket(zmq.DEALER)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(server.address)
    return s


def _poll_until_handled(server, handler, timeout_s=2.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if n := server.poll(handler):
            return n
    raise AssertionError("the request never arrived")


def test_handler_bug_is_answered_then_raised():
    server = CommandServer(ANY_PORT)
    dealer = _dealer(server)
    try:
        dealer.send(b'{"id": 9, "cmd": "status"}')

        def buggy(cmd):
            return {}["missing"]

        with pytest.raises(KeyError):
            _poll_until_handled(server, buggy)
        assert dealer.poll(2000)
        reply = json.loads(dealer.recv())
        assert reply["id"] == 9 and reply["ok"] is False and "internal error: KeyError" in reply["error"]
    finally:
        dealer.close()
        server.close()


def test_req_client_envelope():
    server = CommandServer(ANY_PORT)
    req = zmq.Context.instance().socket(zmq.REQ)
    req.setsockopt(zmq.LINGER, 0)
    req.connect(server.address)
    try:
        req.send(b'{"id": "r", "cmd": "heartbeat"}')
        _poll_until_handled(server, lambda cmd: {"alive": True})
        assert req.poll(2000)
        assert json.loads(req.recv()) == {"id": "r", "ok": True, "alive": True}
    finally:
        req.close()
        server.close()


def test_last_message_monotonic_advances_on_every_request():
    server = CommandServer(ANY_PORT)
    dealer = _dealer(server)
    calls = []
    try:
        last = server.last_message_monotonic
        assert server.poll(calls.append) == 0 and server.last_message_monotonic == last
        for raw in [b'{"cmd": "heartbeat"}', b"not json", b'{"cmd": "nope"}', b"[]", b'{"cmd": "set"}']:
            time.sleep(0.002)
            before = time.monotonic()
            dealer.send(raw)
            _poll_until_handled(server, lambda cmd: calls.append(cmd) or {})
            assert server.last_message_monotonic >= before > last
            last = server.last_message_monotonic
        assert [c.cmd for c in calls] == ["heartbeat"]
    finally:
        dealer.close()
        server.close()


def test_idle_poll_cost():
    server = CommandServer(ANY_PORT)
    client = WorkerClient(server.address)  # a connected but quiet backend, as during a run
    try:
        times = []
        for _ in range(1000):
            t = time.perf_counter_ns()
            n = server.poll(lambda cmd: {})
            times.append(time.perf_counter_ns() - t)
            assert n == 0
        print(f"idle poll: median {statistics.median(times) / 1000:.2f} us over 1000 calls")
    finally:
        client.close()
        server.close()


def test_call_times_out_and_ignores_a_late_reply():
    server = CommandServer(ANY_PORT)
    client = WorkerClient(server.address, timeout_s=0.1)
    try:
        with pytest.raises(TimeoutError):
            client.call("status")  # nobody polls
        _poll_until_handled(server, lambda cmd: {"for": cmd.cmd})  # now answers the stale status
        client.timeout_s = 2.0  # the stale reply now waits in the client's queue; call must skip it by id
        t = threading.Thread(target=lambda: _poll_until_handled(server, lambda cmd: {"for": cmd.cmd}))
        t.start()
        assert client.call("heartbeat")["for"] == "heartbeat"
        t.join()
    finally:
        client.close()
        server.close()


# ----------------------------------------------------------------------------------------------- trace


def _rows(rng, n, t0):
    rows = rng.normal(size=(n, N_CHANNELS))
    rows[:, 0] = t0 + np.arange(n) / 4000
    rows[0, 2] = np.nan  # schedule speed without a cycle: NaN must survive the wire
    return rows


def _connect(pub, client):
    """Wait until the PUSH has the client's pipe: an event goes through (events before that are dropped)."""
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        pub.publish_event({"kind": "hello"})
        if (got := client.recv(0.01)) is not None:
            assert got[0] == "event"
            while client.recv(0.05) is not None:  # a second hello may be in flight
                pass
            return
    raise AssertionError("trace client never connected")


@pytest.fixture
def trace():
    pub = TracePublisher(ANY_PORT)
    client = WorkerClient(None, trace_address=pub.address)
    yield pub, client
    client.close()
    pub.close()


def test_blocks_round_trip_exact(trace):
    pub, client = trace
    _connect(pub, client)
    rng = np.random.default_rng(1)
    ring = np.empty((4000, N_CHANNELS))
    sent = []
    for i in range(20):
        rows = _rows(rng, 200, i * 0.05)
        ring[i * 200 : (i + 1) * 200] = rows
        sent.append(rows)
        assert pub.publish_block(ring[i * 200 : (i + 1) * 200])
        ring[i * 200 : (i + 1) * 200] = -1.0  # later ticks overwrite the ring at once: what was sent must not change
    for i, rows in enumerate(sent):
        kind, header, arr = client.recv(2.0)
        assert kind == "trace"
        assert (header["seq"], header["n_rows"], header["t0"]) == (i, 200, rows[0, 0])
        assert arr.dtype == TRACE_DTYPE and arr.dtype.names == NAMES
        assert np.array_equal(arr.view(np.float64).reshape(200, N_CHANNELS), rows, equal_nan=True)
        assert arr["time_s"][-1] == rows[-1, 0]
    assert client.recv(0.05) is None
    assert pub.stats["blocks_sent"] == 20 and pub.stats["blocks_dropped"] == 0 and pub.stats["seq"] == 20


def test_events_round_trip(trace):
    pub, client = trace
    _connect(pub, client)
    before = pub.stats["events_sent"]
    assert pub.publish_event({"kind": "shift", "from": 2, "to": 3, "t": np.float64(12.25)})
    assert client.recv(2.0) == ("event", {"kind": "shift", "from": 2, "to": 3, "t": 12.25}, None)
    assert pub.stats["events_sent"] == before + 1


def test_publish_block_rejects_a_wrong_shape(trace):
    pub, _ = trace
    with pytest.raises(ValueError, match="float64"):
        pub.publish_block(np.zeros((4, N_CHANNELS - 1)))
    with pytest.raises(ValueError, match="float64"):
        pub.publish_block(np.zeros((4, N_CHANNELS), dtype=np.float32))
    assert pub.stats["seq"] == 0


def _publish_many(pub, rows, n):
    """publish_block n times in a thread: a blocking send fails the test instead of hanging it."""
    results = []
    t = threading.Thread(target=lambda: results.extend(pub.publish_block(rows) for _ in range(n)), daemon=True)
    t0 = time.perf_counter()
    t.start()
    t.join(10.0)
    assert not t.is_alive(), "publish_block blocked"
    print(f"{n} publish_block calls: {time.perf_counter() - t0:.3f} s, {sum(results)} sent")
    return results


def _drain(client):
    seqs = []
    while (got := client.recv(0.5)) is not None:
        if got[0] == "trace":
            seqs.append(got[1]["seq"])
    return seqs


def test_no_receiver_drops_are_counted_and_seen_as_a_gap():
    pub = TracePublisher(ANY_PORT)
    rows = _rows(np.random.default_rng(2), 16, 0.0)
    try:
        results = _publish_many(pub, rows, 10000)
        assert not any(results)
        assert pub.stats == {
            "blocks_sent": 0,
            "blocks_dropped": 10000,
            "events_sent": 0,
            "events_dropped": 0,
            "events_pending": 0,
            "seq": 10000,
        }
        client = WorkerClient(None, trace_address=pub.address)
        try:
            _connect(pub, client)
            assert pub.publish_block(rows)
            kind, header, _ = client.recv(2.0)
            assert kind == "trace" and header["seq"] == 10000  # gap 0..9999 == the 10000 counted drops
        finally:
            client.close()
    finally:
        pub.close()


def test_stalled_receiver_never_blocks_and_the_gaps_are_the_drops(trace):
    pub, client = trace
    _connect(pub, client)
    rows = _rows(np.random.default_rng(3), 64, 0.0)  # 22 kB blocks: the queues fill well inside 10000
    results = _publish_many(pub, rows, 10000)  # the client reads nothing meanwhile
    dropped = [i for i, ok in enumerate(results) if not ok]
    stats = pub.stats
    assert stats["blocks_dropped"] == len(dropped) > 0
    assert stats["blocks_sent"] + stats["blocks_dropped"] == stats["seq"] == 10000

    received = _drain(client)  # the receiver resumes
    assert received == [i for i, ok in enumerate(results) if ok]  # in order, every queued block, nothing else
    assert pub.publish_block(rows)
    assert client.recv(2.0)[1]["seq"] == 10000
    missing = sorted(set(range(10001)) - set(received) - {10000})
    assert missing == dropped and len(missing) == stats["blocks_dropped"]  # the gaps are exactly the drops


def test_an_event_is_not_lost_to_a_full_queue_and_keeps_its_order(trace):
    """A receiver that reads nothing fills the queue with blocks (dropped, counted); the events published
    meanwhile (an e-stop's operator event among them) wait and reach it, in order, once it reads again."""
    pub, client = trace
    _connect(pub, client)
    rows = _rows(np.random.default_rng(5), 64, 0.0)
    _publish_many(pub, rows, 5000)   # the queue is full now
    sent = pub.stats["events_sent"]
    for k in range(3):
        assert pub.publish_event({"type": "operator", "k": k})
        pub.publish_block(rows)
    assert pub.stats["events_pending"] == 3 and pub.stats["events_dropped"] == 0
    got = []
    deadline = time.monotonic() + 30.0
    while len(got) < 3 and time.monotonic() < deadline:
        msg = client.recv(0.2)
        if msg is None:
            pub.publish_block(rows)   # the worker's next message takes the waiting events out first
        elif msg[0] == "event":
            got.append(msg[1]["k"])
    assert got == [0, 1, 2]
    assert pub.stats["events_pending"] == 0 and pub.stats["events_sent"] == sent + 3


def test_poll_handles_at_most_max_requests_and_leaves_the_rest_waiting():
    server = CommandServer(ANY_PORT)
    dealer = _dealer(server)
    calls = []
    try:
        for i in range(5):
            dealer.send(f'{{"id": {i}, "cmd": "heartbeat"}}'.encode())
        deadline = time.monotonic() + 2.0
        while server._sock.getsockopt(zmq.EVENTS) & zmq.POLLIN == 0 and time.monotonic() < deadline:
            time.sleep(0.001)
        time.sleep(0.05)  # all five queued
        counts = [server.poll(lambda cmd: calls.append(cmd) or {}, max_requests=2) for _ in range(4)]
        assert counts == [2, 2, 1, 0] and len(calls) == 5
    finally:
        dealer.close()
        server.close()
