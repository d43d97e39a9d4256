// The live view: run controls (operator), state and alarms, readouts, the driver's aid, road values
// during a run, and the strip charts (live-charts.js). Everything here follows the shared store, so the
// header and this view never disagree about the run's state.

import { api } from "../api.js";
import { $, ACTIVE_STATES, clearMsg, contract, displayUnit, el, fmt, showError, showOk, stateClass } from "../dom.js";
import { can, on, setRun, state, unitOf } from "../store.js";
import { DriverAid, TOL_KMH } from "./driver-aid.js";
import { LiveCharts } from "./live-charts.js";

let charts = null;
let aid = null;
let lastState = null;
let lastRunId = null;
let loadingTimer = null; // while a load waits: its seconds go on between the worker's loading messages
const PHASES = ["none", "fill", "torque", "inertia", "end"];
const SCENARIO_KEY = "til.liveScenario";

export function init(ctx) {
  charts = new LiveCharts($("#charts"), ctx.socket, Number($("#chart-window").value), readouts);
  aid = new DriverAid($("#aid-plot"), $("#aid-note"));
  $("#chart-window").addEventListener("change", (e) => charts.setWindow(Number(e.target.value)));
  $("#chart-add").addEventListener("click", () => charts.add());
  $("#chart-reset").addEventListener("click", () => charts.reset());
  if (can("operator")) initControls();
  on("run", onRun);
  on("estop", updateButtons);
  on("alarms", renderAlarms);
  on("timing", renderTiming);
  on("event", (ev) => logEvent(ev.action ? `${ev.action}${ev.user ? ` by ${ev.user}` : ""}` : ev.type,
    [ev.reason, ev.name != null ? `${ev.name} = ${ev.value}` : null].filter(Boolean).join(" · "), ev.sim_time_s));
  on("live-error", (m) => logEvent("live subscription refused", m.error));
  if (state.run) onRun(state.run);
  renderAlarms(state.alarms);
}

export function show() {
  charts?.setVisible(true);
  if (can("operator")) loadScenarios(); // someone may have stored one meanwhile
}
export function hide() { charts?.setVisible(false); }
export function onFrame(f, sub) { charts?.onFrame(f, sub); }

// ------------------------------------------------------------------------------------------ controls
function initControls() { // the scenario list is read by show(), each time the view is shown
  $("#run-start").addEventListener("click", startRun);
  $("#run-stop").addEventListener("click", stopRun);
  $("#run-ack").addEventListener("click", () => {
    if (state.run) state.run.restAck = true; // for this run only: the next one is judged by its own summary
    updateButtons();
  });
  $("#setval-forms").replaceChildren(...contract.settable.map(setValueForm));
  updateButtons();
}

// One value the contract says may be set during a run, with its range and unit.
function setValueForm(v) {
  const form = el("form", { class: "setval", dataset: { name: v.name } },
    el("label", {}, `${v.label} `, el("input", { type: "number", step: "any", min: v.low, max: v.high, required: true }),
      ` ${displayUnit(v.unit)}`),
    el("button", { type: "submit" }, "Set"));
  form.addEventListener("submit", (e) => { e.preventDefault(); setValue(form); });
  return form;
}

export async function loadScenarios() {
  const sel = $("#run-scenario");
  if (!sel) return;
  try {
    const list = await api("/scenarios");
    const want = sel.value || localStorage.getItem(SCENARIO_KEY) || "ftp75";
    sel.textContent = "";
    for (const source of ["library", "user"]) {
      const group = el("optgroup", { label: source === "library" ? "Library" : "Stored" });
      for (const s of list.filter((x) => x.source === source)) {
        group.append(el("option", { value: s.name, title: s.description }, `${s.name}${s.description ? ` — ${s.description.slice(0, 50)}` : ""}`));
      }
      if (group.children.length) sel.append(group);
    }
    sel.value = list.some((s) => s.name === want) ? want : list[0]?.name || "";
  } catch (e) {
    showError($("#run-msg"), e, "Cannot list the scenarios: ");
  }
}

async function startRun() {
  const msg = $("#run-msg");
  clearMsg(msg);
  const scenario = $("#run-scenario").value;
  const clock = document.querySelector("input[name=run-clock]:checked").value;
  const body = { scenario, clock };
  const d = $("#run-duration").value.trim();
  if (d !== "") {
    const v = Number(d);
    if (!(v > 0 && v <= 36000)) return showError(msg, new Error("Duration: a number of seconds in 0..36000, or empty for the whole scenario"));
    body.duration_s = v;
  }
  localStorage.setItem(SCENARIO_KEY, scenario);
  $("#run-start").disabled = true;
  try {
    const r = await api("/runs", { method: "POST", json: body });
    // the state itself is in the State card (it changes); this line only says what was asked for
    showOk(msg, `Run ${r.id} requested at ${new Date().toLocaleTimeString()}: ${r.scenario_name}, ${r.clock} clock, ` +
      `${r.duration_s ? `${r.duration_s} s` : "whole scenario"}.`);
    setRun({ id: r.id, state: r.state, reason: r.reason, scenario: r.scenario_name, clock: r.clock });
  } catch (e) {
    showError(msg, e, "Not started: ");
  } finally {
    updateButtons();
  }
}

async function stopRun() {
  const msg = $("#run-msg");
  const run = state.run;
  if (!run) return;
  try {
    const r = await api(`/runs/${encodeURIComponent(run.id)}/stop`, { method: "POST" });
    showOk(msg, r.effective ? `Stop requested for run ${r.run}: controlled safe stop` : `Stop: ${r.detail || "not effective"}`);
  } catch (e) {
    showError(msg, e, "Stop failed: ");
  }
}

async function setValue(form) {
  const msg = $("#values-msg");
  const name = form.dataset.name;
  const input = form.querySelector("input");
  const value = Number(input.value);
  const run = state.run;
  if (!run) return;
  try {
    await api(`/runs/${encodeURIComponent(run.id)}/values`, { method: "POST", json: { name, value } });
    showOk(msg, `${name} = ${value} ${unitOf(name)} from sim time ${fmt(charts.buffer.lastT, 1, "s")}`);
  } catch (e) {
    showError(msg, e, `${name} not set: `);
  }
}

// Why "Load and start" is not offered now, or null: a latched e-stop, an active run, or a last run that is
// not at rest (the backend refuses the first two anyway; the third is the operator's to check).
function startBlocked() {
  if (state.estop.latched) return "The E-stop is latched: reset it (the red bar at the top) before a run can start.";
  const run = state.run;
  if (!run) return null;
  if (ACTIVE_STATES.has(run.state)) return `Run ${run.id} is ${run.state}.`;
  if (run.atRest === undefined) return `Checking that the last run (${run.id}) ended at rest…`;
  if (run.atRest === false && !run.restAck) {
    return `The last run (${run.id}) was not measured at rest: check the cell before the next run.`;
  }
  return null;
}

function updateButtons() {
  const active = !!state.run && ACTIVE_STATES.has(state.run.state);
  const start = $("#run-start");
  const why = startBlocked();
  if (start) {
    start.disabled = why != null;
    start.title = why || "";
    $("#run-why").hidden = why == null;
    $("#run-why").textContent = why || "";
    $("#run-ack").hidden = !(state.run && !active && state.run.atRest === false && !state.run.restAck);
  }
  const stop = $("#run-stop");
  if (stop) stop.disabled = !active || state.run.state === "stopping";
  const running = !!state.run && (state.run.state === "running" || state.run.state === "ready");
  for (const b of document.querySelectorAll("#values-card button")) b.disabled = !running;
}

// ------------------------------------------------------------------------------------------ state
async function onRun(run) {
  const big = $("#live-state");
  big.textContent = run.state;
  big.className = `big-state ${stateClass(run.state)}`;
  big.dataset.state = run.state;
  $("#live-reason").textContent = run.reason || "";
  renderLoading(run.loading); // (null once loaded: the backend and the run message say so)
  const rest = $("#live-rest"); // from the summary's safety.at_rest only (store.js restOf), never the reason text
  rest.textContent = ACTIVE_STATES.has(run.state) ? "" : run.atRest === true ? "at rest (measured)"
    : run.atRest === false ? "NOT confirmed at rest" : "rest: checking…";
  rest.className = `reason${run.atRest === false ? " rest-no" : ""}`;
  rest.dataset.atRest = String(run.atRest ?? "");
  $("#live-run-id").textContent = run.id;
  $("#live-scenario").textContent = run.scenario || "—";
  $("#live-clock").textContent = run.clock || "—";
  if (run.id !== lastRunId) { // a new run: nothing of the previous one (timing, road overrides, events) may look current
    lastRunId = run.id;
    $("#ro-timing .ro-val").textContent = "—";
    $("#ro-overruns").textContent = "overruns: —";
    $("#ro-timing").className = "ro";
    for (const form of document.querySelectorAll("#values-card .setval")) form.reset();
    clearMsg($("#values-msg"));
    $("#event-list").textContent = ""; // this run's log: its own first event comes next
  }
  const key = `${run.id}:${run.state}`;
  if (key !== lastState) {
    lastState = key;
    logEvent(`run ${run.state}`, run.reason || "", null);
  }
  updateButtons();
  const detail = await aid.load(run.id);
  if (detail && state.run?.id === detail.id) {
    state.run.clock = detail.clock;
    $("#live-clock").textContent = detail.clock;
  }
}

// What a load waits on (the worker's stage, step of steps, the numba function it compiles), with a bar of the
// steps and its seconds, counted on here between messages.
function renderLoading(l) {
  clearInterval(loadingTimer);
  loadingTimer = null;
  const box = $("#live-loading");
  box.hidden = !l;
  if (!l) return;
  box.dataset.step = String(l.step);
  $("#live-loading-stage").textContent = l.stage;
  const bar = $("#live-loading-bar");
  bar.title = `stage ${l.step} of ${l.steps}`;
  bar.firstElementChild.style.width = `${(100 * l.step) / l.steps}%`;
  const since = performance.now();
  const detail = () => {
    const s = l.elapsed_s + (performance.now() - since) / 1000;
    $("#live-loading-detail").textContent = [`stage ${l.step} of ${l.steps}`,
      l.compiling ? `${l.functions_compiled} numba functions compiled` : null, `${fmt(s, 0, "s")} so far`]
      .filter(Boolean).join(" · ");
  };
  detail();
  loadingTimer = setInterval(detail, 1000);
}

function renderAlarms(alarms) {
  const list = $("#alarm-list");
  list.textContent = "";
  if (!alarms.length) return list.append(el("li", { class: "none" }, "none"));
  for (const a of [...alarms].reverse()) {
    list.append(el("li", { dataset: { level: a.level, kind: a.kind || "limit" } },
      el("span", { class: `lvl lvl-${a.level}` }, String(a.level).toUpperCase()), alarmText(a)));
  }
}

// an alarm broadcast, or a trip from a run's summary (safety.trips: the limit, without value and time)
export function alarmText(a) {
  if (a.text) return a.text;
  const unit = unitOf(a.channel);
  const lim = [a.low != null ? `low ${a.low}` : null, a.high != null ? `high ${a.high}` : null].filter(Boolean).join(", ");
  if (a.value === undefined) return `${a.channel} tripped its limit (${lim} ${unit})`;
  return `${a.channel} = ${fmt(a.value, 3, unit)} (limit ${lim} ${unit}) at ${fmt(a.sim_time_s, 2, "s")}`;
}

function renderTiming(t) {
  const box = $("#ro-timing");
  box.querySelector(".ro-val").textContent = `${fmt(t.p99_us, 0)} / ${fmt(t.max_us, 0)}`;
  $("#ro-overruns").textContent = `overruns: ${t.overruns ?? "—"} · p50 ${fmt(t.p50_us, 0)} · p99.9 ${fmt(t.p999_us, 0)} µs` +
    ` (period ${fmt(t.period_us, 0)} µs)`;
  box.className = `ro ${t.p99_us > (t.period_us || contract.tick_period_s * 1e6) || t.overruns > 0 ? "warn" : "good"}`;
}

function logEvent(what, detail, simTime) {
  const list = $("#event-list");
  const time = new Date().toLocaleTimeString();
  list.prepend(el("li", {}, `${time} `, el("b", {}, what), detail ? ` — ${detail}` : "",
    simTime != null ? ` (t = ${fmt(simTime, 2, "s")})` : ""));
  while (list.children.length > 60) list.lastChild.remove();
}

// ------------------------------------------------------------------------------------------ readouts
function setRo(id, text, cls = "") {
  const box = $(id);
  box.querySelector(".ro-val").textContent = text;
  box.className = `ro ${box.classList.contains("wide") ? "wide " : ""}${cls}`;
}

function readouts(buf) {
  const v = (n) => buf.latest(n);
  const mid = (n, d) => { const x = v(n); return x ? x.mid.toFixed(d) : "—"; };
  setRo("#ro-engine", mid("engine_speed_rpm", 0));
  const g = v("gear");
  setRo("#ro-gear", g ? (g.max < 0 ? "R" : g.max === 0 ? "N" : String(Math.round(g.max))) : "—");
  const ph = v("shift_phase");
  $("#ro-phase").textContent = `shift phase: ${ph ? PHASES[Math.round(ph.max)] ?? ph.max : "—"}`;
  setRo("#ro-speed", mid("vehicle_speed_kmh", 1));
  setRo("#ro-slip", `${mid("wheel_slip_left", 3)} / ${mid("wheel_slip_right", 3)}`);
  setRo("#ro-road", `${mid("mu_left", 2)} / ${mid("mu_right", 2)} · ${mid("grade_pct", 1)}`);
  $("#live-time").textContent = fmt(Number.isFinite(buf.lastT) ? buf.lastT : null, 2, "s");
  speedError(buf);
  const s = charts.stats;
  // a running run without frames: the readouts and charts are stale, and must say so
  const silentS = (performance.now() - charts.lastFrameAt) / 1000;
  const stale = state.run?.state === "running" && silentS > 2;
  $("#readouts").classList.toggle("stale", stale);
  const line = $("#live-stats");
  line.classList.toggle("bad", stale);
  line.textContent = (stale ? `NO LIVE DATA for ${silentS.toFixed(0)} s (${state.link.status}): the values shown are old · ` : "") +
    `chart updates ${s.updatesPerS.toFixed(0)}/s · ${s.frames} frames · ` +
    `latency ${fmt(s.latencyS == null ? null : s.latencyS * 1000, 0, "ms")} · frames dropped ${s.serverFramesDropped + s.seqGaps}`;
}

function speedError(buf) {
  const box = $("#ro-error");
  const veh = buf.latest("vehicle_speed_kmh");
  const sch = buf.latest("schedule_speed_kmh");
  const env = aid.envelope(buf.lastT);
  aid.update(buf);
  if (!veh || !sch) {
    setRo("#ro-error", "—");
    $("#ro-band").textContent = "no drive cycle";
    box.querySelector(".gauge-band").style.width = "0";
    return;
  }
  const err = veh.mid - sch.mid;
  // the band around the schedule at t: asymmetric where the schedule changes within ±1 s
  const lo = env ? env.lo - sch.mid : -TOL_KMH;
  const hi = env ? env.hi - sch.mid : TOL_KMH;
  const inBand = err >= lo && err <= hi;
  setRo("#ro-error", `${err >= 0 ? "+" : ""}${err.toFixed(2)}`, inBand ? "good" : "bad");
  $("#ro-band").textContent = `${inBand ? "in band" : "OUT OF BAND"}: ${lo.toFixed(2)} … +${hi.toFixed(2)} km/h`;
  // gauge: ±(2 × the band) around 0
  const span = Math.max(Math.abs(lo), Math.abs(hi), Math.abs(err)) * 1.3 || 1;
  const pos = (x) => `${((x + span) / (2 * span)) * 100}%`;
  const band = box.querySelector(".gauge-band");
  band.style.left = pos(lo);
  band.style.width = `${((hi - lo) / (2 * span)) * 100}%`;
  box.querySelector(".gauge-mark").style.left = pos(err);
}
