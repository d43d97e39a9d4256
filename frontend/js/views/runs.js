// The run archive: filters (scenario, result, clock, dates, who), a run's summary (cycle validity, driveline
// validity, shifts, slip, timing, safety, events), plots of its recorded data from the CSV export (drag to zoom), its
// printable report, the downloads and the rerun command. A download or the rerun link gets a short-lived ticket for
// its one file when it is used (api.js ticketUrl), never the token.

import { api, ticketUrl } from "../api.js";
import { staticPlot } from "../charts.js";
import { $, ACTIVE_STATES, clearMsg, copyText, el, fmt, fmtTime, showError, stateBadge } from "../dom.js";
import { on, state, unitOf } from "../store.js";
import { alarmText } from "./live.js";

const PLOT_DEFAULT = ["vehicle_speed_kmh", "schedule_speed_kmh", "engine_speed_rpm", "gear"];
let selected = null;
let visible = false;

export function init() {
  // a run that ends shows up in the list without a click
  on("run", (r) => { if (visible && !ACTIVE_STATES.has(r.state)) refresh(); });
  $("#rn-filters").addEventListener("submit", (e) => { e.preventDefault(); refresh(); });
  for (const id of ["#rn-state", "#rn-clock", "#rn-since", "#rn-until"]) $(id).addEventListener("change", refresh);
}

export function hide() {
  visible = false;
}

export async function show() {
  visible = true;
  refresh();
  try {
    const dl = $("#rn-scenarios");
    dl.textContent = "";
    for (const s of await api("/scenarios")) dl.append(el("option", { value: s.name }));
  } catch { /* the filter still takes free text */ }
}

function dayStart(value, end = false) {
  const [y, m, d] = value.split("-").map(Number);
  // the date is the operator's local day; the API compares in UTC
  return new Date(y, m - 1, d + (end ? 1 : 0)).toISOString();
}

async function refresh() {
  const msg = $("#rn-msg");
  clearMsg(msg);
  const q = new URLSearchParams({ limit: "200" });
  const add = (key, v) => { if (v) q.set(key, v); };
  add("scenario", $("#rn-scenario").value.trim());
  add("state", $("#rn-state").value);
  add("clock", $("#rn-clock").value);
  add("started_by", $("#rn-by").value.trim());
  if ($("#rn-since").value) q.set("since", dayStart($("#rn-since").value));
  if ($("#rn-until").value) q.set("until", dayStart($("#rn-until").value, true));
  try {
    const runs = await api(`/runs?${q}`);
    const tbody = $("#rn-table tbody");
    tbody.textContent = "";
    if (!runs.length) tbody.append(el("tr", {}, el("td", { colspan: 7, class: "note" }, "no run matches")));
    for (const r of runs) {
      tbody.append(el("tr", { dataset: { run: r.id }, class: r.id === selected ? "selected" : null, onclick: () => open(r.id) },
        el("td", {}, r.id), el("td", {}, r.scenario_name), el("td", {}, r.clock), el("td", {}, stateBadge(r.state, r.reason)),
        el("td", {}, r.reason), el("td", {}, r.started_by || ""), el("td", {}, fmtTime(r.started_at || r.created_at))));
    }
  } catch (e) {
    showError(msg, e);
  }
}

function card(title, ...rows) {
  return el("div", { class: "card" }, el("h3", {}, title), el("dl", { class: "kv" }, ...rows.flat()));
}
const kv = (k, v) => [el("dt", {}, k), el("dd", {}, v)];

function summaryCards(s) {
  const out = [];
  const c = s.cycle;
  if (c) {
    const ok = (c.violations ?? 0) === 0;
    out.push(card("Drive cycle", kv("cycle", c.name), kv("validity", el("b", { class: ok ? "good" : "bad", id: "rn-validity" },
      ok ? "VALID (EPA ±2 mph / ±1 s)" : `INVALID: ${c.violations} violation(s), ${fmt(c.violation_time_s, 1, "s")}`)),
    kv("max speed error", fmt(c.max_speed_error_kmh, 2, "km/h")), kv("RMSSE", fmt(c.rmsse_kmh, 2, "km/h")),
    (c.violation_list || []).slice(0, 8).map((v, i) => kv(`violation ${i + 1}`,
      `${fmt(v.start_s, 1)}–${fmt(v.end_s, 1, "s")} ${v.kind}, worst ${fmt(v.worst_excess_kmh, 2, "km/h")} beyond`))));
  }
  if (s.driveline) out.push(drivelineCard(s.driveline));
  out.push(card("Shifts", kv("shifts", `${s.shifts ?? "—"} (${s.upshifts ?? "—"} up, ${s.downshifts ?? "—"} down)`),
    kv("gears used", (s.gears_used || []).join(", ") || "—"), kv("final gear", s.final_gear ?? "—")));
  out.push(card("Wheel slip", kv("max left", fmt(s.max_slip?.left, 3, "(ratio)")), kv("max right", fmt(s.max_slip?.right, 3, "(ratio)"))));
  const t = s.timing || {};
  out.push(card("Timing", ...(t.p99_us != null ? [kv("lateness p50", fmt(t.p50_us, 0, "µs")), kv("p99", fmt(t.p99_us, 0, "µs")),
    kv("p99.9", fmt(t.p999_us, 0, "µs")), kv("max", fmt(t.max_us, 0, "µs")), kv("overruns", t.overruns ?? "—")]
    : [kv("clock", `${s.clock || "batch"}: not paced${t.ticks ? `, ${t.ticks} ticks` : ""}`)]),
  kv("sim / wall time", `${fmt(s.sim_time_s, 1, "s")} / ${fmt(s.wall_time_s, 1, "s")}`), kv("real-time factor", fmt(s.real_time_factor, 2))));
  const sf = s.teardown?.safety || s.safety || {};
  out.push(card("Safety", kv("safe stop", sf.safe_stop || "none"), kv("at rest", sf.at_rest ? "yes" : "no"),
    kv("trips", (sf.trips || []).map((x) => (typeof x === "string" ? x : `${String(x.level).toUpperCase()}: ${alarmText(x)}`)).join("; ") || "none"),
    kv("distance", fmt(s.distance_km, 3, "km")), kv("energy balance error", fmt((s.energy_balance_error ?? NaN) * 100, 3, "%")),
    kv("input drive at its peak rating", s.input_drive ? `${fmt(s.input_drive.peak_clipped_s, 3, "s")}${s.input_drive.warning ? " (pulse clipped)" : ""}` : "—")));
  return out;
}

// decimals per unit of a driveline validity item
const DIGITS = { "N m": 1, s: 1, m: 3, "-": 3, shifts: 0 };
const NA = "not applicable";

// the summary's `driveline` block (rt_worker/analysis/driveline_validity.py): per item its value, unit, limit,
// verdict and the time of the worst point
function drivelineCard(d) {
  const ok = d.verdict === "pass";
  return card("Driveline validity",
    kv("verdict", el("b", { class: ok ? "good" : "bad", id: "rn-driveline" }, ok ? "PASS" : "FAIL")),
    d.items.map((it) => {
      const dg = DIGITS[it.unit] ?? 2;
      const text = it.verdict === NA ? NA
        : `${it.verdict.toUpperCase()}: ${it.value == null ? "non-finite" : fmt(it.value, dg, it.unit)} (limit ${fmt(it.limit, dg, it.unit)})`
          + (it.t_s != null ? ` at ${fmt(it.t_s, 2, "s")}` : "")
          + (it.after_startup_t_s != null ? `; after start-up ${fmt(it.after_startup_nm, dg, it.unit)} at ${fmt(it.after_startup_t_s, 2, "s")}` : "");
      const cls = it.verdict === "pass" ? "good" : it.verdict === "fail" ? "bad" : "note";
      return kv(it.label, el("span", { class: cls, dataset: { item: it.name, verdict: it.verdict } }, text));
    }));
}

async function open(id) {
  selected = id;
  for (const tr of document.querySelectorAll("#rn-table tbody tr")) tr.classList.toggle("selected", tr.dataset.run === id);
  const box = $("#rn-detail");
  box.textContent = "";
  const msg = el("div", { class: "msg", hidden: true });
  box.append(msg);
  let r;
  try {
    r = await api(`/runs/${encodeURIComponent(id)}`);
  } catch (e) {
    return showError(msg, e);
  }
  box.append(el("h2", {}, `Run ${r.id}`, stateBadge(r.state, r.reason)),
    el("dl", { class: "kv", id: "rn-head" }, kv("scenario", r.scenario_name), kv("result", `${r.state}: ${r.reason || "—"}`),
      kv("clock", r.clock), kv("duration", r.duration_s ? fmt(r.duration_s, 1, "s") : "whole scenario"),
      kv("started", `${fmtTime(r.started_at)} by ${r.started_by || "—"}`), kv("ended", `${fmtTime(r.ended_at)}${r.stopped_by ? `, stopped by ${r.stopped_by}` : ""}`),
      kv("parameter set", `${r.scenario?.parameter_set || "reference"} (sha256 ${r.parameter_set_sha256.slice(0, 12)}…)`)));
  if (ACTIVE_STATES.has(r.state)) {
    box.append(el("p", { class: "note" }, "The run is in progress: its archive, summary and downloads come when it ends (see Live)."));
    return;
  }
  if (r.summary) box.append(el("div", { class: "summary", id: "rn-summary" }, ...summaryCards(r.summary)));
  else box.append(el("p", { class: "note" }, "No summary: the run ended without one (see the reason)."));
  const dl = r.downloads || {};
  if (Object.keys(dl).length) {
    const labels = { mcap: "MCAP archive", rrd: "rerun recording (.rrd)", mf4: "MF4 (ASAM MDF)", csv: "CSV (100 Hz)" };
    const dlMsg = el("div", { class: "msg", hidden: true });
    box.append(el("div", { class: "buttons" }, el("button", { type: "button", id: "rn-report", class: "primary",
      title: "the run's report in a new tab, to read, print or save as PDF", onclick: () => openReport(r.id, dlMsg) }, "Report")));
    box.append(el("h3", {}, "Downloads"), el("div", { class: "buttons", id: "rn-downloads" },
      ...Object.entries(dl).map(([k, path]) => el("a", { href: path, download: `${r.id}.${k}`, dataset: { kind: k },
        onclick: (e) => { e.preventDefault(); download(r.id, k, dlMsg); } }, labels[k] || k))), dlMsg);
    if (dl.rrd) {
      const input = el("input", { id: "rn-rerun", readonly: true, value: "rerun … (making a link)", onfocus: (e) => e.target.select() });
      const fresh = async () => { input.value = `rerun ${await ticketUrl(r.id, { kind: "rrd" }, true)}`; return input.value; };
      const btn = el("button", { type: "button", onclick: async () => copyText(await fresh(), btn) }, "Copy");
      box.append(el("h3", {}, "Open in rerun"), el("div", { class: "cmd" }, input, btn),
        el("p", { class: "note" }, "Paste into a terminal where rerun is installed (pip install rerun-sdk). The link holds a " +
          "ticket for this file, good for 5 minutes (not your token); Copy makes a fresh one."));
      fresh().catch((e) => { input.value = ""; showError(dlMsg, e, "rerun link: "); });
    }
    box.append(plotPanel(r));
  } else {
    box.append(el("p", { class: "note" }, "No archive for this run (it did not get as far as recording)."));
  }
  try {
    const actions = await api(`/runs/${encodeURIComponent(id)}/actions`);
    if (actions.length) {
      box.append(el("h3", {}, "Operator actions"), el("table", { class: "table" }, el("tbody", {}, ...actions.map((a) =>
        el("tr", {}, el("td", {}, fmtTime(a.at)), el("td", {}, a.user), el("td", {}, a.action), el("td", {}, JSON.stringify(a.detail)))))));
    }
  } catch (e) {
    box.append(el("div", { class: "msg msg-error" }, `actions: ${e.message}`));
  }
  const events = r.summary?.events || [];
  if (events.length) {
    box.append(el("h3", {}, "Events"), el("ul", { class: "events" }, ...events.map((e) =>
      el("li", {}, e.sim_time_s != null ? `t = ${fmt(e.sim_time_s, 2, "s")} ` : "", el("b", {}, e.type === "state" ? `${e.from} → ${e.to}` : e.type),
        e.reason ? ` — ${e.reason}` : "", e.level ? ` [${e.level}] ${e.channel} = ${fmt(e.value, 3, unitOf(e.channel))}` : ""))));
  }
}

// the CSV export as the Runs view offers it: 100 Hz, every channel
const DOWNLOAD_TICKETS = { csv: { kind: "csv", rate_hz: 100 } };

async function download(runId, kind, msg) {
  clearMsg(msg);
  try {
    const a = el("a", { href: await ticketUrl(runId, DOWNLOAD_TICKETS[kind] || { kind }), download: `${runId}.${kind}` });
    document.body.append(a);
    a.click(); // the browser's own download of the ticketed URL
    a.remove();
  } catch (e) {
    showError(msg, e, `${kind}: `);
  }
}

// The report (GET /api/runs/{id}/report) needs the token, which a new tab's own request would not carry: it is
// fetched here and shown in the new tab from a blob URL (the page is self-contained: nothing else to fetch).
async function openReport(runId, msg) {
  clearMsg(msg);
  const tab = window.open("", "_blank"); // in the click itself: a tab opened after the await would be a blocked pop-up
  if (!tab) return showError(msg, new Error("the browser blocked the new tab: allow pop-ups for this console"));
  tab.document.title = `Run report ${runId}`;
  tab.document.body.textContent = "Making the report…";
  try {
    const html = await api(`/runs/${encodeURIComponent(runId)}/report`);
    tab.location.href = URL.createObjectURL(new Blob([html], { type: "text/html" }));
  } catch (e) {
    tab.close();
    showError(msg, e, "report: ");
  }
}

function plotPanel(r) {
  const picks = new Set(PLOT_DEFAULT.filter((n) => n !== "schedule_speed_kmh" || r.summary?.cycle));
  const chooser = el("details", {}, el("summary", {}, "Channels"), el("div", { class: "picker", style: "position:static;width:auto" },
    ...[...state.signals.values()].filter((s) => s.name !== "time_s").map((s) => {
      const cb = el("input", { type: "checkbox", value: s.name, checked: picks.has(s.name) || null,
        onchange: () => (cb.checked ? picks.add(s.name) : picks.delete(s.name)) });
      return el("label", { title: s.description }, cb, ` ${s.name} [${s.unit}]`);
    })));
  const rate = el("select", { id: "rn-rate" }, ...[10, 20, 50, 100, 400].map((v) => el("option", { value: v, selected: v === 20 || null }, `${v} Hz`)));
  const plot = el("div", { class: "plot", id: "rn-plot" });
  const msg = el("div", { class: "msg", hidden: true });
  const draw = async () => {
    clearMsg(msg);
    if (!picks.size) return showError(msg, new Error("Pick at least one channel."));
    plot.textContent = "loading…";
    try {
      const text = await api(`/runs/${encodeURIComponent(r.id)}/csv?rate_hz=${rate.value}&channels=${[...picks].join(",")}`);
      const { cols, data } = parseCsv(text);
      staticPlot(plot, { label: "simulation time", unit: "s", values: data[0] },
        cols.slice(1).map((c, i) => ({ label: c, unit: unitOf(c), values: data[i + 1] })), { height: 320 });
      plot.dataset.points = String(data[0].length);
    } catch (e) {
      plot.textContent = "";
      showError(msg, e);
    }
  };
  const panel = el("div", { id: "rn-plot-panel" }, el("h3", {}, "Recorded data ", el("small", { class: "note" }, "drag to zoom, double-click to reset")),
    el("div", { class: "toolbar" }, chooser, el("label", {}, "Rate ", rate), el("button", { type: "button", id: "rn-plot-btn", onclick: draw }, "Plot")), msg, plot);
  setTimeout(draw);
  return panel;
}

// CSV of the export: a header of names, then numbers (empty = no value)
function parseCsv(text) {
  const lines = text.split("\n").filter((l) => l);
  const cols = lines[0].split(",");
  const data = cols.map(() => new Array(lines.length - 1));
  for (let i = 1; i < lines.length; i++) {
    const parts = lines[i].split(",");
    for (let c = 0; c < cols.length; c++) {
      const v = parts[c] === "" || parts[c] === undefined ? null : Number(parts[c]);
      data[c][i - 1] = Number.isFinite(v) ? v : null;
    }
  }
  return { cols, data };
}
