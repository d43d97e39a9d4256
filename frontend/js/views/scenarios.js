// Scenarios: the library (read-only) and the stored ones; a structured editor with one field per part of
// the scenario schema (rt_worker/scenario.py). Point lists and other nested parts are JSON fields. A 422
// from the backend is shown beside the field its `loc` names (the longest matching field path).

import { api, locatedErrors } from "../api.js";
import { $, armed, clearMsg, el, parseJsonField, showError, showOk } from "../dom.js";
import { can } from "../store.js";
import { loadScenarios as refreshRunPicker } from "./live.js";
import { schedulePlot } from "./schedules.js";

let lists = { cycles: [], paramSets: [], schedules: [] };
let current = null; // {id, name, source, body}

// path: where the value sits in the body; kind: text | number | select | json; program: shown for that program only
const FIELDS = [
  { path: "description", label: "Description", kind: "text", full: true },
  { path: "parameter_set", label: "Parameter set", kind: "select", options: () => lists.paramSets },
  { path: "cycle", label: "Drive cycle (the driver model follows it)", kind: "select", options: () => lists.cycles, program: "cycle" },
  { path: "profile.pedal", label: "Pedal [[t s, 0..1], ...]", kind: "json", program: "profile" },
  { path: "profile.brake", label: "Brake [[t s, 0..1], ...]", kind: "json", program: "profile" },
  { path: "profile.selector", label: 'Selector [[t s, "P" | "R" | "N" | "D"], ...]', kind: "json", program: "profile" },
  { path: "duration_s", label: "Duration [s] (empty: the whole cycle)", kind: "number" },
  { path: "initial.speed_kmh", label: "Initial speed [km/h]", kind: "number" },
  { path: "initial.gear", label: "Initial gear (-1 R, 0 N/P, 1..6)", kind: "number" },
  { path: "recording.rate_hz", label: "Recording rate [Hz]", kind: "number" },
  { path: "events", label: "Events [{t_s, misfire | torque_pulse | force_gear}, ...]", kind: "json", full: true },
  { path: "output_hold", label: "Output dynos hold [[t s, ω rad/s], ...] (optional)", kind: "json" },
  { path: "overrides", label: 'Parameter overrides {"component.key": value}', kind: "json" },
  { path: "limits", label: "Extra limits [{channel, level, low, high, hold_s}, ...]", kind: "json", full: true },
];

// "Insert example" only (a new scenario starts empty): a gentle open-loop launch, pedal 0.3 from 1 s in D, 10 s
const EXAMPLE = { description: "", profile: { pedal: [[0, 0], [1, 0.3], [10, 0.3]], selector: [[0, "D"]] }, duration_s: 10 };

export function init() {
  const neu = $("#sc-new");
  if (neu) neu.addEventListener("click", () => edit({ id: null, name: "", source: "new", body: { description: "" } }));
}

export function show() {
  refresh();
}

async function refresh() {
  const msg = $("#sc-msg");
  clearMsg(msg);
  try {
    const [scs, cyc, ps, sd] = await Promise.all([api("/scenarios"), api("/cycles"), api("/parameter-sets"), api("/schedules")]);
    lists = { cycles: cyc.map((c) => c.name), paramSets: ps.map((p) => p.name), schedules: sd.map((s) => s.name) };
    const tbody = $("#sc-table tbody");
    tbody.textContent = "";
    for (const s of scs) {
      const tr = el("tr", { dataset: { name: s.name }, class: current?.name === s.name ? "selected" : null,
        onclick: () => edit(s) }, el("td", {}, s.name), el("td", {}, s.source), el("td", {}, s.description));
      tbody.append(tr);
    }
  } catch (e) {
    showError(msg, e);
  }
}

const getPath = (obj, path) => path.split(".").reduce((o, k) => (o == null ? undefined : o[k]), obj);
function setPath(obj, path, value) {
  const keys = path.split(".");
  let o = obj;
  for (const k of keys.slice(0, -1)) {
    if (o[k] == null || typeof o[k] !== "object") o[k] = {};
    o = o[k];
  }
  const last = keys[keys.length - 1];
  if (value === undefined) delete o[last];
  else o[last] = value;
}

function edit(sc) {
  current = { ...sc, body: structuredClone(sc.body || {}) };
  for (const tr of document.querySelectorAll("#sc-table tbody tr")) tr.classList.toggle("selected", tr.dataset.name === sc.name);
  const box = $("#sc-editor");
  box.textContent = "";
  const editable = can("operator") && sc.source !== "library";
  const ro = !editable;
  const body = current.body;
  const program = body.cycle != null ? "cycle" : "profile";
  box.append(el("h2", {}, sc.source === "new" ? "New scenario" : `Scenario ${sc.name}`,
    el("small", {}, sc.source === "library" ? "library: read-only (copy it to change it)" : sc.source === "user" ? `stored, id ${sc.id}` : "")));
  const general = el("div", { class: "msg", hidden: true, id: "sc-general" });
  const form = el("form", { class: "form-grid", id: "sc-form", onsubmit: (e) => e.preventDefault() });
  form.append(field("name", "Name", el("input", { id: "sc-f-name", value: sc.source === "new" ? "" : sc.name, disabled: ro,
    placeholder: "letters, digits, _ . - and spaces" })));
  const progSel = el("select", { id: "sc-f-program", disabled: ro },
    el("option", { value: "cycle", selected: program === "cycle" || null }, "drive cycle (driver model)"),
    el("option", { value: "profile", selected: program === "profile" || null }, "open-loop profile (pedal, brake)"));
  form.append(field("program", "Test program", progSel));
  for (const f of FIELDS) form.append(field(f.path, f.label, input(f, getPath(body, f.path), ro), f));
  form.append(schedulesField(body.schedules, ro));
  const showProgram = () => {
    for (const node of form.querySelectorAll("[data-program]")) node.hidden = node.dataset.program !== progSel.value;
  };
  progSel.addEventListener("change", showProgram);
  showProgram();
  const buttons = el("div", { class: "buttons" }); // above the fields: errors below never move them
  box.append(buttons, general, form);
  const raw = el("details", { class: "full" }, el("summary", {}, "Body as JSON"),
    el("textarea", { id: "sc-raw", rows: 12, disabled: ro }));
  raw.addEventListener("toggle", () => { if (raw.open) { try { raw.querySelector("textarea").value = JSON.stringify(collect(), null, 2); } catch { /* a field does not parse: keep */ } } });
  box.append(raw);
  if (editable) {
    buttons.append(el("button", { type: "button", class: "primary", id: "sc-save", onclick: () => save() }, sc.id ? "Save changes" : "Save new scenario"),
      el("button", { type: "button", id: "sc-validate", onclick: () => validate() }, "Validate"));
    buttons.append(el("button", { type: "button", id: "sc-apply-json", onclick: () => applyJson() }, "Apply JSON to the form"));
    if (sc.id) buttons.append(el("button", { type: "button", class: "danger", id: "sc-delete", onclick: remove }, "Delete"));
    if (sc.source === "new") {
      buttons.append(el("button", { type: "button", id: "sc-example", onclick: () => edit({ ...sc, name: $("#sc-f-name").value,
        body: structuredClone(EXAMPLE) }), title: "fills the fields with an example (replacing what is in them); nothing is stored before you save" },
      "Insert example"));
      box.insertBefore(el("p", { class: "note" }, "What is saved is what the fields show: a new scenario starts empty and needs a " +
        "name and one test program (a drive cycle, or a profile with its duration)."), form);
    }
  }
  if (can("operator") && sc.source !== "new") {
    buttons.append(el("button", { type: "button", id: "sc-copy", onclick: () => edit({ id: null, name: `${sc.name}-copy`,
      source: "new", body: { ...structuredClone(current.body), name: undefined } }) }, "Copy as new"));
  }
  if (sc.source === "new") $("#sc-f-name").value = sc.name;
}

function field(path, label, control, f = {}) {
  return el("div", { class: `field${f.full || f.kind === "json" ? " full" : ""}`, dataset: { field: path, ...(f.program ? { program: f.program } : {}) } },
    el("label", {}, label, control), el("div", { class: "field-error", hidden: true }));
}

function input(f, value, ro) {
  const id = `sc-f-${f.path.replace(/\./g, "-")}`;
  if (f.kind === "select") {
    const opts = f.options();
    const sel = el("select", { id, disabled: ro }, el("option", { value: "" }, f.path === "parameter_set" ? "default (reference)" : "—"));
    for (const o of new Set([...opts, ...(typeof value === "string" && value ? [value] : [])])) sel.append(el("option", { value: o, selected: o === value || null }, o));
    if (value && typeof value === "object") sel.append(el("option", { value: "__inline", selected: true }, `${value.name || "inline"} (inline samples)`));
    return sel;
  }
  if (f.kind === "json") {
    return el("textarea", { id, rows: value && JSON.stringify(value).length > 90 ? 4 : 2, disabled: ro,
      value: value === undefined ? "" : JSON.stringify(value) });
  }
  return el("input", { id, type: f.kind === "number" ? "number" : "text", step: "any", disabled: ro, value: value ?? "" });
}

function schedulesField(value, ro) {
  const sel = el("select", { id: "sc-f-schedules-ref", disabled: ro }, el("option", { value: "" }, "inline (below)"));
  for (const n of lists.schedules) sel.append(el("option", { value: n, selected: n === value || null }, `stored: ${n}`));
  const inline = typeof value === "object" && value ? value : undefined;
  const ta = el("textarea", { id: "sc-f-schedules", rows: 3, disabled: ro, value: inline ? JSON.stringify(inline) : "",
    placeholder: '{"basis": "time", "mu_left": [[0, 0.08]], "mu_right": [[0, 1.0]], "grade_pct": []}' });
  const plot = el("div", { class: "plot" });
  const draw = async () => {
    ta.hidden = !!sel.value;
    try {
      const body = sel.value ? (await api("/schedules")).find((s) => s.name === sel.value)?.body : parseJsonField(ta.value, "schedules");
      if (body) schedulePlot(plot, body, 170);
      else plot.textContent = "";
    } catch { plot.textContent = ""; }
  };
  sel.addEventListener("change", draw);
  ta.addEventListener("change", draw);
  setTimeout(draw);
  return el("div", { class: "field full", dataset: { field: "schedules" } },
    el("label", {}, "Split-µ / incline schedules (mu_left, mu_right [–], grade_pct [%] over time [s] or distance [m])", sel, ta),
    el("div", { class: "field-error", hidden: true }), plot);
}

// The body from the form, on top of the loaded body (keys the form does not know are kept).
function collect() {
  const body = structuredClone(current.body);
  delete body.name;
  const program = $("#sc-f-program").value;
  for (const f of FIELDS) {
    if (f.program && f.program !== program) {
      setPath(body, f.path.split(".")[0], undefined); // the other program's part goes: exactly one program
      continue;
    }
    const node = $(`#sc-f-${f.path.replace(/\./g, "-")}`);
    let v;
    if (f.kind === "json") v = parseJsonField(node.value, f.path);
    else if (f.kind === "number") v = node.value.trim() === "" ? undefined : Number(node.value);
    else if (f.kind === "select" && node.value === "__inline") continue; // inline cycle: unchanged
    else v = node.value === "" ? undefined : node.value;
    if (f.path === "description" && v === undefined) v = "";
    setPath(body, f.path, v);
  }
  for (const part of ["initial", "recording", "profile"]) {
    if (body[part] && typeof body[part] === "object" && !Object.keys(body[part]).length) delete body[part];
  }
  const ref = $("#sc-f-schedules-ref").value;
  body.schedules = ref || parseJsonField($("#sc-f-schedules").value, "schedules");
  if (body.schedules === undefined) delete body.schedules;
  return body;
}

function clearErrors() {
  for (const n of document.querySelectorAll("#sc-editor .field-error")) { n.hidden = true; n.textContent = ""; }
  for (const n of document.querySelectorAll("#sc-editor .has-error")) n.classList.remove("has-error");
  clearMsg($("#sc-general"));
}

function fieldError(path, text) {
  const box = document.querySelector(`#sc-editor [data-field="${CSS.escape(path)}"]`);
  if (!box) return false;
  box.classList.add("has-error");
  const err = box.querySelector(".field-error");
  err.hidden = false;
  err.textContent = err.textContent ? `${err.textContent}\n${text}` : text;
  return true;
}

// loc (below body.body) -> the longest prefix that is a field of the form, else the general box
function showErrors(e) {
  const general = [];
  const located = locatedErrors(e, ["body", "body"]);
  for (const { loc, msg } of located) {
    let shown = false;
    for (let n = loc.length; n > 0 && !shown; n--) {
      const path = loc.slice(0, n).join(".");
      const rest = loc.slice(n).join(".");
      if (document.querySelector(`#sc-editor [data-field="${CSS.escape(path)}"]`)) {
        shown = fieldError(path, rest ? `${rest}: ${msg}` : msg);
      }
    }
    // the model-level checks (exactly one program; a profile needs duration_s) have no field of their own
    if (!shown && loc.length === 0 && /program|duration_s/.test(msg)) shown = fieldError("program", msg);
    if (!shown) general.push(`${loc.join(".") || "scenario"}: ${msg}`);
  }
  if (!located.length) { // a text detail such as "name: a scenario 'x' exists already" (409)
    const m = /^(\w[\w.]*): (.*)$/s.exec(e.text || "");
    if (!(m && fieldError(m[1], m[2]))) general.push(e.message);
  }
  if (general.length) showError($("#sc-general"), new Error(general.join("\n")));
}

function formBody() {
  clearErrors();
  try {
    return { name: $("#sc-f-name").value.trim(), body: collect() };
  } catch (err) {
    const path = (err.message.split(":")[0] || "").trim();
    if (!fieldError(path, err.message)) showError($("#sc-general"), err);
    return null;
  }
}

async function save() {
  const item = formBody();
  if (!item) return;
  try {
    const out = current.id
      ? await api(`/scenarios/${current.id}`, { method: "PUT", json: item })
      : await api("/scenarios", { method: "POST", json: item });
    await refresh();
    edit(out);
    showOk($("#sc-general"), `Saved: scenario ${out.name} (id ${out.id}).`);
    refreshRunPicker();
  } catch (e) {
    showErrors(e);
  }
}

async function validate() {
  const item = formBody();
  if (!item) return;
  try {
    const v = await api("/scenarios/validate", { method: "POST", json: item });
    showOk($("#sc-general"), `Valid: ${v.name}, ${v.duration_s != null ? `${v.duration_s} s` : "the whole cycle"}, parameter set sha256 ${v.parameter_set_sha256.slice(0, 12)}…`);
  } catch (e) {
    showErrors(e);
  }
}

function applyJson() {
  try {
    const body = parseJsonField($("#sc-raw").value, "Body as JSON") || {};
    edit({ ...current, name: $("#sc-f-name").value, body });
  } catch (e) {
    showError($("#sc-general"), e);
  }
}

async function remove(e) {
  if (!armed(e.currentTarget, "Click again to delete (its runs keep their copy)")) return;
  try {
    await api(`/scenarios/${current.id}`, { method: "DELETE" });
    current = null;
    $("#sc-editor").textContent = "";
    await refresh();
    refreshRunPicker();
  } catch (e) {
    showError($("#sc-general"), e);
  }
}
