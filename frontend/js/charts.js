// Charts on uPlot (loaded by index.html from /vendor/uplot as the global `uPlot`).
// LiveBuffer: one bounded sliding window of min/max buckets per channel, shared by every strip chart (a
// channel shown twice is stored once). Its arrays are preallocated-size plain arrays mutated in place, so
// uPlot.setData gets the same objects every redraw and memory stays flat however long the run is.

const U = () => window.uPlot;

export const COLORS = ["#4fc3f7", "#ffb74d", "#81c784", "#e57373", "#ba68c8", "#fff176", "#4db6ac", "#f06292",
  "#a1887f", "#90a4ae"];
export const DISCRETE = new Set(["gear", "gear_request", "shift_phase", "lockup_state", "selector",
  "tire_mode_left", "tire_mode_right", "torque_reduction_request", "misfire_cylinder"]);

const AXIS = { stroke: "#c8d0da", grid: { stroke: "#2a3440", width: 1 }, ticks: { stroke: "#2a3440" } };

export function alpha(hex, a) {
  const n = parseInt(hex.slice(1), 16);
  return `rgba(${n >> 16},${(n >> 8) & 255},${n & 255},${a})`;
}

export class LiveBuffer {
  constructor(capacity) {
    this.capacity = capacity;
    this.x = [];
    this.ch = new Map(); // name -> {min: [], max: []}
    this.version = 0; // bumped on every change: the redraw loop draws only when it moved
    this.resets = 0;
  }

  setChannels(names) {
    for (const name of [...this.ch.keys()]) if (!names.includes(name)) this.ch.delete(name);
    for (const name of names) {
      if (!this.ch.has(name)) {
        // a channel added mid-run has no past: null (a gap) for the buckets already held
        this.ch.set(name, { min: new Array(this.x.length).fill(null), max: new Array(this.x.length).fill(null) });
      }
    }
  }

  setCapacity(capacity) {
    this.capacity = capacity;
    const extra = this.x.length - capacity;
    if (extra > 0) {
      this.x.splice(0, extra);
      for (const c of this.ch.values()) { c.min.splice(0, extra); c.max.splice(0, extra); }
    }
    this.version++;
  }

  clear() {
    this.x.length = 0;
    for (const c of this.ch.values()) { c.min.length = 0; c.max.length = 0; }
    this.resets++;
    this.version++;
  }

  get lastT() {
    return this.x.length ? this.x[this.x.length - 1] : -Infinity;
  }

  // Append a decoded frame; names: the subscription's channels in frame order.
  push(f, names) {
    let first = 0;
    // time going back by more than a bucket is a new run (the worker restarts at 0): start afresh
    if (f.n && f.t[0] < this.lastT - 0.5) this.clear();
    const last = this.lastT;
    while (first < f.n && f.t[first] <= last) first++; // overlap after a resubscribe: already held
    const k = f.n - first;
    if (k <= 0) return;
    const cols = names.map((n) => this.ch.get(n));
    const over = this.x.length + k - this.capacity;
    if (over > 0) {
      // shift in place: the arrays keep their length (the capacity) once full
      const drop = Math.min(over, this.x.length);
      this._shift(this.x, drop);
      for (const c of this.ch.values()) { this._shift(c.min, drop); this._shift(c.max, drop); }
    }
    const start = Math.max(first, f.n - this.capacity);
    for (let i = start; i < f.n; i++) {
      this.x.push(f.t[i]);
      for (let c = 0; c < cols.length; c++) {
        const col = cols[c];
        if (!col) continue;
        const lo = f.min[c][i], hi = f.max[c][i];
        col.min.push(lo === lo ? lo : null); // NaN (no value, e.g. no cycle) -> null: a gap, not a 0
        col.max.push(hi === hi ? hi : null);
      }
    }
    // a buffer channel this frame does not carry (frames of the previous subscription, until the new one
    // answers): a gap, so every array stays as long as x
    for (const col of this.ch.values()) {
      while (col.min.length < this.x.length) { col.min.push(null); col.max.push(null); }
    }
    this.version++;
  }

  _shift(a, k) {
    a.copyWithin(0, k);
    a.length -= k;
  }

  // the newest bucket of a channel: {min, max, mid} or null
  latest(name) {
    const c = this.ch.get(name);
    if (!c || !c.max.length) return null;
    const i = c.max.length - 1;
    const lo = c.min[i], hi = c.max[i];
    if (lo == null || hi == null) return null;
    return { min: lo, max: hi, mid: (lo + hi) / 2 };
  }
}

// Axes: one scale per unit, the first on the left, the others on the right.
function unitAxes(units) {
  return units.map((unit, i) => ({ ...AXIS, scale: unit, side: i === 0 ? 3 : 1, label: `[${unit}]`,
    grid: i === 0 ? AXIS.grid : { show: false }, size: 56, labelSize: 16 }));
}

let stepped = null;
function pathsFor(name) {
  if (!DISCRETE.has(name)) return undefined;
  stepped = stepped || U().paths.stepped({ align: 1 });
  return stepped;
}

// A live strip chart of some channels of a LiveBuffer, max and min drawn with the band between them.
export class StripChart {
  // channels: [{name, unit, description}]
  constructor(container, buffer, channels, windowS, height = 190) {
    this.box = container;
    this.buf = buffer;
    this.windowS = windowS;
    this.height = height;
    this.legendBox = container.querySelector(".legend");
    this.plotBox = container.querySelector(".plot");
    this.setChannels(channels);
    this.ro = new ResizeObserver(() => this.u && this.u.setSize({ width: this._width(), height: this.height }));
    this.ro.observe(this.plotBox);
  }

  _width() {
    return Math.max(200, this.plotBox.clientWidth);
  }

  setChannels(channels) {
    this.channels = channels;
    if (this.u) this.u.destroy();
    const units = [...new Set(channels.map((c) => c.unit))];
    const series = [{ label: "t" }];
    const bands = [];
    channels.forEach((c, i) => {
      const color = COLORS[i % COLORS.length];
      const paths = pathsFor(c.name);
      series.push({ label: `${c.name} max`, scale: c.unit, stroke: color, width: 1, paths, points: { show: false } });
      series.push({ label: `${c.name} min`, scale: c.unit, stroke: color, width: 1, paths, points: { show: false } });
      bands.push({ series: [series.length - 2, series.length - 1], fill: alpha(color, 0.3) });
    });
    const opts = {
      width: this._width(), height: this.height, pxAlign: 0,
      legend: { show: false }, cursor: { drag: { x: false, y: false }, points: { show: false } },
      scales: { x: { time: false, range: () => { const t = this.buf.lastT;
        return Number.isFinite(t) ? [Math.max(0, t - this.windowS), Math.max(t, this.windowS)] : [0, this.windowS]; } } },
      axes: [{ ...AXIS, label: "simulation time [s]", labelSize: 16 }, ...unitAxes(units)],
      series, bands,
    };
    this.data = this._dataRefs();
    this.u = new (U())(opts, this.data, this.plotBox);
    this._legend();
  }

  _dataRefs() {
    const d = [this.buf.x];
    for (const c of this.channels) {
      const col = this.buf.ch.get(c.name);
      d.push(col ? col.max : [], col ? col.min : []);
    }
    return d;
  }

  _legend() {
    if (!this.legendBox) return;
    this.legendBox.textContent = "";
    this.values = this.channels.map((c, i) => {
      const v = document.createElement("span");
      v.className = "lg-val";
      const item = document.createElement("span");
      item.className = "lg-item";
      item.title = c.description || "";
      item.innerHTML = `<i style="background:${COLORS[i % COLORS.length]}"></i>`;
      item.append(`${c.name} [${c.unit}] `, v);
      this.legendBox.append(item);
      return v;
    });
  }

  redraw() {
    this.data = this._dataRefs(); // cheap: a new outer array of the same (shared) series arrays
    this.u.setData(this.data);
  }

  updateLegend() {
    this.channels.forEach((c, i) => {
      const v = this.buf.latest(c.name);
      this.values[i].textContent = v == null ? "—" : fmtNum(v.mid);
    });
  }

  destroy() {
    this.ro.disconnect();
    this.u.destroy();
  }
}

export function fmtNum(v) {
  const a = Math.abs(v);
  return a >= 1000 ? v.toFixed(0) : a >= 10 ? v.toFixed(1) : a >= 1 ? v.toFixed(2) : v.toFixed(3);
}

// A plot of finished data (cycles, runs, schedules, calibration) with drag-to-zoom on x (double-click
// resets). series: [{label, unit, values, color?, dash?}]; x: {label, unit, values, names?}.
// dots: markers only (a value per category, e.g. per shift), x.names label the integer ticks.
export function staticPlot(container, x, series, { height = 260, dots = false, zoom = true } = {}) {
  if (container._uplot) { container._uplot.destroy(); container._ro.disconnect(); }
  container.textContent = "";
  const units = [...new Set(series.map((s) => s.unit))];
  const xAxis = { ...AXIS, label: `${x.label} [${x.unit}]`, labelSize: 16 };
  if (x.names) {
    xAxis.values = (u, ticks) => ticks.map((t) => (Number.isInteger(t) ? x.names[t] ?? "" : ""));
    xAxis.incrs = [1, 2, 5, 10];
  }
  const opts = {
    width: Math.max(240, container.clientWidth), height,
    cursor: { drag: { x: zoom, y: false } },
    scales: { x: { time: false, ...(dots ? { range: (u, lo, hi) => [lo - 0.5, hi + 0.5] } : {}) } },
    axes: [xAxis, ...unitAxes(units)],
    series: [{ label: x.label }, ...series.map((s, i) => {
      const color = s.color || COLORS[i % COLORS.length];
      return { label: `${s.label} [${s.unit}]`, scale: s.unit, stroke: color, width: 1.5, dash: s.dash,
        ...(dots ? { paths: () => null, points: { show: true, size: 10, fill: color } } : {}) };
    })],
  };
  const u = new (U())(opts, [x.values, ...series.map((s) => s.values)], container);
  container._uplot = u;
  container._ro = new ResizeObserver(() => u.setSize({ width: Math.max(240, container.clientWidth), height }));
  container._ro.observe(container);
  return u;
}
