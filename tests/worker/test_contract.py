"""The contract at the worker/backend boundary (rt_worker/worker/contract.py) agrees with both sides, stays cheap
to import, and rt_worker never imports backend (nor the command line above both)."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import ValidationError

from rt_worker.worker import contract as c

ROOT = Path(__file__).resolve().parents[2]
ABOVE_RT_WORKER = ("backend", "til_cli")


def _imported_modules(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def test_no_module_under_rt_worker_imports_backend_or_the_cli_above():
    files = sorted((ROOT / "rt_worker").rglob("*.py"))
    assert len(files) > 50  # the walk found the package
    bad = {f"{p.relative_to(ROOT)}: {m}" for p in files for m in _imported_modules(p)
           if m.split(".")[0] in ABOVE_RT_WORKER}
    assert not bad, f"rt_worker imports what is above it: {sorted(bad)}"


def test_the_static_check_sees_an_import_inside_a_function(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def serve():\n    from backend import serve\n    import til_cli.x\n")
    assert {"backend", "til_cli.x"} <= _imported_modules(f)


def _modules_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", f"{code}\nimport sys\nprint(' '.join(sys.modules))"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120, check=True).stdout
    return set(out.split())


def test_the_worker_command_line_loads_without_backend():
    mods = _modules_after("import rt_worker.cli, rt_worker.worker.process\n"
                          "rt_worker.cli.build_parser()")
    assert "rt_worker.worker.process" in mods
    assert not {m for m in mods if m.split(".")[0] in ABOVE_RT_WORKER}


def test_the_contract_is_import_light():
    mods = _modules_after("import rt_worker.worker.contract")
    assert "pydantic" in mods and "numba" not in mods and "numpy" not in mods


def test_contract_agrees_with_the_worker():
    from rt_worker import scenario, sim
    from rt_worker.worker import clock, runner

    assert c.TICK_PERIOD_S == sim.DT and c.TICK_HZ * c.TICK_PERIOD_S == pytest.approx(1.0)
    assert clock.PERIOD_NS == round(c.TICK_PERIOD_S * 1e9)
    assert runner.ALLOWED is c.TRANSITIONS
    assert set(c.TRANSITIONS) == set(c.WORKER_STATES)
    assert all(targets <= set(c.WORKER_STATES) for targets in c.TRANSITIONS.values())
    assert set(c.SETTABLE) <= set(scenario.Schedules.model_fields)  # a settable value is a schedule's


@pytest.mark.parametrize("name", list(c.SETTABLE))
def test_a_schedule_takes_the_settable_range_and_no_more(name):
    from rt_worker import scenario

    s = c.SETTABLE[name]
    scenario.Schedules(**{name: [[0.0, s.low], [1.0, s.high]]})
    with pytest.raises(ValidationError, match=rf"{s.low:g}\.\.{s.high:g} \[{s.unit}\]"):
        scenario.Schedules(**{name: [[0.0, s.high + 0.5]]})


def test_run_states_cover_the_worker_states_a_run_is_seen_in():
    assert set(c.RUN_ACTIVE).isdisjoint(c.RUN_ENDED)
    assert set(c.WORKER_STATES) - {"idle"} <= set(c.RUN_STATES)  # idle: no run
    assert set(c.RUN_STATE_KIND) == set(c.RUN_STATES)
    assert {c.RUN_STATE_KIND[s] for s in c.RUN_ENDED} <= {"done", "bad"}


def test_check_set_names_the_known_values_and_the_range_with_its_unit():
    c.check_set("grade_pct", 40.0)
    with pytest.raises(ValueError, match=r"grade_pct = 41 is outside -40\.\.40 \[%\]"):
        c.check_set("grade_pct", 41.0)
    with pytest.raises(ValueError, match=r"unknown value 'gravity' \(known: mu_left, mu_right, grade_pct\)"):
        c.check_set("gravity", 1.0)


def test_every_command_has_a_typed_reply_and_refusals_raise():
    assert set(c.COMMANDS) == {"load", "start", "stop", "estop", "reset", "set", "status", "heartbeat", "shutdown"}
    assert all(issubclass(m.reply, c.Reply) for m in c.COMMANDS.values())
    got = c.parse_reply(c.Reset(user="u"), {"id": 3, "ok": True, "state": "idle", "was_latched": True})
    assert isinstance(got, c.ResetReply) and got.was_latched is True and got.state == "idle"
    with pytest.raises(c.Refused, match="e-stop latched"):
        c.parse_reply(c.Start(), {"id": 4, "ok": False, "error": "start: e-stop latched (x): reset it first"})
    with pytest.raises(ValidationError):  # a reply that breaks the contract is not taken as one
        c.parse_reply(c.Start(), {"id": 5, "ok": True, "state": "flying"})


def test_a_command_goes_on_the_wire_as_its_fields_and_name():
    assert c.Stop(reason="r").wire() == {"cmd": "stop", "reason": "r"}
    with pytest.raises(ValidationError):
        c.Set(name="grade_pct", value="1.5")  # strict: a string is no number


def test_events_parse_into_their_models():
    ev = c.parse_event({"type": "state", "seq": 0, "from": "idle", "to": "ready", "reason": "loaded",
                        "wall_time": 1.0, "sim_time_s": None, "run": "r1"})
    assert isinstance(ev, c.StateEvent) and ev.from_ == "idle" and ev.to == "ready" and ev.run == "r1"
    assert type(c.parse_event({"type": "timing", "ticks": 3})) is c.Event
    ld = c.parse_event({"type": "loading", "stage": "compiling worker.paced.run_paced (numba, ...)",
                        "step": 2, "steps": 4, "elapsed_s": 3.5, "compiling": "worker.paced.run_paced",
                        "functions_compiled": 12, "run": "r1"})
    assert isinstance(ld, c.LoadingEvent) and ld.step == 2 and ld.compiling == "worker.paced.run_paced"
    with pytest.raises(ValidationError):
        c.parse_event({"type": "state", "seq": 0, "from": "idle", "to": "warp", "reason": "", "wall_time": 1.0})


def test_describe_lists_every_channel_by_topic():
    from rt_worker.signals import NAMES

    d = c.describe()
    assert sorted(n for names in d.topics.values() for n in names) == sorted(NAMES)
    assert [s.name for s in d.settable] == list(c.SETTABLE) and d.run_states == list(c.RUN_STATES)
