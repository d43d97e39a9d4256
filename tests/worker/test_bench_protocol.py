"""docs/bench-protocol.md is the UDP bench's contract: its tables match the code, and a second, independent
bench (tests/worker/plain_bench.py, plain sockets, written from the page) drives a worker run through it,
also when it is cold (up after the worker's first hello, slow on its first replies)."""

import hashlib
import hmac
import json
import re
import secrets
import socket
import struct
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from rt_worker import scenario, sim
from rt_worker.bench import interface as bi
from rt_worker.signals import NAMES
from rt_worker.worker import bench_auth, udp_bench
from rt_worker.worker.can_bus import BusConfig
from rt_worker.worker.runner import WorkerRun

DOC = Path(__file__).resolve().parents[2] / "docs" / "bench-protocol.md"
PLAIN_BENCH = Path(__file__).resolve().parent / "plain_bench.py"
SCENARIO = "shift-quality"


def table(heading: str) -> list[list[str]]:
    """The rows (cells, backticks removed; no header) of the table under `heading`, before the next heading."""
    text = DOC.read_text()
    start = text.index(heading + "\n") + len(heading) + 1
    nxt = re.search(r"^#+ ", text[start:], re.M)
    section = text[start: start + nxt.start()] if nxt else text[start:]
    rows = [[c.strip().replace("`", "") for c in line.strip("|").split("|")] for line in section.splitlines()
            if line.startswith("|") and not re.fullmatch(r"\|[-| ]+\|", line)]
    assert rows, f"no table under {heading!r}"
    return rows[1:]


def test_the_datagram_table_is_the_code():
    rows = {r[0]: r for r in table("## Datagrams")}
    assert set(rows) == {"tick", "warm-up", "reply", "control"}
    magic = {"tick": udp_bench.SETP_MAGIC, "warm-up": udp_bench.WARMUP_MAGIC, "reply": udp_bench.MEAS_MAGIC,
             "control": bench_auth.CONTROL_MAGIC}
    values = {"tick": bi.N_SETPOINTS, "warm-up": bi.N_SETPOINTS, "reply": udp_bench.N_REPLY}
    size = {"tick": udp_bench.TICK_SIZE, "warm-up": udp_bench.TICK_SIZE, "reply": udp_bench.REPLY_SIZE}
    for name, (_, m, _, fields, nbytes) in rows.items():
        assert m.encode() == magic[name], name
        if name == "control":
            assert nbytes == f"at most {bench_auth.MAX_DATAGRAM}"
            continue
        header, body = re.findall(r"(<\w+)", fields)
        assert header == udp_bench.HEADER.format and body == f"<{values[name]}d", name
        assert int(nbytes) == struct.calcsize(header) + struct.calcsize(body) + bench_auth.TAG_BYTES == size[name]


def test_the_setpoint_and_reply_tables_are_the_interface():
    sp = table("### Setpoints (worker -> bench, in a tick)")
    assert all(getattr(bi, name) == int(i) for i, name, _ in sp)
    assert int(sp[-1][0]) + bi.N_KC_MAX == bi.N_SETPOINTS and f"{bi.N_KC_MAX} combustion" in sp[-1][2]
    reply = table("### Reply values (bench -> worker, in a reply)")
    assert [int(r[0]) for r in reply] == list(range(udp_bench.N_REPLY))
    assert all(getattr(bi, name) == int(i) for i, name, _ in reply[: bi.N_MEASUREMENTS])
    assert [r[1] for r in reply[bi.N_MEASUREMENTS:]] == [NAMES[c] for c in sim.BENCH_CHANNELS]


def test_the_timing_and_auth_constants_are_the_code():
    for name, value, *_ in table("## Timing and fault rules"):
        assert getattr(udp_bench, name) == float(value), name
    for name, value in table("## Authentication"):
        assert getattr(bench_auth, name) == int(value), name
    key, body = secrets.token_bytes(32), b"TILs" + secrets.token_bytes(100)
    assert bench_auth.Mac(key).tag(body) == hmac.new(key, body, hashlib.sha256).digest()[:16]  # as the page says


def test_the_control_ops_are_those_the_code_sends():
    documented = {r[0] for r in table("## Control messages")}
    in_code = set(re.findall(r'"op": "(\w+)"', Path(udp_bench.__file__).read_text()))
    assert documented == in_code


# --- the second implementation drives a run ---

def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Plain:
    """tests/worker/plain_bench.py as a subprocess, with a key and a CAN bus of the test's own."""

    def __init__(self, tmp_path, *extra, start=True):
        self.port, self.key_file, self.record = _port(), tmp_path / "bench.key", tmp_path / "record.npy"
        self.key_file.write_text(secrets.token_hex(32) + "\n")
        self.key_file.chmod(0o600)
        self.can = BusConfig("udp_multicast", None, {"port": _port()})
        bus = {"interface": self.can.interface, "channel": self.can.channel, "options": self.can.options}
        self.cmd = [sys.executable, str(PLAIN_BENCH), "--port", str(self.port), "--key-file", str(self.key_file),
                    "--can", json.dumps(bus), "--record", str(self.record), *extra]
        self.proc = None
        if start:
            self.start()

    def start(self):
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout.readline().strip() == "listening"

    def run(self, duration=1.0, **kw):
        run = WorkerRun(scenario.load(SCENARIO), "stepped", "udp", duration, can=self.can,
                        bench_address=udp_bench.BenchAddress("127.0.0.1", self.port, self.key_file), **kw)
        try:
            return run, run.run()
        finally:
            run.close()

    def close(self):
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture
def plain(tmp_path):
    made = []

    def make(*extra, start=True):
        made.append(Plain(tmp_path, *extra, start=start))
        return made[-1]

    yield make
    for p in made:
        p.close()


def test_a_plain_socket_bench_written_from_the_page_drives_a_run(plain):
    bench = plain()
    run, summary = bench.run()
    link = summary["bench_link"]
    assert summary["state"] == "finished" and summary["events"][-1]["reason"] == "end of scenario; at rest"
    assert link["lost"] == link["late"] == link["rejected"] == 0 and link["received"] == link["sent"] == run.s.tick
    assert run.bench_report["ticks"] == run.s.tick and summary["final_gear"] == 1
    assert run.bench_report["warmups"] == link["warmup"]["sent"] == udp_bench.WARMUP_EXCHANGES
    sent = np.load(bench.record)
    np.testing.assert_array_equal(sent[:, 0], np.arange(run.s.tick))  # one plant step per tick, in order
    # what the worker recorded of the bench is, bit for bit, what the bench sent on those ticks
    trace = run.s.trace[: run.s.rows]
    on_trace = sent[np.arange(run.s.rows) * run.s.decim]
    np.testing.assert_array_equal(trace[:, sim.BENCH_CHANNELS], on_trace[:, 1 + bi.N_MEASUREMENTS:])
    assert np.all(trace[:, NAMES.index("gear")] == 1.0)
    assert abs(sent[-1, 1 + bi.M_OUT_SPEED_L]) < run.s.safety.rest_speed_rad_s  # the stop measured at rest


def test_a_cold_bench_is_no_fault(plain, monkeypatch):
    """Up only after the worker's first hellos, then its first replies far past the reply timeout: with three
    lost in a row a fault, these six late ones would fault the run if they were ticks; the warm-up takes them."""
    # (a 200 ms reply deadline, the cold replies 500 ms late: a loaded test host stalls a Python bench for 50 ms)
    bench = plain("--cold-replies", "6", "--cold-delay-s", "0.5", start=False)
    starters = []
    hello = udp_bench.UdpBench._hello

    def start_the_bench_after_the_first_hello(link):
        starters.append(threading.Timer(0.5, bench.start))
        starters[-1].start()
        return hello(link)

    monkeypatch.setattr(udp_bench.UdpBench, "_hello", start_the_bench_after_the_first_hello)
    try:
        run, summary = bench.run(udp_timeout_s=0.2, max_lost=3)
    finally:
        for s in starters:
            s.join()
    link = summary["bench_link"]
    assert summary["state"] == "finished", summary["events"]
    assert link["lost"] == 0 and link["warmup"]["lost"] >= 6
    assert link["warmup"]["received"] >= udp_bench.WARMUP_EXCHANGES


def test_a_bench_that_never_keeps_the_tick_rate_faults_the_run_before_it_starts(plain, monkeypatch):
    monkeypatch.setattr(udp_bench, "WARMUP_TIMEOUT_S", 1.0)
    bench = plain("--cold-replies", "1000000", "--cold-delay-s", "0.06")
    run, summary = bench.run(udp_timeout_s=0.05)
    assert summary["state"] == "faulted" and [e["to"] for e in summary["events"]] == ["ready", "faulted"]
    assert "warm-up" in summary["events"][-1]["reason"] and "16 warm-up exchanges in a row" in \
        summary["events"][-1]["reason"]
    assert run.s.tick == 0 and summary["bench_link"]["sent"] == 0


def test_the_worker_refuses_a_bench_whose_tcu_is_on_another_bus(plain):
    other = {"interface": "udp_multicast", "channel": "239.74.163.2", "options": {"port": _port()}}
    bench = plain("--can", json.dumps(other))  # the last --can is the one it names in its ready
    with pytest.raises(RuntimeError, match="bench server's TCU is on CAN"):
        bench.run()
