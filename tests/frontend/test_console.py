"""The browser console end to end: a real backend with a real worker (tests/conftest.py `backend`), the page
in headless Chromium (Playwright, Debian's /usr/bin/chromium). Screenshots of every view go to
artifacts/screenshots/<view>.png.

The real-time runs are short (a few seconds of ftp75); no assertion depends on wall-clock speed, only on
what the page shows and counts (window.__til.stats)."""

import base64
import json
import re
import shutil
import time
import uuid
from pathlib import Path

import httpx
import numpy as np
import pytest
from playwright.sync_api import Page, expect, sync_playwright

from backend.services import archive
from backend.services.live import encode_frame
from rt_worker.params import PARAMS_DIR
from rt_worker.worker import contract

CHROMIUM = Path("/usr/bin/chromium")
SHOTS = Path(__file__).resolve().parents[2] / "artifacts" / "screenshots"
START_TIMEOUT_MS = 300_000  # the first run after a change to rt_worker compiles (numba) before it runs
STATE_TIMEOUT_MS = 30_000

UPLOT = Path(__file__).resolve().parents[2] / "frontend" / "node_modules" / "uplot" / "dist" / "uPlot.iife.min.js"

pytestmark = [
    pytest.mark.skipif(not CHROMIUM.exists(), reason="needs Chromium at /usr/bin/chromium (make test installs it)"),
    pytest.mark.skipif(not UPLOT.exists(), reason="needs uPlot: npm ci in frontend/ (make test does it)"),
]


@pytest.fixture(scope="module")
def browser():
    SHOTS.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), headless=True)
        yield b
        b.close()


@pytest.fixture(scope="module")
def warm_backend(backend):
    """The backend after one short real-time run: the first run after a change to rt_worker compiles (numba,
    minutes), which is no part of what the page is tested for."""
    api = backend.client()
    r = api.post("/api/runs", json={"scenario": "ftp75", "clock": "realtime", "duration_s": 0.5})
    assert r.status_code == 201, r.text
    run = backend.wait_run(r.json()["id"], timeout_s=900)
    assert run["state"] == "finished", run
    return backend


@pytest.fixture(scope="module")
def tokens(backend):
    return {"admin": backend.admin_token, "operator": backend.token("operator", "op-anna"),
            "viewer": backend.token("viewer", "view-ben")}


class Console:
    """A logged-in page; `errors` collects uncaught JS exceptions (asserted empty by each test)."""

    def __init__(self, browser, backend, token: str, view: str = "live"):
        self.context = browser.new_context(viewport={"width": 1500, "height": 1000})  # own sessionStorage
        self.page: Page = self.context.new_page()
        self.errors: list[str] = []
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.goto(f"{backend.url}/#{view}")
        self.page.fill("#login-token", token)
        self.page.click("#login-submit")
        expect(self.page.locator("#login")).to_be_hidden()
        expect(self.page.locator("#link-badge")).to_have_text("live: connected", timeout=STATE_TIMEOUT_MS)

    def go(self, view: str) -> None:
        self.page.goto(f"{self.page.url.split('#')[0]}#{view}")

    def stats(self) -> dict:
        return self.page.evaluate("() => ({...window.__til.stats})")

    def shot(self, name: str) -> None:
        self.page.screenshot(path=str(SHOTS / f"{name}.png"), full_page=True)

    def close(self) -> None:
        self.context.close()
        assert not self.errors, f"JavaScript errors on the page: {self.errors}"


@pytest.fixture
def console(browser, warm_backend, tokens):
    made = []

    def open_(role: str = "operator", view: str = "live") -> Console:
        made.append(Console(browser, warm_backend, tokens[role], view))
        return made[-1]

    yield open_
    for c in made:
        c.close()


@pytest.fixture(scope="module")
def cold_load(backend_factory, browser, tmp_path_factory):
    """One run loaded by a worker with an EMPTY numba cache (the first run after an update, `til warm` not run):
    numba compiles the real-time loop first, about a minute here. GET /api/runs/{id} and a console page are looked
    at twice a second while it loads; then the run goes on to its end."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("NUMBA_CACHE_DIR", str(tmp_path_factory.mktemp("numba-cold")))
        cold = backend_factory()   # its worker takes this environment as it spawns
    c = Console(browser, cold, cold.admin_token)
    api = cold.client()
    r = api.post("/api/runs", json={"scenario": "ftp75", "clock": "realtime", "duration_s": 0.5})
    assert r.status_code == 201, r.text
    run_id = r.json()["id"]
    seen_api, seen_page, shot = [], [], False
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:
        run = api.get(f"/api/runs/{run_id}").json()
        if run["state"] != "loading":
            break
        if run["loading"] is not None:
            seen_api.append(run["loading"])
        if c.page.locator("#live-loading").is_visible():
            seen_page.append({"state": c.page.text_content("#live-state"),
                              "stage": c.page.text_content("#live-loading-stage"),
                              "detail": c.page.text_content("#live-loading-detail"),
                              "bar": c.page.eval_on_selector("#live-loading-bar > div", "e => e.style.width")})
            if not shot and "compiling" in seen_page[-1]["stage"]:
                c.shot("live-loading")
                shot = True
        time.sleep(0.5)
    ended = cold.wait_run(run_id, timeout_s=300)
    yield {"backend": cold, "run": ended, "api": seen_api, "page": seen_page, "console": c}
    c.close()


@pytest.mark.slow
def test_a_cold_load_names_its_compile_in_the_run_api_until_the_run_is_loaded(cold_load):
    seen = cold_load["api"]
    compiles = [s for s in seen if s["compiling"] == "worker.paced.run_paced"]
    assert compiles, f"no loading stage named the compile while the run loaded: {seen}"
    assert compiles[-1]["stage"] == "compiling worker.paced.run_paced (numba, first run after an update)"
    assert all(s["steps"] == 4 and 1 <= s["step"] <= 4 for s in seen), seen
    assert compiles[-1]["functions_compiled"] > 0   # the compile's progress goes out while it goes on
    elapsed = [s["elapsed_s"] for s in seen]
    assert elapsed == sorted(elapsed) and elapsed[-1] > 5.0, elapsed   # the seconds go on during the compile
    assert cold_load["run"]["state"] == "finished", cold_load["run"]
    assert cold_load["run"]["loading"] is None
    log = (cold_load["backend"].settings.data_dir / "worker.log").read_text()
    assert "loading [2/4] compiling worker.paced.run_paced (numba, first run after an update)" in log


@pytest.mark.slow
def test_the_loading_reason_is_visible_in_the_state_card_while_a_load_waits(cold_load):
    seen = cold_load["page"]
    compiling = [s for s in seen if s["stage"] == "compiling worker.paced.run_paced (numba, first run after an update)"]
    assert compiling, f"the state card never showed the compile while the run loaded: {seen}"
    s = compiling[-1]
    assert s["state"] == "loading"
    assert re.fullmatch(r"stage 2 of 4 · \d+ numba functions compiled · \d+ s so far", s["detail"]), s
    assert s["bar"] == "50%"
    page = cold_load["console"].page
    expect(page.locator("#live-state")).to_have_text("finished", timeout=STATE_TIMEOUT_MS)
    expect(page.locator("#live-loading")).to_be_hidden()


def start_from_page(c: Console, duration_s: float, clock: str = "realtime") -> str:
    page = c.page
    expect(page.locator("#run-start")).to_be_enabled(timeout=STATE_TIMEOUT_MS)
    page.select_option("#run-scenario", "ftp75")
    page.check(f"input[name=run-clock][value={clock}]")
    page.fill("#run-duration", str(duration_s))
    page.click("#run-start")
    msg = page.locator("#run-msg")
    expect(msg).to_have_class(re.compile("msg-ok"))
    expect(msg).to_contain_text("Run ")
    run_id = re.search(r"Run (\S+)", msg.text_content()).group(1)
    expect(page.locator("#live-run-id")).to_have_text(run_id)
    return run_id


def reset_latch(backend) -> None:
    """Tests share one backend: an e-stop a test pressed must not block the next test's runs."""
    api = backend.client()
    if api.get("/api/health").json().get("estop_latched"):
        assert api.post("/api/estop/reset").status_code == 200


def test_live_run_start_charts_move_and_stop(console, backend):
    c = console("operator")
    page = c.page
    expect(page.locator("#charts .chart-card")).to_have_count(5)  # speeds, torques, slip, gear/phase, mu/grade
    run_id = start_from_page(c, 60)  # still running when a loaded machine gets to the checks
    expect(page.locator("#live-state")).to_have_attribute("data-state", "running", timeout=START_TIMEOUT_MS)
    expect(page.locator("#run-badge")).to_contain_text("running")
    before = c.stats()
    page.wait_for_function(f"() => window.__til.stats.chartUpdates > {before['chartUpdates'] + 20}"
                           f" && window.__til.stats.points > {before['points'] + 50}", timeout=STATE_TIMEOUT_MS)
    after = c.stats()
    assert after["frames"] > before["frames"] and after["buckets"] > before["buckets"]
    expect(page.locator("#ro-engine .ro-val")).to_have_text(re.compile(r"^\d+$"))  # a number of rpm, not "—"
    expect(page.locator("#ro-timing .ro-val")).to_have_text(re.compile(r"\d+ / \d+"))  # lateness from the worker
    expect(page.locator("#aid-plot canvas")).to_have_count(1)  # the cycle ahead, from GET /api/cycles/ftp75
    page.fill('#values-card form[data-name="grade_pct"] input', "5")  # the road during the run
    page.click('#values-card form[data-name="grade_pct"] button')
    expect(page.locator("#values-msg")).to_contain_text("grade_pct = 5 %")
    expect(page.locator("#ro-road .ro-val")).to_contain_text("· 5.0", timeout=STATE_TIMEOUT_MS)  # the trace follows
    c.shot("live")
    page.click("#run-stop")
    expect(page.locator("#live-state")).to_have_attribute("data-state", "finished", timeout=STATE_TIMEOUT_MS)
    expect(page.locator("#live-reason")).to_contain_text("operator stop")
    run = backend.wait_run(run_id)
    assert run["state"] == "finished" and "operator stop" in run["reason"] and run["stopped_by"] == "op-anna"


def test_no_leftover_between_two_runs(console, backend):
    """Two runs one after the other: the second's road override inputs are empty, its event log starts with its
    own first event, and its archived events hold nothing of the first (run id, end state, seq)."""
    c = console("operator")
    page = c.page
    log = page.locator("#event-list")
    first = start_from_page(c, 60)
    expect(page.locator("#live-state")).to_have_attribute("data-state", "running", timeout=START_TIMEOUT_MS)
    page.fill('#values-card form[data-name="grade_pct"] input', "5")
    page.click('#values-card form[data-name="grade_pct"] button')
    expect(page.locator("#values-msg")).to_contain_text("grade_pct = 5 %")
    expect(log).to_contain_text("set by op-anna")
    page.click("#run-stop")
    expect(page.locator("#live-state")).to_have_attribute("data-state", "finished", timeout=STATE_TIMEOUT_MS)
    expect(log).to_contain_text("run finished")
    second = start_from_page(c, 60)
    expect(page.locator("#live-state")).to_have_attribute("data-state", "running", timeout=START_TIMEOUT_MS)
    for field in page.locator("#values-card .setval input").all():
        expect(field).to_have_value("")
    expect(page.locator("#values-msg")).to_be_hidden()
    expect(log.locator("li").last).to_contain_text(re.compile(r"run (loading|ready)"))  # the oldest entry
    for gone in ("set by", "stop by", "finished", first):
        expect(log).not_to_contain_text(gone)
    page.click("#run-stop")
    assert backend.wait_run(second)["state"] == "finished"
    events = archive.read_events(Path(backend.settings.runs_dir) / second / "run.mcap")
    assert {e.get("run") for e in events if "run" in e} == {second}
    assert not any(e.get("action") == "set" for e in events)  # the first run's override stayed with it
    states = [e for e in events if e.get("type") == "state"]
    assert (states[0]["seq"], states[0]["from"], states[0]["to"]) == (0, "idle", "ready")


def test_estop_by_click_and_by_key_reach_the_safe_state(console, backend):
    c = console("operator")
    page = c.page
    for how in ("click", "key"):
        run_id = start_from_page(c, 30)
        expect(page.locator("#live-state")).to_have_attribute("data-state", "running", timeout=START_TIMEOUT_MS)
        if how == "click":
            page.click("#estop")
        else:
            page.focus("#run-duration")  # Esc works while typing in a field too
            page.keyboard.press("Escape")
        expect(page.locator("#live-state")).to_have_attribute("data-state", "aborted", timeout=STATE_TIMEOUT_MS)
        expect(page.locator("#live-reason")).to_contain_text("e-stop")
        expect(page.locator("#run-badge")).to_contain_text("aborted")
        expect(page.locator("#banner")).to_contain_text("E-STOP")
        expect(page.locator('#alarm-list li[data-kind="estop"]')).to_contain_text("E-STOP by op-anna")
        run = backend.wait_run(run_id)
        assert run["state"] == "aborted" and "e-stop" in run["reason"], (how, run["reason"])
        actions = backend.client().get(f"/api/runs/{run_id}/actions").json()
        assert any(a["action"] == "estop" and a["user"] == "op-anna" for a in actions)
        at_rest = (run["summary"] or {}).get("safety", {}).get("at_rest")
        # "at rest" only as the summary says it, whatever the reason text says
        expect(page.locator("#live-rest")).to_have_text("at rest (measured)" if at_rest else "NOT confirmed at rest")
        if how == "click":
            c.shot("estop")
        expect(page.locator("#estop-latch")).to_be_visible()
        expect(page.locator("#run-start")).to_be_disabled()
        page.click("#estop-reset")
        expect(page.locator("#estop-latch")).to_be_hidden()
        if not at_rest:
            page.click("#run-ack")


def test_latched_estop_banner_on_every_view_reset_by_an_operator_and_start_disabled(console, backend):
    """The latch as the backend reports it (GET /api/health estop, the live "estop" message): a banner on every
    view, the e-stop in the Alarms card, no start while it holds; a viewer sees it without a Reset button."""
    c = console("operator")
    page = c.page
    expect(page.locator("#run-start")).to_be_enabled(timeout=STATE_TIMEOUT_MS)
    expect(page.locator("#estop-latch")).to_be_hidden()
    page.click("#estop")  # nothing runs: the press latches all the same
    latch = page.locator("#estop-latch")
    expect(latch).to_be_visible()
    expect(latch).to_contain_text("E-STOP LATCHED by op-anna")
    expect(page.locator("#run-start")).to_be_disabled()
    expect(page.locator("#run-why")).to_contain_text("latched")
    expect(page.locator('#alarm-list li[data-kind="estop"]')).to_contain_text("E-STOP by op-anna")
    expect(page.locator("#alarm-badge")).to_contain_text("SHUTDOWN")
    health = backend.client(None).get("/api/health").json()
    assert health["estop_latched"] is True and health["estop"]["by"] == "op-anna"
    assert backend.client().post("/api/runs", json={"scenario": "ftp75", "duration_s": 1}).status_code == 409
    for view in ("scenarios", "runs", "calibration"):
        c.go(view)
        expect(latch).to_be_visible()
    c.shot("estop-latched")
    viewer = console("viewer", "runs")  # opened after the press: the latch comes from /api/health
    expect(viewer.page.locator("#estop-latch")).to_be_visible()
    expect(viewer.page.locator("#estop-latch")).to_contain_text("op-anna")
    assert viewer.page.locator("#estop-reset").count() == 0  # a viewer may press the E-stop, not reset it
    c.go("live")
    page.click("#estop-reset")
    expect(latch).to_be_hidden()
    expect(viewer.page.locator("#estop-latch")).to_be_hidden()  # the reset reaches every page (live message)
    expect(page.locator("#run-start")).to_be_enabled()
    assert backend.client(None).get("/api/health").json()["estop_latched"] is False


def test_start_waits_for_the_last_run_at_rest_as_its_summary_says(console):
    """Against the contract (page.route): the state line and "Load and start" follow the summary's
    safety.at_rest, not the reason text (which says "at rest" here although the summary does not)."""
    run = {"id": "r-rest", "scenario_name": "ftp75", "clock": "realtime", "duration_s": 30.0, "state": "aborted",
           "reason": "e-stop; at rest", "started_by": "op-anna", "stopped_by": "op-anna",
           "created_at": "2026-01-01T00:00:00Z", "started_at": "2026-01-01T00:00:01Z",
           "ended_at": "2026-01-01T00:00:20Z", "parameter_set_sha256": "0" * 64, "live": None, "downloads": {},
           "scenario": {"cycle": "ftp75"}, "summary": {"safety": {"at_rest": False, "safe_stop": "fast", "trips": []}}}

    def runs(route):
        path = route.request.url.split("/api", 1)[1].split("?")[0]
        body = [run] if path == "/runs" else run
        return route.fulfill(status=200, content_type="application/json", body=json.dumps(body))

    c = console("operator")
    page = c.page
    page.route(re.compile(r".*/api/runs(/r-rest)?(\?.*)?$"), runs)
    # the live link stays open but silent: the real backend's latest run state would replace the routed run
    page.route_web_socket(re.compile(r".*/api/live.*"), lambda ws: None)
    page.reload()  # logs in again from the tab's token
    expect(page.locator("#live-run-id")).to_have_text("r-rest")
    expect(page.locator("#live-rest")).to_have_text("NOT confirmed at rest")
    expect(page.locator("#run-start")).to_be_disabled()
    expect(page.locator("#run-why")).to_contain_text("not measured at rest")
    page.click("#run-ack")  # the operator checked the cell
    expect(page.locator("#run-start")).to_be_enabled()
    run["summary"]["safety"]["at_rest"] = True
    page.reload()
    expect(page.locator("#live-rest")).to_have_text("at rest (measured)", timeout=STATE_TIMEOUT_MS)
    expect(page.locator("#run-start")).to_be_enabled()


def test_alarms_are_shown_with_their_levels(console, backend):
    # ftp75 with two limits the idling engine (~700 rpm) trips at once: a warning (the run goes on), then an
    # alarm after 0.3 s (a controlled safe stop: aborted)
    limits = [{"channel": "engine_speed_rpm", "level": "warning", "high": 400.0},
              {"channel": "engine_speed_rpm", "level": "alarm", "high": 500.0, "hold_s": 0.3}]
    r = backend.client().post("/api/scenarios",
                              json={"name": "ftp75-tight-limits", "body": {"cycle": "ftp75", "limits": limits}})
    assert r.status_code == 201, r.text
    c = console("operator")
    page = c.page
    page.reload()  # the scenario picker reads the list at login
    expect(page.locator("#run-start")).to_be_enabled(timeout=STATE_TIMEOUT_MS)
    page.select_option("#run-scenario", "ftp75-tight-limits")
    page.fill("#run-duration", "20")
    page.click("#run-start")
    expect(page.locator("#live-state")).to_have_attribute("data-state", "aborted", timeout=START_TIMEOUT_MS)
    expect(page.locator("#live-reason")).to_contain_text("alarm")
    items = page.locator("#alarm-list li")
    expect(items).to_have_count(2)
    expect(page.locator('#alarm-list li[data-level="warning"] .lvl')).to_have_text("WARNING")
    expect(page.locator('#alarm-list li[data-level="alarm"] .lvl')).to_have_class(re.compile("lvl-alarm"))
    expect(page.locator('#alarm-list li[data-level="alarm"]')).to_contain_text("engine_speed_rpm")
    expect(page.locator('#alarm-list li[data-level="alarm"]')).to_contain_text("rpm")  # value with its unit
    expect(page.locator("#alarm-badge")).to_contain_text("worst: ALARM")
    c.shot("alarms")
    # a page opened after the fault still shows it: the last run's trips from its summary
    later = console("viewer", "runs")
    expect(later.page.locator("#run-badge")).to_contain_text("aborted")
    expect(later.page.locator("#alarm-badge")).to_contain_text("2 alarms, worst: ALARM")


def test_bad_scenario_shows_the_message_at_its_field(console):
    c = console("operator", "scenarios")
    page = c.page
    page.click("#sc-new")
    page.click("#sc-example")  # the open-loop example: selector and duration filled, the pedal is changed below
    page.fill("#sc-f-name", "bad-pedal")
    page.fill("#sc-f-profile-pedal", "[[0, 0], [1, 2]]")  # pedal must lie in 0..1
    page.click("#sc-save")
    err = page.locator('[data-field="profile.pedal"] .field-error')
    expect(err).to_be_visible()
    expect(err).to_contain_text("0..1")
    c.shot("scenarios")
    page.fill("#sc-f-name", "bad name!")  # the name's pattern: a 422 at ["body", "name"]
    page.fill("#sc-f-profile-pedal", "[[0, 0], [1, 0.3]]")
    page.click("#sc-save")
    expect(page.locator('[data-field="name"] .field-error')).to_contain_text("pattern")
    expect(page.locator('[data-field="profile.pedal"] .field-error')).to_be_hidden()
    page.fill("#sc-f-name", "gentle-launch")
    page.click("#sc-save")
    expect(page.locator("#sc-general")).to_contain_text("Saved")
    expect(page.locator('#sc-table tr[data-name="gentle-launch"]')).to_have_count(1)


def test_bad_cycle_csv_shows_the_reason(console, tmp_path):
    c = console("operator", "cycles")
    page = c.page
    bad = tmp_path / "bad-cycle.csv"
    bad.write_text("time_s,speed_kmh\n0,0\n1,-5\n")
    page.set_input_files("#cy-file", str(bad))
    page.click("#cy-upload")
    msg = page.locator("#cy-import-msg")
    expect(msg).to_have_class(re.compile("msg-error"))
    expect(msg).to_contain_text("line 3")
    expect(msg).to_contain_text("negative speed")
    c.shot("cycles-rejected")
    good = tmp_path / "ramp.csv"
    good.write_text("time_s,speed_kmh\n0,0\n10,30\n20,30\n30,0\n")
    page.set_input_files("#cy-file", str(good))
    page.fill("#cy-name", "ramp-test")
    page.click("#cy-upload")
    expect(msg).to_contain_text("Imported ramp-test")
    expect(page.locator('#cy-table tr[data-name="ramp-test"]')).to_have_count(1)
    expect(page.locator("#cy-plot canvas")).to_have_count(1)
    c.shot("cycles")
    page.click("#cy-delete")
    page.click("#cy-delete")  # the second click confirms
    expect(page.locator('#cy-table tr[data-name="ramp-test"]')).to_have_count(0)


def test_console_takes_run_states_and_settable_values_from_the_contract(console):
    c = console("operator")
    states = json.dumps(list(contract.RUN_STATES))
    got = c.page.evaluate(f"""async () => {{
      const d = await import("/js/dom.js");  // the page's own module instance: what its views use
      return {{ active: [...d.ACTIVE_STATES], classes: Object.fromEntries({states}.map((s) => [s, d.stateClass(s)])) }};
    }}""")
    assert got["active"] == list(contract.RUN_ACTIVE)
    assert got["classes"] == {s: f"st-{kind}" for s, kind in contract.RUN_STATE_KIND.items()}
    forms = c.page.locator("#values-card .setval").evaluate_all(
        "fs => fs.map((f) => [f.dataset.name, f.querySelector('input').min, f.querySelector('input').max, "
        "f.textContent])")
    assert [f[:3] for f in forms] == [[s.name, f"{s.low:g}", f"{s.high:g}"] for s in contract.SETTABLE.values()]
    assert all(s.label in f[3] for s, f in zip(contract.SETTABLE.values(), forms, strict=True))


def test_schedule_editor_plots_before_saving(console):
    c = console("operator", "schedules")
    page = c.page
    page.click("#sd-new")
    expect(page.locator("#sd-plot canvas")).to_have_count(1)  # the preview, nothing saved yet
    page.fill("#sd-name", "ice-patch")
    page.fill("#sd-mu_left", "0, 1.0\n40, 3.0")  # mu must lie in 0.01..1.5
    page.click("#sd-save")
    expect(page.locator('[data-field="mu_left"] .field-error')).to_contain_text("0.01..1.5")
    page.fill("#sd-mu_left", "0, 1.0\n40, 1.0\n41, 0.1")
    page.fill("#sd-mu_right", "x")  # client-side: not a point
    expect(page.locator('[data-field="mu_right"] .field-error')).to_contain_text("line 1")
    page.fill("#sd-mu_right", "0, 1.0")
    page.click("#sd-save")
    expect(page.locator("#sd-general")).to_contain_text("Saved")
    expect(page.locator('#sd-table tr[data-name="ice-patch"]')).to_have_count(1)
    c.shot("schedules")


def test_new_forms_start_empty_and_store_only_what_was_entered(console, backend):
    """A new schedule saved empty-handed stores no segment; one with a µ series only stores no grade; the
    example comes on request only, and is stored as shown. A new scenario starts empty too: saved so, it is
    refused at its program field and nothing is stored."""
    api = backend.client()

    def stored(kind: str) -> dict:
        return {s["name"]: s["body"] for s in api.get(f"/api/{kind}").json()}

    c = console("operator", "schedules")
    page = c.page
    series = ("mu_left", "mu_right", "grade_pct")
    page.click("#sd-new")
    expect(page.locator("#sd-name")).to_have_value("")
    for key in series:
        expect(page.locator(f"#sd-{key}")).to_have_value("")
    page.click("#sd-save")  # nothing typed at all: the name is required
    expect(page.locator('[data-field="name"] .field-error')).to_be_visible()
    c.shot("schedules-new")
    page.fill("#sd-name", "empty-handed")
    page.click("#sd-save")
    expect(page.locator("#sd-general")).to_contain_text("Saved")
    assert all(not stored("schedules")["empty-handed"].get(key) for key in series)  # no segment: the default road
    page.click("#sd-new")
    page.fill("#sd-name", "split-mu-only")
    page.fill("#sd-mu_left", "0, 1.0\n10, 0.2")
    page.click("#sd-save")
    expect(page.locator("#sd-general")).to_contain_text("Saved")
    got = stored("schedules")["split-mu-only"]
    assert got["mu_left"] == [[0, 1.0], [10, 0.2]] and not got.get("mu_right") and not got.get("grade_pct")
    page.click("#sd-new")
    page.fill("#sd-name", "with-example")
    page.click("#sd-example")
    expect(page.locator("#sd-name")).to_have_value("with-example")  # what was typed stays
    expect(page.locator("#sd-grade_pct")).to_have_value("0, 0\n200, 8")
    assert "with-example" not in stored("schedules")  # inserted, not stored
    page.click("#sd-save")
    expect(page.locator("#sd-general")).to_contain_text("Saved")
    assert stored("schedules")["with-example"]["grade_pct"] == [[0, 0], [200, 8]]

    c.go("scenarios")
    page.click("#sc-new")
    for field in ("name", "description", "profile-pedal", "profile-selector", "duration_s", "events", "schedules"):
        expect(page.locator(f"#sc-f-{field}")).to_have_value("")
    page.fill("#sc-f-name", "empty-scenario")
    page.click("#sc-save")
    expect(page.locator('[data-field="program"] .field-error')).to_contain_text("exactly one test program")
    assert "empty-scenario" not in stored("scenarios")
    page.click("#sc-example")
    expect(page.locator("#sc-f-duration_s")).to_have_value("10")
    page.click("#sc-save")
    expect(page.locator("#sc-general")).to_contain_text("Saved")
    assert stored("scenarios")["empty-scenario"]["profile"]["selector"] == [[0, "D"]]


def test_finished_run_in_the_archive_with_summary_and_downloads(console, backend, tokens):
    api = backend.client()
    r = api.post("/api/runs", json={"scenario": "ftp75", "clock": "batch", "duration_s": 20})
    assert r.status_code == 201, r.text
    run_id = r.json()["id"]
    assert backend.wait_run(run_id)["state"] == "finished"
    c = console("viewer", "runs")  # reading the archive is a viewer's right
    page = c.page
    row = page.locator(f'#rn-table tr[data-run="{run_id}"]')
    expect(row).to_have_count(1)
    row.click()
    expect(page.locator("#rn-validity")).to_contain_text("VALID")
    summary = page.locator("#rn-summary")
    for text in ("Drive cycle", "max speed error", "Driveline validity", "Shifts", "Wheel slip", "Timing", "Safety"):
        expect(summary).to_contain_text(text)
    # the driveline validity items beside the EPA check: each with the API's verdict, its unit and limit
    driveline = api.get(f"/api/runs/{run_id}").json()["summary"]["driveline"]
    expect(page.locator("#rn-driveline")).to_have_text(driveline["verdict"].upper())
    for it in driveline["items"]:
        cell = page.locator(f'#rn-summary [data-item="{it["name"]}"]')
        expect(cell).to_have_attribute("data-verdict", it["verdict"])
        expect(cell).to_have_class(re.compile({"pass": "good", "fail": "bad"}.get(it["verdict"], "note")))
        if it["verdict"] != "not applicable":
            expect(cell).to_contain_text(f'{it["verdict"].upper()}: ')
            digits = {"N m": 1, "s": 1, "m": 3, "-": 3, "shifts": 0}[it["unit"]]  # runs.js DIGITS
            expect(cell).to_contain_text(f'(limit {it["limit"]:.{digits}f} {it["unit"]})')
    links = page.locator("#rn-downloads a")
    expect(links).to_have_count(4)
    kinds = set()
    for i in range(4):  # the browser's own downloads, of links with a ticket made on the click
        with page.expect_download(timeout=120_000) as got:
            links.nth(i).click()
        kinds.add(links.nth(i).get_attribute("data-kind"))
        url = got.value.url
        assert "ticket=" in url and "token=" not in url and tokens["viewer"] not in url, url
        assert got.value.failure() is None and Path(got.value.path()).stat().st_size > 100
        assert got.value.suggested_filename == f"{run_id}.{links.nth(i).get_attribute('data-kind')}"
    assert kinds == {"mcap", "rrd", "mf4", "csv"}
    rerun_link = re.compile(rf"^rerun {re.escape(backend.url)}/api/runs/{run_id}/rrd\?ticket=")
    expect(page.locator("#rn-rerun")).to_have_value(rerun_link)
    cmd = page.locator("#rn-rerun").input_value()
    with httpx.Client(timeout=120) as plain:  # what rerun does with the link: a GET without any header
        resp = plain.get(cmd.removeprefix("rerun "))
        assert resp.status_code == 200
        assert resp.content == (Path(backend.settings.runs_dir) / run_id / "run.rrd").read_bytes()
    page.wait_for_function("() => Number(document.querySelector('#rn-plot')?.dataset.points) > 100", timeout=60_000)
    expect(page.locator("#rn-plot canvas")).to_have_count(1)
    c.shot("runs")
    page.select_option("#rn-state", "aborted")  # the filter: this finished run is not aborted
    expect(row).to_have_count(0)
    page.select_option("#rn-state", "finished")
    expect(row).to_have_count(1)


def test_report_opens_from_the_runs_view_in_a_new_tab_and_prints_to_pdf(console, backend):
    api = backend.client()
    r = api.post("/api/runs", json={"scenario": "ftp75", "clock": "batch", "duration_s": 30})
    assert r.status_code == 201, r.text
    run_id = r.json()["id"]
    assert backend.wait_run(run_id)["state"] == "finished"
    c = console("viewer", "runs")
    page = c.page
    page.locator(f'#rn-table tr[data-run="{run_id}"]').click()
    with c.context.expect_page() as opened:
        page.click("#rn-report")
    report = opened.value
    report.on("pageerror", lambda e: c.errors.append(str(e)))
    figures = report.locator("section#plots figure svg")
    expect(figures).to_have_count(4, timeout=60_000)  # the tab shows "Making the report…" until the page is in
    assert report.url.startswith("blob:") and report.title() == f"Run report {run_id}"
    expect(report.locator("section#identity")).to_contain_text(api.get(f"/api/runs/{run_id}").json()["parameter_set_sha256"])
    report.emulate_media(media="print")
    for i in range(4):  # laid out on the printed page, not just present
        box = figures.nth(i).bounding_box()
        assert box is not None and box["width"] > 300 and box["height"] > 80, (i, box)
    pdf = report.pdf(format="A4", print_background=True)
    assert pdf.startswith(b"%PDF")
    pages = len(re.findall(rb"/Type\s*/Page\b", pdf))
    assert pages >= 5, pages  # a section a page: run, summary, validity, events, plots
    (SHOTS.parent / "report.pdf").write_bytes(pdf)
    report.close()


def test_viewer_is_not_offered_start_or_edit_controls(console, backend):
    c = console("viewer")
    page = c.page
    expect(page.locator("#who")).to_contain_text("viewer")
    for sel in ("#run-card", "#run-start", "#run-stop", "#run-scenario", "#values-card", "#sc-new", "#sd-new",
                "#cy-import", "#cy-upload", "#cal-form", "#cal-start"):
        assert page.locator(sel).count() == 0, f"{sel} is offered to a viewer"
    expect(page.locator("#estop")).to_be_visible()
    expect(page.locator("#estop")).to_be_enabled()
    c.shot("viewer")
    c.go("scenarios")
    page.click('#sc-table tr[data-name="ftp75"]')
    expect(page.locator("#sc-editor h2")).to_contain_text("ftp75")
    for sel in ("#sc-save", "#sc-validate", "#sc-copy", "#sc-delete", "#sc-apply-json"):
        assert page.locator(sel).count() == 0, f"{sel} is offered to a viewer"
    expect(page.locator("#estop")).to_be_visible()
    page.click("#estop")  # a viewer may press it: with no run it is answered (and latches), not refused
    expect(page.locator("#banner")).to_contain_text("no run in progress")
    expect(page.locator("#estop-latch")).to_be_visible()
    assert page.locator("#estop-reset").count() == 0
    reset_latch(backend)
    expect(page.locator("#estop-latch")).to_be_hidden()
    page.click("#logout")
    expect(page.locator("#login")).to_be_visible()
    assert page.evaluate("() => sessionStorage.getItem('til.token')") is None


def test_channel_picker_changes_chart_and_subscription(console):
    c = console("viewer")  # picking channels is reading: a viewer may
    page = c.page
    page.evaluate("() => localStorage.clear()")
    card = page.locator('#charts .chart-card[data-chart="Wheel slip"]')
    card.locator("summary").click()
    card.locator('input[value="pedal"]').check()
    expect(page.locator('#charts .chart-card[data-chart="Wheel slip"] .legend')).to_contain_text("pedal [-]")
    page.wait_for_function("() => window.__til.stats.subscribed.includes('pedal')")
    page.click("#chart-add")
    expect(page.locator("#charts .chart-card")).to_have_count(6)
    page.click("#chart-reset")
    expect(page.locator("#charts .chart-card")).to_have_count(5)
    page.wait_for_function("() => !window.__til.stats.subscribed.includes('pedal')")
    # a lost live link is shown, and the page reconnects by itself
    page.evaluate("() => { window.__til.socket.retryMs = 3000; window.__til.socket.ws.close(); }")
    expect(page.locator("#link-badge")).to_have_text("LIVE LINK LOST: retrying")
    expect(page.locator("#link-badge")).to_have_text("live: connected", timeout=STATE_TIMEOUT_MS)


def test_calibration_view_without_the_api_says_so(console, backend):
    c = console("operator", "calibration")
    page = c.page
    status = backend.client().get("/api/calibrations").status_code
    if status == 404:
        expect(page.locator("#cal-missing")).to_be_visible()
        expect(page.locator("#cal-missing")).to_contain_text("not available")
    else:  # the backend has it by now: the list is shown instead
        expect(page.locator("#cal-missing")).to_be_hidden()
        expect(page.locator("#cal-table")).to_be_visible()
    c.shot("calibration-api")


@pytest.fixture
def scratch_param_set():
    """A copy of the reference parameter set for a calibration to apply to (removed afterwards): the shipped
    one is never written by a test."""
    name = f"test-console-cal-{uuid.uuid4().hex[:8]}"
    shutil.copytree(PARAMS_DIR / "reference", PARAMS_DIR / name)
    try:
        yield name
    finally:
        shutil.rmtree(PARAMS_DIR / name, ignore_errors=True)


def test_calibration_from_the_page_runs_applies_and_cancels(console, backend, scratch_param_set):
    c = console("admin", "calibration")  # apply is the admin's (an operator is not offered it, below)
    page = c.page
    table = PARAMS_DIR / scratch_param_set / "torque_cut.json"
    overlay = backend.settings.data_dir / "params" / scratch_param_set / "torque_cut.json"
    before = table.read_bytes()
    page.select_option("#cal-paramset", scratch_param_set)
    page.select_option("#cal-search", "reduced")
    page.fill("#cal-shifts", "1-2")
    page.fill("#cal-pedals", "0.6, 0.6")  # the backend's 422: distinct pedals
    page.click("#cal-start")
    expect(page.locator("#cal-msg")).to_contain_text("distinct")
    page.fill("#cal-pedals", "0.6")
    page.click("#cal-start")
    expect(page.locator("#cal-state")).to_have_text(re.compile("queued|running"))
    expect(page.locator("#cal-apply")).to_be_disabled()
    expect(page.locator("#cal-state")).to_have_text("finished", timeout=START_TIMEOUT_MS)
    expect(page.locator("#cal-cases tbody tr")).to_have_count(1)
    expect(page.locator("#cal-cases")).to_contain_text("1-2")
    expect(page.locator("#cal-plot canvas")).to_have_count(1)
    assert not overlay.exists()  # nothing written before Apply
    operator = console("operator", "calibration")
    operator.page.locator("#cal-table tbody tr").first.click()
    expect(operator.page.locator("#cal-state")).to_have_text("finished")
    assert operator.page.locator("#cal-apply").count() == 0
    expect(operator.page.locator("#cal-detail")).to_contain_text("An admin applies")
    page.click("#cal-apply")
    page.click("#cal-apply")
    expect(page.locator("#cal-applied")).to_be_visible()
    assert table.read_bytes() == before and b"_provenance" in overlay.read_bytes()  # data, not the source tree
    c.shot("calibration")
    applied = overlay.read_bytes()
    page.click("#cal-start")  # a second one, cancelled from the page: nothing changes
    page.click("#cal-cancel")
    expect(page.locator("#cal-state")).to_have_text("cancelled", timeout=120_000)
    expect(page.locator("#cal-apply")).to_be_disabled()
    assert overlay.read_bytes() == applied and table.read_bytes() == before


def test_calibration_view_to_the_contract(console):
    """The calibration API as the issue specifies it, answered by the test (page.route), so the view is
    checked against the contract whether or not the backend has it yet."""
    job = {"id": 7, "state": "running", "progress": {"done": 1, "total": 4}, "error": None, "result": None,
           "applied": False}
    cases = [{"shift": s, "pedal": p, "cost_no_cut": 3.0 + i, "cost_standin": 2.0 + i / 2,
              "cost_calibrated": 1.0 + i / 4, "flare_rpm": 120.0 - 10 * i, "tie_up": 0.1, "depth": 0.4,
              "start_s": 0.05, "ramp_s": 0.12}
             for i, (s, p) in enumerate([("1-2", 0.3), ("1-2", 0.6), ("2-3", 0.3), ("2-3", 0.6)])]
    posted = []

    def handle(route):
        req = route.request
        path = req.url.split("/api", 1)[1].split("?")[0]
        if req.method == "POST":
            posted.append((path, req.post_data))
            if path.endswith("/apply"):
                job["applied"] = True
            return route.fulfill(status=201 if path.endswith("torque-cut") else 200, content_type="application/json",
                                 body=json.dumps({"id": 7, "state": "queued"} if path.endswith("torque-cut") else job))
        body = [job] if path == "/calibrations" else job
        return route.fulfill(status=200, content_type="application/json", body=json.dumps(body))

    c = console("admin", "live")
    page = c.page
    page.route(re.compile(r".*/api/calibrations.*"), handle)
    c.go("calibration")
    page.fill("#cal-pedals", "0.3, 0.6")
    page.fill("#cal-shifts", "1-2, 2-3")
    page.click("#cal-start")
    expect(page.locator("#cal-state")).to_have_text("running")
    assert json.loads(posted[0][1]) == {"pedals": [0.3, 0.6], "shifts": ["1-2", "2-3"], "parameter_set": "reference",
                                        "search": "full"}
    expect(page.locator("#cal-apply")).to_be_disabled()  # not before it finished
    job.update(state="finished", progress={"done": 4, "total": 4}, result={"wall_time_s": 42.0, "cases": cases})
    expect(page.locator("#cal-state")).to_have_text("finished", timeout=10_000)  # the view polls
    expect(page.locator("#cal-cases tbody tr")).to_have_count(4)
    expect(page.locator("#cal-plot canvas")).to_have_count(1)
    expect(page.locator("#cal-apply")).to_be_enabled()
    c.shot("calibration-contract")
    page.click("#cal-apply")  # the first click arms it (no modal dialog: it would block the E-stop)
    expect(page.locator("#cal-apply")).to_contain_text("Click again")
    assert not any(p.endswith("/apply") for p, _ in posted)
    page.click("#cal-apply")
    expect(page.locator("#cal-apply")).to_have_text("Applied")
    assert ("/calibrations/7/apply", None) in posted


def test_frame_decoder_and_live_buffer_follow_the_wire_format(console):
    """Frames made by the backend's own encoder, decoded by the page's: fields, the min/max layout, NaN as a
    gap, the overlap after a resubscribe, the fixed capacity, and a new run (time back to 0) starting afresh."""
    def frame(t, mn, mx, seq=0):
        mn, mx = np.array(mn, dtype=float), np.array(mx, dtype=float)
        raw = encode_frame(5, 100, seq, 2, 3, 1234.5, np.array(t), mn, mx)
        return base64.b64encode(raw).decode()

    nan = float("nan")
    frames = [frame([0.0, 0.025, 0.05], [[1, 10], [2, nan], [3, 30]], [[1.5, 11], [2.5, nan], [3.5, 31]]),
              frame([0.05, 0.075, 0.1], [[3, 30], [4, 40], [5, 50]], [[3.5, 31], [4.5, 41], [5.5, 51]], seq=1),
              frame([0.0], [[9, 90]], [[9.5, 91]], seq=2)]
    c = console("viewer")
    out = c.page.evaluate("""async (frames) => {
        const { decodeFrame } = await import('/js/live-socket.js');
        const { LiveBuffer } = await import('/js/charts.js');
        const bin = (b64) => Uint8Array.from(atob(b64), (ch) => ch.charCodeAt(0)).buffer;
        const f = decodeFrame(bin(frames[0]));
        const head = { C: f.C, n: f.n, seq: f.seq, framesDropped: f.framesDropped, bucketsDropped: f.bucketsDropped,
                       wallTime: f.wallTime, sub: f.sub, bucketTicks: f.bucketTicks, t: [...f.t],
                       min1: [...f.min[1]].map((v) => (Number.isNaN(v) ? "nan" : v)), max0: [...f.max[0]] };
        const buf = new LiveBuffer(4);
        buf.setChannels(['a', 'b']);
        buf.push(f, ['a', 'b']);
        buf.push(decodeFrame(bin(frames[1])), ['a', 'b']);
        const full = { x: [...buf.x], bmin: [...buf.ch.get('b').min], amax: [...buf.ch.get('a').max] };
        buf.push(decodeFrame(bin(frames[2])), ['a', 'b']);
        return { head, full, after: { x: [...buf.x], amin: [...buf.ch.get('a').min], resets: buf.resets } };
    }""", frames)
    assert out["head"] == {"C": 2, "n": 3, "seq": 0, "framesDropped": 2, "bucketsDropped": 3, "wallTime": 1234.5,
                           "sub": 5, "bucketTicks": 100, "t": [0.0, 0.025, 0.05], "min1": [10, "nan", 30],
                           "max0": [1.5, 2.5, 3.5]}
    # capacity 4: the oldest bucket went; 0.05 came twice (overlap) and is held once; NaN is a gap (null)
    assert out["full"] == {"x": [0.025, 0.05, 0.075, 0.1], "bmin": [None, 30, 40, 50], "amax": [2.5, 3.5, 4.5, 5.5]}
    assert out["after"] == {"x": [0.0], "amin": [9], "resets": 1}
