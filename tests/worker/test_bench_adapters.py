"""Issue 14, a Bench seam that is used: adapters chosen by name, from the built-ins, register() and the
`til.benches` entry points of an installed distribution (tests/fixtures/til_demo_bench, found on sys.path)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rt_worker import scenario, sim
from rt_worker.bench.interface import Bench
from rt_worker.signals import as_records
from rt_worker.worker import bench_adapters
from rt_worker.worker.inprocess_bench import InProcessBench
from rt_worker.worker.runner import WorkerRun

DEMO_DIST = Path(__file__).resolve().parents[1] / "fixtures" / "til_demo_bench"
TIL = [sys.executable, "-m", "rt_worker.cli"]
SCENARIO = "shift-quality"


@pytest.fixture
def demo_installed(monkeypatch):
    """The demo distribution on sys.path, as `pip install` would put it (its dist-info holds the entry point)."""
    monkeypatch.syspath_prepend(str(DEMO_DIST))


def _run(bench, clock="batch", duration=2.0):
    run = WorkerRun(scenario.load(SCENARIO), clock, bench, duration)
    try:
        return run, run.run()
    finally:
        run.close()


def test_an_unknown_bench_name_is_an_error_that_lists_the_known_ones():
    with pytest.raises(bench_adapters.UnknownBench, match=r"unknown bench 'nosuch'; known: .*inprocess.*udp"):
        WorkerRun(scenario.load(SCENARIO), "batch", "nosuch", 1.0)


def test_the_cli_resolves_bench_through_the_registry():
    p = subprocess.run([*TIL, "worker", "--scenario", SCENARIO, "--bench", "nosuch", "--clock", "batch"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "unknown bench 'nosuch'" in p.stderr and "inprocess" in p.stderr, p.stderr


def test_builtins_are_the_in_process_plant_and_the_udp_link():
    assert {"inprocess", "udp"} <= set(bench_adapters.names())
    made = bench_adapters.create("inprocess", bench_adapters.BenchSettings())
    assert isinstance(made, InProcessBench) and made.in_process_plant and not made.remote_tcu
    from rt_worker.worker.udp_bench import UdpBench

    assert bench_adapters.factory("udp").__module__ == UdpBench.__module__ and UdpBench.remote_tcu


def test_register_checks_what_it_is_given(monkeypatch):
    monkeypatch.setattr(bench_adapters, "_registered", {})
    with pytest.raises(ValueError, match="built-in"):
        bench_adapters.register("udp", InProcessBench)
    with pytest.raises(ValueError, match="letters"):
        bench_adapters.register("a b", InProcessBench)
    with pytest.raises(TypeError, match="callable"):
        bench_adapters.register("thing", 42)
    bench_adapters.register("not-a-bench", lambda settings: object())
    with pytest.raises(TypeError, match="not a rt_worker.bench.interface.Bench"):
        bench_adapters.create("not-a-bench", bench_adapters.BenchSettings())


def test_a_registered_factory_is_run_by_name_with_the_run_settings(monkeypatch):
    monkeypatch.setattr(bench_adapters, "_registered", {})
    seen = []

    def factory(settings):
        seen.append(settings)
        return InProcessBench(settings)

    bench_adapters.register("mine", factory)
    run, summary = _run("mine", clock="stepped", duration=0.5)
    assert summary["state"] == "finished" and summary["bench"] == "mine"
    assert seen == [bench_adapters.BenchSettings("stepped", None, None, 8)]


def test_an_adapter_from_a_separate_package_is_found_by_entry_point_and_runs(demo_installed):
    assert "demo" in bench_adapters.names()
    run, summary = _run("demo")
    assert isinstance(run.bench, Bench) and type(run.bench).__module__ == "til_demo_bench"
    assert not run.blockwise  # not the in-process plant: the batch clock calls its exchange every tick
    assert summary["state"] == "finished" and summary["bench"] == "demo"
    assert summary["demo_bench"] == {"exchanges": run.s.tick, "clock": "batch"}
    ref = sim.simulate(scenario.load(SCENARIO), duration_s=2.0).trace
    got = as_records(run.s.trace[: ref.size])
    for name in ref.dtype.names:  # its plant is the simulated one, ticked through the seam: til sim's trace
        np.testing.assert_array_equal(got[name], ref[name], err_msg=name)


def test_til_worker_bench_demo_runs_the_separate_package():
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(DEMO_DIST), os.environ.get("PYTHONPATH", "")]))
    p = subprocess.run([*TIL, "worker", "--scenario", SCENARIO, "--bench", "demo", "--clock", "batch",
                        "--duration", "1", "--json"], capture_output=True, text=True, timeout=300, env=env)
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout)
    assert summary["state"] == "finished" and summary["bench"] == "demo"
    assert summary["demo_bench"]["exchanges"] == summary["teardown"]["steps"] > 4000
