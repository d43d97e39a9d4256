// Torque-cut calibration: POST /api/calibrations/torque-cut, GET /api/calibrations[/{id}], .../cancel, .../apply.
// Progress is polled once a second while a job is queued or running; Apply is offered once it finished. A
// backend without these routes (404/405 on the list) is said so in words, and nothing else breaks.

import { api } from "../api.js";
import { staticPlot } from "../charts.js";
import { $, armed, clearMsg, el, fmt, fmtTime, showError, showOk } from "../dom.js";
import { can } from "../store.js";

const ACTIVE = new Set(["queued", "running"]);
const STATE_CLASS = { queued: "st-busy", running: "st-busy", finished: "st-done", failed: "st-bad", cancelled: "st-warn" };
let selected = null;
let timer = null;
let visible = false;

export function init() {
  const form = $("#cal-form");
  if (!form) return;
  form.addEventListener("submit", (e) => { e.preventDefault(); start(); });
  api("/parameter-sets").then((sets) => {
    const sel = $("#cal-paramset");
    sel.textContent = "";
    for (const p of sets) sel.append(el("option", { value: p.name, selected: p.name === "reference" || null }, p.name));
  }).catch((e) => showError($("#cal-msg"), e, "Cannot list the parameter sets: "));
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
  const box = $("#cal-missing");
  box.hidden = false;
  box.textContent = `The calibration API is not available on this backend (${e.message}). ` +
    "This view starts torque-cut calibrations once the backend has /api/calibrations.";
  const b = $("#cal-start");
  if (b) b.disabled = true;
}

async function refresh() {
  try {
    const list = await api("/calibrations");
    $("#cal-missing").hidden = true;
    const b = $("#cal-start");
    if (b) b.disabled = false;
    const tbody = $("#cal-table tbody");
    tbody.textContent = "";
    if (!list.length) tbody.append(el("tr", {}, el("td", { colspan: 5, class: "note" }, "no calibration yet")));
    for (const c of list) {
      const p = c.progress || {};
      tbody.append(el("tr", { dataset: { id: c.id }, class: String(c.id) === String(selected) ? "selected" : null, onclick: () => open(c.id),
        title: `started ${fmtTime(c.created_at)}` },
      el("td", {}, String(c.id)), el("td", {}, el("span", { class: `state ${STATE_CLASS[c.state] || ""}` }, c.state)),
      el("td", {}, p.total ? `${p.done}/${p.total}` : "—"), el("td", {}, c.applied ? "yes" : "no"), el("td", {}, c.created_by || "")));
    }
  } catch (e) {
    // 404/405 on the collection: the routes are not there (a missing job is a 404 on /{id}, handled in open)
    if (e.status === 404 || e.status === 405) missing(e);
    else showError($("#cal-msg"), e);
  }
}

function parsePedals(text) {
  const v = text.split(/[\s,;]+/).filter(Boolean).map(Number);
  if (!v.length || v.some((x) => !(x > 0 && x <= 1))) throw new Error("Pedals: numbers with 0 < pedal ≤ 1, e.g. 0.3, 0.6");
  return v;
}

async function start() {
  const msg = $("#cal-msg");
  clearMsg(msg);
  let body;
  try {
    body = { pedals: parsePedals($("#cal-pedals").value), parameter_set: $("#cal-paramset").value, search: $("#cal-search").value };
    const shifts = $("#cal-shifts").value.split(/[\s,;]+/).filter(Boolean);
    if (shifts.some((s) => !/^\d-\d$/.test(s))) throw new Error('Shifts: like "1-2, 2-3" (empty: all upshifts)');
    if (shifts.length) body.shifts = shifts;
  } catch (e) {
    return showError(msg, e);
  }
  try {
    const job = await api("/calibrations/torque-cut", { method: "POST", json: body });
    showOk(msg, `Calibration ${job.id} started (its state is on the right).`);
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
  if (selected !== id) return; // another one was picked meanwhile
  render(box, c);
  if (ACTIVE.has(c.state) && visible) timer = setTimeout(() => { open(id); refresh(); }, 1000);
}

async function post(c, action, msg, done) {
  try {
    await api(`/calibrations/${encodeURIComponent(c.id)}/${action}`, { method: "POST" });
    if (done) showOk(msg, done);
    open(c.id);
    refresh();
  } catch (e) {
    showError(msg, e, `${action}: `);
  }
}

function render(box, c) {
  box.textContent = "";
  const p = c.progress || { done: 0, total: 0 };
  const pct = p.total ? (100 * p.done) / p.total : 0;
  const req = c.request || {};
  const msg = el("div", { class: "msg", hidden: true, id: "cal-detail-msg" });
  box.append(el("h2", {}, `Calibration ${c.id}`, el("span", { class: `state ${STATE_CLASS[c.state] || ""}`, id: "cal-state" }, c.state),
    c.applied ? el("span", { class: "state st-run", id: "cal-applied" }, "applied") : null),
  el("div", { class: "progress", title: `${p.done} of ${p.total} cases` }, el("div", { style: `width:${pct}%` })),
  el("p", { class: "note" }, `${p.done ?? 0} of ${p.total || "?"} cases${c.result?.wall_time_s != null ? ` · wall time ${fmt(c.result.wall_time_s, 1, "s")}` : ""}` +
    ` · pedals ${(req.pedals || ["table's"]).join(", ")} · shifts ${(req.shifts || ["all"]).join(", ")} · parameter set ${req.parameter_set || "reference"}` +
    ` · ${req.search || "full"} search · by ${c.created_by || "—"} ${fmtTime(c.created_at)}` +
    (c.applied ? ` · applied by ${c.applied_by || "—"} ${fmtTime(c.applied_at)}` : "")),
  ...(c.error ? [el("div", { class: "msg msg-error", id: "cal-error" }, `error: ${c.error}`)] : []), msg);
  if (can("operator")) {
    // applying makes the table what the ECU reads: the admin's decision (an overlay in DATA, not the source tree)
    const apply = can("admin") ? el("button", { type: "button", class: "primary", id: "cal-apply", disabled: c.state !== "finished" || c.applied || null,
      title: c.state !== "finished" ? "available once the calibration has finished" : c.applied ? "already applied"
        : "make the calibrated table the one the ECU reads (DATA/params/<set>/torque_cut.json): the next runs use it",
      onclick: (e) => { if (armed(e.currentTarget, "Click again to apply (the next runs use it)")) post(c, "apply", msg, "Applied."); } },
    c.applied ? "Applied" : "Apply") : null;
    const buttons = el("div", { class: "buttons" }, apply,
      apply ? null : el("span", { class: "note" }, "An admin applies a finished calibration."));
    if (ACTIVE.has(c.state)) {
      buttons.append(el("button", { type: "button", class: "warn", id: "cal-cancel", onclick: () => post(c, "cancel", msg, "Cancel requested.") }, "Cancel"));
    }
    box.append(buttons);
  }
  const cases = c.result?.cases || [];
  if (!cases.length) return;
  // cost before/after per shift: the backend's per-shift means where it gives them, else each case
  const perShift = c.result.per_shift?.length ? c.result.per_shift : null;
  const rows = perShift ? perShift.map((s) => ({ name: s.shift, no: s.cost_no_cut_mean, st: s.cost_standin_mean, cal: s.cost_calibrated_mean }))
    : cases.map((k) => ({ name: `${k.shift} @ ${k.pedal}`, no: k.cost_no_cut, st: k.cost_standin, cal: k.cost_calibrated }));
  box.append(el("h3", {}, `Shift cost ${perShift ? "per shift (mean over the pedals)" : "per case"}: lower is better`));
  const plot = el("div", { class: "plot", id: "cal-plot" });
  box.append(plot);
  staticPlot(plot, { label: perShift ? "shift" : "shift @ pedal", unit: "–", values: rows.map((_, i) => i), names: rows.map((r) => r.name) }, [
    { label: "no cut", unit: "cost", values: rows.map((r) => r.no), color: "#e57373" },
    { label: "stand-in cut", unit: "cost", values: rows.map((r) => r.st), color: "#ffb74d" },
    { label: "calibrated cut", unit: "cost", values: rows.map((r) => r.cal), color: "#81c784" },
  ], { height: 240, dots: true, zoom: false });
  const head = ["shift", "pedal [–]", "cost: no cut", "stand-in", "calibrated", "flare [rpm]", "tie-up", "depth [fraction]", "start [s]", "ramp [s]"];
  const tieUp = (k) => (typeof k.tie_up === "boolean" ? `${k.tie_up ? "YES" : "no"}${k.tie_up_nm != null ? ` (${fmt(k.tie_up_nm, 0, "N m")})` : ""}` : fmt(k.tie_up, 3));
  box.append(el("table", { class: "table", id: "cal-cases" }, el("thead", {}, el("tr", {}, ...head.map((h) => el("th", {}, h)))),
    el("tbody", {}, ...cases.map((k) => el("tr", {}, el("td", {}, k.shift), el("td", { class: "num" }, fmt(k.pedal, 2)),
      ...[k.cost_no_cut, k.cost_standin, k.cost_calibrated].map((v) => el("td", { class: "num" }, fmt(v, 3))),
      el("td", { class: "num" }, fmt(k.flare_rpm, 0)), el("td", { class: `num${k.tie_up === true ? " bad" : ""}` }, tieUp(k)),
      el("td", { class: "num" }, fmt(k.depth, 3)), el("td", { class: "num" }, fmt(k.start_s, 3)), el("td", { class: "num" }, fmt(k.ramp_s, 3)))))));
}
