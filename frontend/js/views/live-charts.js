// The live strip charts: groups of channels the operator picks (saved in localStorage), one shared
// LiveBuffer, one subscription (the union of every chart's channels and the readouts'), and the redraw
// loop: requestAnimationFrame, drawing only when a frame brought new buckets.

import { LiveBuffer, StripChart } from "../charts.js";
import { el } from "../dom.js";
import { state } from "../store.js";

export const DEFAULT_GROUPS = [
  { title: "Speeds", channels: ["engine_speed_rpm", "turbine_speed_rpm", "vehicle_speed_kmh", "schedule_speed_kmh"] },
  { title: "Torques", channels: ["input_torque_airgap_nm", "engine_torque_mean_nm", "input_shaft_torque_nm",
    "halfshaft_torque_left_nm", "halfshaft_torque_right_nm"] },
  { title: "Wheel slip", channels: ["wheel_slip_left", "wheel_slip_right"] },
  { title: "Gear and shift phase", channels: ["gear", "gear_request", "shift_phase"] },
  { title: "Road: µ and grade", channels: ["mu_left", "mu_right", "grade_pct"] },
];
// the readouts need these whatever the charts show
export const READOUT_CHANNELS = ["engine_speed_rpm", "gear", "shift_phase", "vehicle_speed_kmh", "schedule_speed_kmh",
  "wheel_slip_left", "wheel_slip_right", "mu_left", "mu_right", "grade_pct"];
// 40 buckets/s of simulation time (25 ms, one worker block each): in real time every block completes a
// bucket, so a frame and a chart update can come 40 times a second (a bucket is sent once complete: fewer
// buckets per second would mean fewer updates). The min/max band keeps a torque pulse's peaks.
export const POINTS_PER_S = 40;
const MAX_FRAME_HZ = 60; // above the 40 blocks/s, so the frame rate is the worker's, not a cap of ours
const STORE_KEY = "til.liveCharts";

export class LiveCharts {
  // onTick(buffer): called about 5 times a second for the readouts
  constructor(box, socket, windowS, onTick) {
    this.box = box;
    this.socket = socket;
    this.windowS = windowS;
    this.onTick = onTick;
    this.buffer = new LiveBuffer(windowS * POINTS_PER_S);
    this.groups = this._load();
    this.charts = [];
    this.visible = true;
    this.drawn = -1;
    this.subNames = new Map(); // subscription id -> channel names in frame order
    // counters for tests and the benchmark (window.__til.stats)
    this.stats = { chartUpdates: 0, updatesPerS: 0, points: 0, frames: 0, buckets: 0, seqGaps: 0,
      serverFramesDropped: 0, latencyS: null, resets: 0, subscribed: [] };
    window.__til.stats = this.stats;
    this._rate = { t: performance.now(), n: 0 };
    this._lastTick = 0;
    this.lastFrameAt = 0; // performance.now() of the last frame: the readouts say when data stop coming
    this.build();
    this.subscribe();
    const loop = (now) => {
      requestAnimationFrame(loop);
      this._frame(now);
    };
    requestAnimationFrame(loop);
  }

  _load() {
    try {
      const g = JSON.parse(localStorage.getItem(STORE_KEY));
      if (Array.isArray(g) && g.every((x) => Array.isArray(x.channels))) return g;
    } catch { /* a broken entry: the defaults */ }
    return structuredClone(DEFAULT_GROUPS);
  }

  _save() {
    localStorage.setItem(STORE_KEY, JSON.stringify(this.groups));
  }

  _known(names) {
    return names.filter((n) => state.signals.size === 0 || state.signals.has(n));
  }

  _channelInfo(names) {
    return names.map((n) => ({ name: n, unit: state.signals.get(n)?.unit ?? "", description: state.signals.get(n)?.description }));
  }

  build() {
    for (const c of this.charts) c?.destroy();
    this.box.textContent = "";
    this.charts = this.groups.map((g, i) => this._card(g, i));
  }

  _card(group, index) {
    const picker = el("div", { class: "picker" });
    const byTopic = new Map();
    for (const s of state.signals.values()) {
      if (s.name === "time_s") continue;
      if (!byTopic.has(s.topic)) byTopic.set(s.topic, []);
      byTopic.get(s.topic).push(s);
    }
    for (const [topic, sigs] of byTopic) {
      picker.append(el("div", { class: "topic" }, topic));
      for (const s of sigs) {
        const cb = el("input", { type: "checkbox", value: s.name, checked: group.channels.includes(s.name) || null });
        cb.addEventListener("change", () => this._toggle(index, s.name, cb.checked));
        picker.append(el("label", { title: s.description }, cb, ` ${s.name} [${s.unit}]`));
      }
    }
    const card = el("div", { class: "chart-card", dataset: { chart: group.title } },
      el("div", { class: "chart-head" }, el("h3", {}, group.title),
        el("details", {}, el("summary", {}, "Channels"), picker),
        el("button", { type: "button", title: "remove this chart", onclick: () => this.remove(index) }, "✕")),
      el("div", { class: "legend" }), el("div", { class: "plot" }));
    this.box.append(card);
    const names = this._known(group.channels);
    if (!names.length) {
      card.querySelector(".plot").append(el("p", { class: "note" }, "No channels: pick some under Channels."));
      return null;
    }
    return new StripChart(card, this.buffer, this._channelInfo(names), this.windowS);
  }

  _toggle(index, name, on) {
    const g = this.groups[index];
    g.channels = on ? [...new Set([...g.channels, name])] : g.channels.filter((c) => c !== name);
    this._save();
    this.subscribe(); // first: the buffer must hold the channel before the chart refers to it
    const old = this.charts[index];
    const names = this._known(g.channels);
    if (old && names.length) old.setChannels(this._channelInfo(names));
    else this.build();
    this.drawn = -1;
  }

  add() {
    this.groups.push({ title: `Chart ${this.groups.length + 1}`, channels: [] });
    this._save();
    this.build();
  }

  remove(index) {
    this.groups.splice(index, 1);
    this._save();
    this.build();
    this.subscribe();
  }

  reset() {
    this.groups = structuredClone(DEFAULT_GROUPS);
    this._save();
    this.subscribe();
    this.build();
  }

  setWindow(s) {
    this.windowS = s;
    this.buffer.setCapacity(s * POINTS_PER_S);
    for (const c of this.charts) if (c) c.windowS = s;
    this.drawn = -1;
  }

  setVisible(v) {
    this.visible = v;
    this.drawn = -1; // redraw at once when shown (sizes may have changed while hidden)
  }

  subscribe() {
    const names = [...new Set([...READOUT_CHANNELS, ...this.groups.flatMap((g) => g.channels)])];
    const known = this._known(names);
    this.buffer.setChannels(known);
    this.stats.subscribed = known;
    this.socket.subscribe(known, POINTS_PER_S, MAX_FRAME_HZ);
  }

  onFrame(f, sub) {
    this.lastFrameAt = performance.now();
    let names = this.subNames.get(sub.subscription);
    if (!names) {
      this.subNames.clear();
      names = sub.channels.map((c) => c.name);
      this.subNames.set(sub.subscription, names);
    }
    this.buffer.push(f, names);
  }

  _frame(now) {
    const s = this.stats;
    if (now - this._rate.t >= 1000) {
      s.updatesPerS = (this._rate.n * 1000) / (now - this._rate.t);
      this._rate = { t: now, n: 0 };
    }
    if (this.visible && this.buffer.version !== this.drawn) {
      this.drawn = this.buffer.version;
      for (const c of this.charts) if (c) c.redraw();
      s.chartUpdates++;
      this._rate.n++;
    }
    if (now - this._lastTick >= 200) {
      this._lastTick = now;
      Object.assign(s, this.socket.stats, { points: this.buffer.x.length, resets: this.buffer.resets });
      if (this.visible) {
        for (const c of this.charts) if (c) c.updateLegend();
        this.onTick(this.buffer);
      }
    }
  }
}
