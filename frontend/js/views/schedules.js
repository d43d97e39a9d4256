// Split-µ and incline schedules (GET/POST/PUT /api/schedules): one point per line ("x, value"), plotted
// as the model applies them (piecewise linear, held before the first and after the last point; an
// empty list is the default: µ 1.0, grade 0 %) before anything is saved.

import { api, locatedErrors } from "../api.js";
import { $, armed, clearMsg, contract, displayUnit, el, fmtTime, showError, showOk } from "../dom.js";
import { staticPlot } from "../charts.js";
import { can } from "../store.js";

const COLORS = ["#4fc3f7", "#ffb74d", "#81c784", "#e57373"];

// The schedule's series: the values the contract says a run can follow (and be set to), with their ranges.
function seriesOf() {
  return contract.settable.map((v, i) => ({ key: v.name, label: v.label, unit: displayUnit(v.unit), def: v.default,
    low: v.low, high: v.high, color: COLORS[i % COLORS.length] }));
}
let current = null;
// "Insert example" only (a new schedule starts empty): an ice patch under the left wheel from 50 to 151 m,
// the right wheel on dry road, the grade ramping to 8 % at 200 m
const EXAMPLE = { basis: "distance", mu_left: [[0, 1.0], [50, 1.0], [51, 0.1], [150, 0.1], [151, 1.0]],
  mu_right: [[0, 1.0]], grade_pct: [[0, 0], [200, 8]] };

export function init() {
  const neu = $("#sd-new");
  if (neu) neu.addEventListener("click", () => edit({ id: null, name: "", body: { basis: "time" } }));
}

export function show() {
  refresh();
}

async function refresh() {
  const msg = $("#sd-msg");
  clearMsg(msg);
  try {
    const list = await api("/schedules");
    const tbody = $("#sd-table tbody");
    tbody.textContent = "";
    if (!list.length) tbody.append(el("tr", {}, el("td", { colspan: 3, class: "note" }, "none stored yet")));
    for (const s of list) {
      tbody.append(el("tr", { dataset: { name: s.name }, class: current?.id === s.id ? "selected" : null, onclick: () => edit(s),
        title: `updated ${fmtTime(s.updated_at)}` }, el("td", {}, s.name), el("td", {}, s.body.basis || "time"), el("td", {}, s.created_by || "")));
    }
  } catch (e) {
    showError(msg, e);
  }
}

function linear(points, x, def) {
  if (!points || !points.length) return def;
  if (x <= points[0][0]) return points[0][1];
  for (let i = 1; i < points.length; i++) {
    const [x1, y1] = points[i];
    if (x <= x1) {
      const [x0, y0] = points[i - 1];
      return y0 + ((x - x0) / (x1 - x0)) * (y1 - y0);
    }
  }
  return points[points.length - 1][1];
}

// Plot a schedule body into box: µ on the left axis, grade on the right, over its basis.
export function schedulePlot(box, body, height = 240) {
  const basis = body.basis === "distance" ? "distance" : "time";
  const xs = new Set([0]);
  const all = seriesOf();
  for (const s of all) for (const p of body[s.key] || []) if (Number.isFinite(p[0])) xs.add(p[0]);
  const last = Math.max(...xs);
  xs.add(last > 0 ? last * 1.15 : basis === "time" ? 60 : 500); // show the hold after the last point
  const x = [...xs].sort((a, b) => a - b);
  const series = all.map((s) => ({ label: `${s.label}${(body[s.key] || []).length ? "" : " (default)"}`, unit: s.unit,
    color: s.color, dash: (body[s.key] || []).length ? undefined : [4, 4], values: x.map((v) => linear(body[s.key], v, s.def)) }));
  return staticPlot(box, { label: basis, unit: basis === "time" ? "s" : "m", values: x }, series, { height });
}

function toLines(points) {
  return (points || []).map((p) => `${p[0]}, ${p[1]}`).join("\n");
}

// "x, value" per line -> [[x, value], ...]; throws "line n: ..." for the first bad line
function parseLines(text, key) {
  const out = [];
  text.split("\n").forEach((line, i) => {
    const t = line.trim();
    if (!t || t.startsWith("#")) return;
    const parts = t.split(/[\s,;]+/).filter(Boolean).map(Number);
    if (parts.length !== 2 || parts.some((v) => !Number.isFinite(v))) {
      throw Object.assign(new Error(`line ${i + 1}: two numbers expected ("x, value"), got "${t}"`), { key });
    }
    out.push(parts);
  });
  return out;
}

function edit(s) {
  current = s;
  for (const tr of document.querySelectorAll("#sd-table tbody tr")) tr.classList.toggle("selected", tr.dataset.name === s.name);
  const ro = !can("operator");
  const box = $("#sd-editor");
  box.textContent = "";
  const basis = el("select", { id: "sd-basis", disabled: ro }, el("option", { value: "time" }, "time [s]"),
    el("option", { value: "distance" }, "distance [m]"));
  basis.value = s.body.basis || "time";
  const fld = (key, label, control) => el("div", { class: "field", dataset: { field: key } }, el("label", {}, label, control),
    el("div", { class: "field-error", hidden: true }));
  const grid = el("div", { class: "form-grid" },
    fld("name", "Name", el("input", { id: "sd-name", value: s.name, disabled: ro,
      placeholder: "required: letters, digits, _ . - and spaces" })),
    fld("basis", "Basis (the x of every point)", basis),
    ...seriesOf().map((x) => fld(x.key, `${x.label} [${x.unit}]: one "x, value" per line (${x.low}..${x.high})`,
      el("textarea", { id: `sd-${x.key}`, rows: 6, disabled: ro, value: toLines(s.body[x.key]) }))));
  const plot = el("div", { class: "plot", id: "sd-plot" });
  const general = el("div", { class: "msg", hidden: true, id: "sd-general" });
  box.append(el("h2", {}, s.id ? `Schedule ${s.name}` : "New schedule", el("small", {}, s.id ? `id ${s.id}, a scenario uses it with "schedules": "${s.name}"` : "")));
  // the buttons above the fields: an error appearing or going (on blur) never moves them under the pointer
  if (!ro) {
    box.append(el("div", { class: "buttons" },
      el("button", { type: "button", class: "primary", id: "sd-save", onclick: save }, s.id ? "Save changes" : "Save new schedule"),
      s.id ? el("button", { type: "button", class: "danger", id: "sd-delete", onclick: remove }, "Delete")
        : el("button", { type: "button", id: "sd-example", onclick: () => edit({ ...s, name: $("#sd-name").value, body: EXAMPLE }),
          title: "fills the fields with an example (replacing what is in them); nothing is stored before you save" }, "Insert example")));
  }
  const defaults = seriesOf().map((x) => `${x.label} ${x.def} ${x.unit}`).join(", ");
  box.append(general, el("p", { class: "note", id: "sd-empty-note" }, `What is saved is what the fields show: a series left empty ` +
    `stores no point, and the run keeps its default there (${defaults}); a schedule with no point at all is the default road.`),
  grid, el("h3", {}, "Preview (as the model applies it)"), plot);
  let timer = null;
  grid.addEventListener("input", () => { clearTimeout(timer); timer = setTimeout(preview, 250); });
  grid.addEventListener("change", preview);
  preview();
}

// general: also the message box (a save's answer); the live preview clears the field errors only, so a
// preview that runs after a save does not wipe the save's answer
function clearErrors(general = true) {
  for (const n of document.querySelectorAll("#sd-editor .field-error")) { n.hidden = true; n.textContent = ""; }
  for (const n of document.querySelectorAll("#sd-editor .has-error")) n.classList.remove("has-error");
  if (general) clearMsg($("#sd-general"));
}

function fieldError(key, text) {
  const f = document.querySelector(`#sd-editor [data-field="${CSS.escape(String(key))}"]`);
  if (!f) return false;
  f.classList.add("has-error");
  const e = f.querySelector(".field-error");
  e.hidden = false;
  e.textContent = e.textContent ? `${e.textContent}\n${text}` : text;
  return true;
}

function collect() {
  const body = { basis: $("#sd-basis").value };
  for (const s of seriesOf()) body[s.key] = parseLines($(`#sd-${s.key}`).value, s.key);
  return body;
}

let drawn = null;
function preview() {
  clearErrors(false);
  try {
    const body = collect();
    const key = JSON.stringify(body);
    if (key === drawn && $("#sd-plot").childElementCount) return; // a change event after the input events
    drawn = key;
    schedulePlot($("#sd-plot"), body);
  } catch (e) {
    if (!fieldError(e.key, e.message)) showError($("#sd-general"), e);
  }
}

async function save() {
  clearErrors();
  let body;
  try {
    body = collect();
  } catch (e) {
    if (!fieldError(e.key, e.message)) showError($("#sd-general"), e);
    return;
  }
  const item = { name: $("#sd-name").value.trim(), body };
  try {
    const out = current.id ? await api(`/schedules/${current.id}`, { method: "PUT", json: item })
      : await api("/schedules", { method: "POST", json: item });
    await refresh();
    edit(out);
    showOk($("#sd-general"), `Saved: schedule ${out.name} (id ${out.id}).`);
  } catch (e) {
    const general = [];
    for (const { loc, msg } of locatedErrors(e, ["body", "body"])) {
      // ["mu_left", 2, 1] -> the mu_left field, "point 3"
      const where = typeof loc[1] === "number" ? `point ${loc[1] + 1}: ` : "";
      if (!fieldError(loc[0], `${where}${msg}`)) general.push(`${loc.join(".") || "schedule"}: ${msg}`);
    }
    if (!e.fieldErrors.length) {
      const m = /^(\w+): (.*)$/s.exec(e.text || "");
      if (!(m && fieldError(m[1], m[2]))) general.push(e.message);
    }
    if (general.length) showError($("#sd-general"), new Error(general.join("\n")));
  }
}

async function remove(e) {
  if (!armed(e.currentTarget, "Click again to delete (scenarios naming it stop validating)")) return;
  try {
    await api(`/schedules/${current.id}`, { method: "DELETE" });
    current = null;
    $("#sd-editor").textContent = "";
    refresh();
  } catch (e) {
    showError($("#sd-general"), e);
  }
}
