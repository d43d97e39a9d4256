// Drive cycles: the library and imported ones, a preview plot (drag to zoom, double-click to reset), and
// the CSV import (operator) with the backend's rejection reason ("line 3: ...") shown as it is.

import { api } from "../api.js";
import { staticPlot } from "../charts.js";
import { $, armed, clearMsg, el, fmt, showError, showOk } from "../dom.js";
import { can } from "../store.js";

let selected = null;

export function init() {
  const form = $("#cy-import");
  if (form) form.addEventListener("submit", (e) => { e.preventDefault(); upload(); });
}

export function show() {
  refresh();
}

async function refresh() {
  const msg = $("#cy-msg");
  clearMsg(msg);
  try {
    const list = await api("/cycles");
    const tbody = $("#cy-table tbody");
    tbody.textContent = "";
    for (const c of list) {
      tbody.append(el("tr", { dataset: { name: c.name }, class: c.name === selected ? "selected" : null, onclick: () => preview(c.name) },
        el("td", {}, c.name), el("td", {}, c.source), el("td", { class: "num" }, fmt(c.duration_s, 0)),
        el("td", { class: "num" }, fmt(c.distance_m / 1000, 2)), el("td", { class: "num" }, c.n_samples)));
    }
  } catch (e) {
    showError(msg, e);
  }
}

async function preview(name) {
  selected = name;
  for (const tr of document.querySelectorAll("#cy-table tbody tr")) tr.classList.toggle("selected", tr.dataset.name === name);
  const box = $("#cy-preview");
  box.textContent = "";
  const msg = el("div", { class: "msg", hidden: true });
  box.append(el("h2", {}, `Drive cycle ${name}`), msg);
  try {
    const c = await api(`/cycles/${encodeURIComponent(name)}`);
    const vmax = c.speed_kmh.reduce((m, v) => Math.max(m, v), 0);
    box.append(el("p", { class: "note" }, `${c.source}: ${fmt(c.duration_s, 0, "s")}, ${fmt(c.distance_m / 1000, 2, "km")}, ` +
      `max ${fmt(vmax, 1, "km/h")}, mean ${fmt((c.distance_m / c.duration_s) * 3.6, 1, "km/h")}, ${c.n_samples} samples. Drag to zoom, double-click to reset.`));
    const plot = el("div", { class: "plot", id: "cy-plot" });
    box.append(plot);
    staticPlot(plot, { label: "time", unit: "s", values: c.time_s }, [{ label: "speed", unit: "km/h", values: c.speed_kmh }], { height: 320 });
    if (can("operator") && c.source === "user") {
      box.append(el("div", { class: "buttons" }, el("button", { type: "button", class: "danger", id: "cy-delete", onclick: async (e) => {
        if (!armed(e.currentTarget, `Click again to delete ${name}`)) return;
        try {
          await api(`/cycles/${encodeURIComponent(name)}`, { method: "DELETE" });
          box.textContent = "";
          refresh();
        } catch (e) { showError(msg, e); }
      } }, "Delete")));
    }
  } catch (e) {
    showError(msg, e);
  }
}

async function upload() {
  const msg = $("#cy-import-msg");
  clearMsg(msg);
  const file = $("#cy-file").files[0];
  if (!file) return showError(msg, new Error("Choose a CSV file first."));
  const form = new FormData();
  form.append("file", file, file.name);
  const name = $("#cy-name").value.trim();
  if (name) form.append("name", name);
  const unit = $("#cy-unit").value;
  if (unit) form.append("speed_unit", unit);
  $("#cy-upload").disabled = true;
  try {
    const c = await api("/cycles", { method: "POST", form });
    showOk(msg, `Imported ${c.name}: ${fmt(c.duration_s, 0, "s")}, ${fmt(c.distance_m / 1000, 2, "km")}, ${c.n_samples} samples.`);
    await refresh();
    preview(c.name);
  } catch (e) {
    // the reason as the backend words it, with the field it concerns (file, name, speed_unit)
    showError(msg, new Error(`${file.name} rejected (HTTP ${e.status}): ${e.text.replace("<text>, ", "")}`));
  } finally {
    $("#cy-upload").disabled = false;
  }
}
