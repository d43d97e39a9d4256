// Shared state of the console: who is logged in, the current (or last) run and its alarms, the live link.
// The header and every view read it; the live socket and the REST answers write it. A tiny pub/sub, so
// a fault seen by one part of the page is shown by all of them.

import { roleAtLeast } from "./api.js";

const listeners = new Map();

export const state = {
  me: null, // {name, role}
  run: null, // {id, state, reason, scenario, clock, loading: what its load waits on (contract.LoadingProgress)}
  alarms: [], // alarms of the current / last run: {level, channel, value, low, high, sim_time_s, text}
  link: { status: "closed", detail: "" },
  timing: null, // the latest timing broadcast
  signals: new Map(), // name -> {name, unit, topic, description}
  estop: { latched: false, by: null, at: null, reason: null }, // the backend's e-stop latch
};

export function on(topic, fn) {
  if (!listeners.has(topic)) listeners.set(topic, new Set());
  listeners.get(topic).add(fn);
  return () => listeners.get(topic).delete(fn);
}

export function emit(topic, payload) {
  for (const fn of listeners.get(topic) || []) {
    try {
      fn(payload);
    } catch (e) {
      console.error(`listener of ${topic}:`, e);
    }
  }
}

// A run state from any source (live broadcast, POST /api/runs answer, GET /api/runs): a new run id clears
// the alarms of the previous run; anything else merges.
export function setRun(run) {
  if (!run || !run.id) return;
  const prev = state.run;
  if (!prev || prev.id !== run.id) {
    state.alarms = [];
    state.timing = null;
    emit("alarms", state.alarms);
  }
  state.run = { ...(prev && prev.id === run.id ? prev : {}), ...run };
  emit("run", state.run);
}

// The latch from any source (GET /api/health, the live "estop" message, the press's answer); a missing field
// reads as not latched. A new latching (a new `at`) is also an alarm of the run, so the Alarms card keeps it.
export function setEstop(e) {
  const next = { latched: e?.latched === true, by: e?.by ?? null, at: e?.at ?? null, reason: e?.reason ?? null };
  const prev = state.estop;
  state.estop = next;
  if (next.latched && !state.alarms.some((a) => a.kind === "estop" && a.at === next.at)) {
    const when = next.at ? new Date(next.at).toLocaleTimeString() : "";
    addAlarm({ level: "shutdown", kind: "estop", at: next.at,
      text: `E-STOP${next.by ? ` by ${next.by}` : ""}${when ? ` at ${when}` : ""}${next.reason ? ` (${next.reason})` : ""}` });
  }
  if (prev.latched !== next.latched || prev.at !== next.at) emit("estop", next);
}

// Whether an ended run is at rest, as its summary says (safety.at_rest, measured by the worker): never from
// the reason text. A run that never started moved nothing; one that started and has no summary is unknown.
export function restOf(r) {
  const sf = r.summary?.teardown?.safety || r.summary?.safety;
  if (typeof sf?.at_rest === "boolean") return sf.at_rest;
  return r.started_at == null;
}

export function addAlarm(alarm) {
  state.alarms.push(alarm);
  if (state.alarms.length > 200) state.alarms.shift(); // a chattering limit must not grow the page
  emit("alarms", state.alarms);
}

export function unitOf(name) {
  const s = state.signals.get(name);
  return s ? s.unit : "";
}

// What the logged-in user may do; controls a role may not use are removed (not just disabled).
export function can(role) {
  return !!state.me && roleAtLeast(state.me.role, role);
}

export function applyRole(root = document) {
  for (const node of root.querySelectorAll("[data-min-role]")) {
    if (!can(node.dataset.minRole)) node.remove();
  }
}
