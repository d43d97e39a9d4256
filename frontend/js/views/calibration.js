// Torque-cut calibration (POST /api/calibrations/torque-cut, GET /api/calibrations[/{id}], cancel, apply).
// Written to the API contract of the calibration issue: where the backend does not have the routes yet, the
// view says so in words instead of failing. Progress is polled once a second while a job is queued/running.

import { api } from "../api.js";
import { staticPlot } from "../charts.js";
import { $, armed, clearMsg, el, fmt, showError, showOk } from "../dom.js";
import { can } from "../store.js";

const ACTIVE = new Set(["queued", "running"]);
let selected = null;
let timer = null;
let visible = false;

export function init() {
  const form = $("#cal-form");
  if (form) form.addEventListener("submit", (e) => { e.preventDefault(); start(); });
}

export function show() {
  visible = true;
  refresh();
  if (selected) open(selected);
}

export function hide() {
  visible = false;
  clearTimeout(timer);
}

function missing(e) {
  // a 404 / 405 on the collection itself: the routes are not there (detail "Not Found"), not a missing job
  const box = $("#cal-missing");
  box.hidden = false;
  box.textContent = `The calibration API is not available on this backend yet (${e.message}). ` +
    "This view starts torque-cut calibrations once the backend has /api/calibrations.";
  const b = $("#cal-start");
  if (b) b.disabled = true;
}

async function refresh() {
  const msg = $("#cal-msg");
  try {
    const list = await api("/calibrations");
    $("#cal-missing").hidden = true;
    const b = $("#cal-start");
    if (b) b.disabled = false;
    const tbody = $("#cal-table tbody");
    tbody.textContent = "";
    if (!list.length) tbody.append(el("tr", {}, el("td", { colspan: 4, class: "note" }, "no calibration yet")));
    for (const c of list) {
      const p = c.progress || {};
      tbody.append(el("tr", { dataset: { id: c.id }, class: String(c.id) === String(selected) ? "selected" : null, onclick: () => open(c.id) },
        el("td", {}, String(c.id)), el("td", {}, c.state), el("td", {}, p.total ? `${p.done}/${p.total}` : "—"),
        el("td", {}, c.applied ? "yes" : "no")));
    }
  } catch (e) {
    if (e.status === 404 || e.status === 405) missing(e);
    else showError(msg, e);
  }
}

function parsePedals(text) {
  const v = text.split(/[\s,;]+/).filter(Boolean).map(Number);
  if (!v.length || v.some((x) => !(x >= 0 && x <= 1))) throw new Error("Pedals: numbers in 0..1, e.g. 0.3, 0.6");
  return v;
}

async function start() {
  const msg = $("#cal-msg");
  clearMsg(msg);
  let body;
  try {
    body = { pedals: parsePedals($("#cal-pedals").value) };
    const shifts = $("#cal-shifts").value.split(/[\s,;]+/).filter(Boolean);
    if (shifts.some((s) => !/^\d-\d$/.test(s))) throw new Error('Shifts: like "1-2, 2-3" (empty: all)');
    if (shifts.length) body.shifts = shifts;
  } catch (e) {
    return showError(msg, e);
  }
  try {
    const job = await api("/calibrations/torque-cut", { method: "POST", json: body });
    showOk(msg, `Calibration ${job.id} ${job.state}.`);
    selected = job.id;
    await refresh();
    open(job.id);
  } catch (e) {
    if (e.status === 404 || e.status === 405) missing(e);
    else showError(msg, e, "Not started: ");
  }
}

async function open(id) {
  selected = id;
  clearTimeout(timer);
  for (const tr of document.querySelectorAll("#cal-table tbody tr")) tr.classList.toggle("selected", tr.dataset.id === String(id));
  const box = $("#cal-detail");
  let c;
  try {
    c = await api(`/calibrations/${encodeURIComponent(id)}`);
  } catch (e) {
    box.textContent = "";
    box.append(el("div", { class: "msg msg-error" }, e.message));
    return;
  }
  render(box, c);
  if (ACTIVE.has(c.state) && visible) {
    timer = setTimeout(() => { open(id); refresh(); }, 1000);
  }
}

function render(box, c) {
  box.textContent = "";
  const p = c.progress || { done: 0, total: 0 };
  const pct = p.total ? (100 * p.done) / p.total : 0;
  const msg = el("div", { class: "msg", hidden: true, id: "cal-detail-msg" });
  box.append(el("h2", {}, `Calibration ${c.id}`, el("span", { class: `state ${c.state === "finished" ? "st-done" : ACTIVE.has(c.state) ? "st-busy" : "st-bad"}`,
    id: "cal-state" }, c.state), c.applied ? el("span", { class: "state st-run" }, "applied") : null), // el() skips null
  el("div", { class: "progress", title: `${p.done} of ${p.total} cases` }, el("div", { style: `width:${pct}%` })),
  el("p", { class: "note" }, `${p.done ?? 0} of ${p.total ?? "?"} cases${c.result?.wall_time_s != null ? ` · wall time ${fmt(c.result.wall_time_s, 1, "s")}` : ""}`),
  ...(c.error ? [el("div", { class: "msg msg-error", id: "cal-error" }, `error: ${c.error}`)] : []), msg);
  if (can("operator")) {
    const buttons = el("div", { class: "buttons" });
    const apply = el("button", { type: "button", class: "primary", id: "cal-apply", disabled: c.state !== "finished" || c.applied || null,
      title: c.state !== "finished" ? "available once the calibration has finished" : c.applied ? "already applied" : "use these cut settings from the next run on",
      onclick: async (e) => {
        if (!armed(e.currentTarget, "Click again to apply (the next runs use it)")) return;
        try {
          await api(`/calibrations/${encodeURIComponent(c.id)}/apply`, { method: "POST" });
          showOk(msg, "Applied.");
          open(c.id);
          refresh();
        } catch (e) { showError(msg, e, "Not applied: "); }
      } }, c.applied ? "Applied" : "Apply");
    buttons.append(apply);
    if (ACTIVE.has(c.state)) {
      buttons.append(el("button", { type: "button", class: "warn", id: "cal-cancel", onclick: async () => {
        try {
          await api(`/calibrations/${encodeURIComponent(c.id)}/cancel`, { method: "POST" });
          open(c.id);
        } catch (e) { showError(msg, e, "Not cancelled: "); }
      } }, "Cancel"));
    }
    box.append(buttons);
  }
  const cases = c.result?.cases || [];
  if (!cases.length) return;
  const names = cases.map((k) => `${k.shift} @ ${k.pedal}`);
  box.append(el("h3", {}, "Shift quality cost per case (lower is better)"));
  const plot = el("div", { class: "plot", id: "cal-plot" });
  box.append(plot);
  const xs = cases.map((_, i) => i);
  staticPlot(plot, { label: "shift @ pedal", unit: "–", values: xs, names }, [
    { label: "no cut", unit: "cost", values: cases.map((k) => k.cost_no_cut), color: "#e57373" },
    { label: "stand-in cut", unit: "cost", values: cases.map((k) => k.cost_standin), color: "#ffb74d" },
    { label: "calibrated cut", unit: "cost", values: cases.map((k) => k.cost_calibrated), color: "#81c784" },
  ], { height: 260, dots: true, zoom: false });
  const head = ["shift", "pedal [–]", "cost: no cut", "stand-in", "calibrated", "flare [rpm]", "tie-up", "depth", "start [s]", "ramp [s]"];
  box.append(el("table", { class: "table", id: "cal-cases" }, el("thead", {}, el("tr", {}, ...head.map((h) => el("th", {}, h)))),
    el("tbody", {}, ...cases.map((k) => el("tr", {}, el("td", {}, k.shift), el("td", { class: "num" }, fmt(k.pedal, 2)),
      ...[k.cost_no_cut, k.cost_standin, k.cost_calibrated].map((v) => el("td", { class: "num" }, fmt(v, 3))),
      el("td", { class: "num" }, fmt(k.flare_rpm, 0)), el("td", { class: "num" }, typeof k.tie_up === "boolean" ? (k.tie_up ? "yes" : "no") : fmt(k.tie_up, 3)),
      el("td", { class: "num" }, fmt(k.depth, 3)), el("td", { class: "num" }, fmt(k.start_s, 3)), el("td", { class: "num" }, fmt(k.ramp_s, 3)))))));
}
