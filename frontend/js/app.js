// Console entry point: login, the header (run state, alarms, links, E-stop), routing between the views,
// and the one live WebSocket every view's state comes from.

import { api, getToken, setToken, setUnauthorizedHandler } from "./api.js";
import { $, $$, ACTIVE_STATES, clearMsg, setContract, showError, stateClass } from "./dom.js";
import { LiveSocket } from "./live-socket.js";
import { addAlarm, applyRole, emit, on, restOf, setEstop, setRun, state } from "./store.js";
import * as calibration from "./views/calibration.js";
import * as cycles from "./views/cycles.js";
import * as live from "./views/live.js";
import * as runs from "./views/runs.js";
import * as scenarios from "./views/scenarios.js";
import * as schedules from "./views/schedules.js";

const VIEWS = { live, scenarios, schedules, cycles, runs, calibration };
const started = new Set();
let current = null;
let socket = null;

// Tests and the benchmark read the page's counters here (chart updates, frames, heap-free state).
window.__til = { state, stats: {}, socket: null };

// ------------------------------------------------------------------------------------------ E-stop
// Any role may press it; no confirmation (an E-stop must never wait for a second click). Esc anywhere on
// the page presses it, also while typing in a field: the capture-phase listener sees the key first.
const ESTOP_KEY = "Escape";

async function estop(source) {
  if (!state.me) {
    banner("bad", "E-stop needs a login (any role): log in, or use the cell's hardware E-stop.");
    return;
  }
  const at = new Date().toLocaleTimeString();
  banner("bad", `E-STOP sent (${source}) at ${at}…`);
  try {
    const r = await api("/estop", { method: "POST" });
    if (r.latched) pollHealth(); // the latch's who and when
    const held = r.latched ? " Latched: no run starts until it is reset." : "";
    if (r.run && r.effective) {
      banner("bad", `E-STOP (${source}) at ${at}: run ${r.run} is brought to a fast safe stop. Watch the state.${held}`);
    } else if (r.run) {
      banner("bad", `E-STOP (${source}) at ${at}: run ${r.run}: ${r.detail || "not acknowledged"}.${held}`);
    } else {
      banner(r.latched ? "bad" : "info", `E-STOP (${source}) at ${at}: no run in progress` +
        `${r.detail ? ` (${r.detail})` : ""}.${held}`);
    }
    if (r.run) setTimeout(() => refreshRun(r.run), 1500); // in case the live link is down
  } catch (e) {
    banner("bad", `E-STOP REQUEST FAILED (${source}) at ${at}: ${e.message}. USE THE HARDWARE E-STOP.`);
  }
}

function banner(kind, text) {
  const b = $("#banner");
  b.hidden = false;
  b.className = `banner ${kind}`;
  b.textContent = text;
  const close = document.createElement("button");
  close.type = "button";
  close.textContent = "dismiss";
  close.style.marginLeft = "12px";
  close.onclick = () => { b.hidden = true; };
  b.append(close);
}
window.__til.banner = banner;

// ------------------------------------------------------------------------------------------ e-stop latch
function renderLatch(e) {
  const box = $("#estop-latch");
  box.hidden = !e.latched;
  if (!e.latched) return;
  const when = e.at ? new Date(e.at).toLocaleString() : "";
  $("#estop-latch-text").textContent = `E-STOP LATCHED${e.by ? ` by ${e.by}` : ""}${when ? ` at ${when}` : ""}` +
    `${e.reason ? ` (${e.reason})` : ""}: no run can start until it is reset.`;
}

async function resetEstop() {
  const msg = $("#estop-latch-msg");
  msg.textContent = "resetting…";
  try {
    setEstop(await api("/estop/reset", { method: "POST" }));
    msg.textContent = "";
  } catch (e) {
    msg.textContent = `Reset refused: ${e.text || e.message}`;
  }
}

// ------------------------------------------------------------------------------------------ header
function renderRun(run) {
  const b = $("#run-badge");
  if (!run) return;
  b.className = `badge ${stateClass(run.state)}`;
  b.dataset.state = run.state;
  b.textContent = `${run.scenario || run.scenario_name || "run"}: ${run.state}${run.reason ? ` — ${run.reason}` : ""}`;
  b.title = `run ${run.id}`;
}

function renderAlarms(alarms) {
  const b = $("#alarm-badge");
  const order = ["warning", "alarm", "shutdown", "error"];
  const worst = alarms.reduce((w, a) => (order.indexOf(a.level) > order.indexOf(w) ? a.level : w), "none");
  b.className = `badge lvl-${worst}`;
  b.textContent = alarms.length ? `${alarms.length} alarm${alarms.length > 1 ? "s" : ""}, worst: ${worst.toUpperCase()}`
    : "no alarms";
}

function renderLink({ status, detail }) {
  const b = $("#link-badge");
  b.className = `badge link-${status}`;
  b.textContent = { open: "live: connected", connecting: "live: connecting…", lost: "LIVE LINK LOST: retrying",
    unauthorized: "live: token refused", closed: "live: —" }[status] || status;
  b.title = detail || "";
}

async function pollHealth() {
  try {
    const h = await api("/health");
    setEstop(h.estop ?? { latched: h.estop_latched === true }); // a backend without the latch: not latched
    const w = $("#worker-badge");
    w.className = `badge ${h.worker.connected ? "link-open" : "link-lost"}`;
    w.textContent = h.worker.connected ? "worker: ok" : `WORKER LOST: ${h.worker.lost_reason || "not connected"}`;
    const run = state.run;
    const linkDown = state.link.status !== "open";
    if (h.active_run && (!run || run.id !== h.active_run || linkDown)) await refreshRun(h.active_run);
    else if (!h.active_run && run && ACTIVE_STATES.has(run.state) && linkDown) await refreshRun(run.id);
  } catch (e) {
    const w = $("#worker-badge");
    w.className = "badge link-lost";
    w.textContent = `BACKEND UNREACHABLE: ${e.text || e.message}`;
  }
}

async function refreshRun(id) {
  try {
    adoptRun(await api(`/runs/${encodeURIComponent(id)}`));
  } catch (e) {
    console.warn("refresh run:", e.message);
  }
}

// A run from REST: its state, and its alarms (while active: live.alarms; once ended: the summary's trips),
// so a page opened after a fault still shows it.
function adoptRun(r) {
  setRun({ id: r.id, state: r.state, reason: r.reason, scenario: r.scenario_name, clock: r.clock, loading: r.loading,
    atRest: ACTIVE_STATES.has(r.state) ? undefined : restOf(r) });
  const seen = (a) => state.alarms.some((x) => x.channel === a.channel && x.level === a.level);
  for (const a of r.live?.alarms || []) if (!seen(a)) addAlarm(a);
  for (const t of r.summary?.safety?.trips || []) if (typeof t === "object" && !seen(t)) addAlarm({ ...t });
}

// ------------------------------------------------------------------------------------------ live link
function onMessage(msg) {
  switch (msg.type) {
    case "run": {
      const known = state.run?.id === msg.id && state.run.scenario;
      const ended = !ACTIVE_STATES.has(msg.state);
      // its load's progress (null once loaded); a "loading" message without it leaves the last one shown
      const loading = "loading" in msg || msg.state !== "loading" ? { loading: msg.loading ?? null } : {};
      // an ended run's rest comes from its summary (REST), so until then it is not known
      setRun({ id: msg.id, state: msg.state, reason: msg.reason || "", ...(msg.scenario ? { scenario: msg.scenario } : {}),
        ...loading,
        ...(ended && state.run?.state !== msg.state ? { atRest: undefined } : {}) });
      if ((!known && !msg.scenario) || (ended && state.run.atRest === undefined)) refreshRun(msg.id);
      break;
    }
    case "estop":
      setEstop(msg);
      break;
    case "alarm":
      addAlarm(msg);
      break;
    case "timing":
      if (msg.run && state.run && msg.run !== state.run.id) break; // the replayed latest of an earlier run
      state.timing = msg;
      emit("timing", msg);
      break;
    case "event":
      emit("event", msg.event || {});
      break;
    case "error":
      if (!("reply_to" in msg)) addAlarm({ level: "error", text: `worker error: ${msg.error || JSON.stringify(msg)}` });
      else emit("live-error", msg);
      break;
    default:
      emit(msg.type, msg);
  }
}

// ------------------------------------------------------------------------------------------ routing
function route() {
  const name = (location.hash || "#live").slice(1).split("/")[0];
  const view = VIEWS[name] ? name : "live";
  for (const sec of $$("main > .view")) sec.hidden = sec.id !== `view-${view}`;
  for (const a of $$("#nav a")) a.classList.toggle("active", a.dataset.view === view);
  if (current && current !== view) VIEWS[current].hide?.();
  current = view;
  const ctx = { socket };
  if (!started.has(view)) {
    started.add(view);
    VIEWS[view].init(ctx);
  }
  VIEWS[view].show?.();
}

// ------------------------------------------------------------------------------------------ login
async function tryLogin(token) {
  setToken(token);
  try {
    state.me = await api("/me");
    return null;
  } catch (e) {
    if (e.status === 401 || e.status === 403) setToken(null); // a backend that is down keeps the token
    return e;
  }
}

async function start() {
  $("#login").hidden = true;
  $("#who").textContent = `${state.me.name} · ${state.me.role}`;
  $("#who").dataset.role = state.me.role;
  $("#logout").hidden = false;
  applyRole(document);
  if (!window.uPlot) {
    banner("bad", "The chart library did not load from /vendor/uplot (run `npm ci` in frontend/, or `make run`): " +
      "no charts. The E-stop and the run controls still work.");
    window.uPlot = function NoPlot() { this.setData = this.setSize = this.destroy = () => {}; }; // views keep working
    window.uPlot.paths = {};
  }
  try {
    setContract(await api("/contract"));
  } catch (e) {
    banner("bad", `Cannot read the worker contract (run states, settable ranges): ${e.message}`);
  }
  try {
    for (const s of await api("/signals")) state.signals.set(s.name, s);
  } catch (e) {
    banner("bad", `Cannot read the signal list: ${e.message}`);
  }
  socket = new LiveSocket(getToken(), {
    onFrame: (f, sub) => live.onFrame(f, sub),
    onMessage,
    onStatus: (status, detail = "") => { state.link = { status, detail }; emit("link", state.link); },
  });
  window.__til.socket = socket;
  started.add("live");
  live.init({ socket });
  socket.connect();
  try {
    const [last] = await api("/runs?limit=1");
    if (last && (!state.run || state.run.id === last.id)) adoptRun(last);
  } catch (e) {
    banner("bad", `Cannot read the run archive: ${e.message}`);
  }
  pollHealth();
  setInterval(pollHealth, 3000);
  window.addEventListener("hashchange", route);
  route();
}

function showLogin(err) {
  $("#login").hidden = false;
  $("#login-token").focus();
  if (err) showError($("#login-msg"), err);
}

function boot() {
  on("run", renderRun);
  on("alarms", renderAlarms);
  on("link", renderLink);
  on("estop", renderLatch);
  $("#estop").addEventListener("click", () => estop("button"));
  $("#estop-reset").addEventListener("click", resetEstop);
  window.addEventListener("keydown", (e) => {
    if (e.key === ESTOP_KEY && !e.repeat) {
      e.preventDefault();
      estop("Esc key");
    }
  }, { capture: true });
  $("#logout").addEventListener("click", () => {
    setToken(null);
    location.hash = "";
    location.reload(); // the cleanest way to drop every view's state and restore the removed controls
  });
  setUnauthorizedHandler(() => banner("bad", "The backend refused the token (revoked?): log out and log in again."));
  $("#login-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    clearMsg($("#login-msg"));
    const err = await tryLogin($("#login-token").value.trim());
    if (err) showLogin(err);
    else start();
  });
  const token = getToken();
  if (!token) return showLogin();
  $("#login-token").value = token; // a retry is one click when the backend was down
  tryLogin(token).then((err) => (err ? showLogin(err) : start()));
}

boot();
