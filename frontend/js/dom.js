// Small DOM and formatting helpers shared by the views (no framework: the page is a handful of forms).

export const $ = (sel, root = document) => root.querySelector(sel);
export const $$ = (sel, root = document) => Array.from(root.querySelectorAll(sel));

// el("td", {class: "num", text: "3"}, child...) ; attributes starting with "on" are listeners
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v == null || v === false) continue;
    if (k === "text") node.textContent = v;
    else if (k === "class") node.className = v;
    else if (k === "dataset") Object.assign(node.dataset, v);
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else if (k === "value") node.value = v;
    else node.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children.flat()) {
    if (c == null || c === false) continue;
    node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return node;
}

// A number with its unit, "—" for missing values (NaN / null / undefined never print as "NaN").
export function fmt(v, digits = 1, unit = "") {
  if (v == null || typeof v !== "number" || !Number.isFinite(v)) return unit ? `— ${unit}` : "—";
  const s = v.toFixed(digits);
  return unit ? `${s} ${unit}` : s;
}

export function fmtTime(iso) {
  if (!iso) return "—";
  const d = new Date(iso);
  return Number.isNaN(d.getTime()) ? iso : d.toLocaleString();
}

// Show an error (ApiError or any Error) in a message box; the box stays until cleared or replaced.
export function showError(box, err, prefix = "") {
  if (!box) return;
  box.hidden = false;
  box.className = "msg msg-error";
  box.textContent = `${prefix}${err?.message || String(err)}`;
}

export function showOk(box, text) {
  if (!box) return;
  box.hidden = false;
  box.className = "msg msg-ok";
  box.textContent = text;
}

export function clearMsg(box) {
  if (!box) return;
  box.hidden = true;
  box.className = "msg";
  box.textContent = "";
}

// The worker/backend contract (GET /api/contract: run states, settable values and their ranges, the tick
// period), read once by app.js before any view starts; nothing here repeats what it says.
export const contract = { run_state_kind: {}, settable: [], tick_period_s: null };
export const ACTIVE_STATES = new Set();

export function setContract(c) {
  Object.assign(contract, c);
  ACTIVE_STATES.clear();
  for (const s of c.run_active) ACTIVE_STATES.add(s);
}

// A unit as shown: the schema's "-" (dimensionless) as an en dash.
export function displayUnit(unit) {
  return unit === "-" ? "–" : unit;
}

// Run state -> CSS class; text is always shown beside the colour (colour alone is not enough to read).
export function stateClass(state) {
  const kind = contract.run_state_kind[state];
  return kind ? `st-${kind}` : "st-idle";
}

export function stateBadge(state, reason = "") {
  return el("span", { class: `state ${stateClass(state)}`, title: reason || null,
    dataset: { state: state || "" } }, state || "—");
}

export async function copyText(text, button) {
  try {
    await navigator.clipboard.writeText(text);
    if (button) button.textContent = "Copied";
  } catch {
    // clipboard needs a secure context or permission: select the text so Ctrl+C works
    if (button) button.textContent = "Select + Ctrl+C";
  }
  if (button) setTimeout(() => { button.textContent = "Copy"; }, 1500);
}

// parse a JSON textarea; throws with a readable message
export function parseJsonField(text, what) {
  const t = text.trim();
  if (!t) return undefined;
  try {
    return JSON.parse(t);
  } catch (e) {
    throw new Error(`${what}: not valid JSON (${e.message})`);
  }
}

// A second click confirms (within 5 s). Not window.confirm(): a modal dialog blocks the whole page, the
// E-stop button and key included, for as long as it is open.
export function armed(button, question) {
  if (button.dataset.armed === "1") {
    delete button.dataset.armed;
    button.textContent = button.dataset.label;
    return true;
  }
  button.dataset.armed = "1";
  button.dataset.label = button.textContent;
  button.textContent = question;
  setTimeout(() => {
    if (button.dataset.armed === "1") { delete button.dataset.armed; button.textContent = button.dataset.label; }
  }, 5000);
  return false;
}
