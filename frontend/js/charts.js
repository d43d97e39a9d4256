// Charts on uPlot (loaded by index.html from /vendor/uplot as the global `uPlot`).
// LiveBuffer: one bounded sliding window of min/max buckets per channel, shared by every strip chart (a
// channel shown twice is stored once). Its arrays are preallocated-size plain arrays mutated in place, so
// uPlot.setData gets the same objects every redraw and memory stays flat however long the run is.

const U = () => window.uPlot;

export const COLORS = ["#4fc3f7", "#ffb74d", "#81c784", "#e57373", "#ba68c8", "#fff176", "#4db6ac", "#f06292",
  "#a1887f", "#90a4ae"];

const AXIS = { stroke: "#c8d0da", grid: { stroke: "#2a3440", width: 1 }, ticks: { stroke: "#2a3440" } };

export function alpha(hex, a) {
  const n = parseInt(hex.slice(1), 16);
  return `rgba(${n >> 16},${(n >> 8) & 255},${n & 255},${a})`;
}

function put(a, i, v) {
  if (i < a.length) a[i] = v;
  else a.push(v);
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
    // Time going back is a new run (the worker restarts at 0): start afresh. Within a run it only increases;
    // after a resubscribe the first bucket may repeat the last one held (same t, exactly: k * ticks / 4000).
    if (f.n && f.t[0] < this.lastT - 1e-9) this.clear();
    const last = this.lastT;
    let first = 0;
    while (first < f.n && f.t[first] <= last) first++; // overlap after a resubscribe: already held
    const start = Math.max(first, f.n - this.capacity);
    const k = f.n - start;
    if (k <= 0) return;
    const len = this.x.length;
    const drop = Math.max(0, len + k - this.capacity);
    // Once full, every array keeps its length: shift left in place and overwrite the tail. (Shrinking
    // .length and pushing again makes V8 reallocate the backing store on every frame.)
    if (drop) {
      this.x.copyWithin(0, drop);
      for (const c of this.ch.values()) { c.min.copyWithin(0, drop); c.max.copyWithin(0, drop); }
    }
    const cols = names.map((n) => this.ch.get(n));
    const w0 = len - drop;
    for (let i = start, w = w0; i < f.n; i++, w++) put(this.x, w, f.t[i]);
    for (let c = 0; c < cols.length; c++) {
      const col = cols[c];
      if (!col) continue;
      const mn = f.min[c], mx = f.max[c];
      for (let i = start, w = w0; i < f.n; i++, w++) {
        const lo = mn[i], hi = mx[i];
        put(col.min, w, lo === lo ? lo : null); // NaN (no value, e.g. no cycle) -> null: a gap, not a 0
        put(col.max, w, hi === hi ? hi : null);
      }
    }
    // a buffer channel this frame does not carry (frames of the previous subscription, until the new one
    // answers): a gap, so every array stays as long as x
    if (cols.length !== this.ch.size || cols.includes(undefined)) {
      const carried = new Set(cols);
      for (const col of this.ch.values()) {
        if (carried.has(col)) continue;
        for (let w = w0; w < w0 + k; w++) { put(col.min, w, null); put(col.max, w, null); }
      }
    }
    this.version++;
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

// One channel's min/max band as ONE uPlot series: a path builder that reduces the buckets to one column per
// device pixel (the lowest min and highest max that fall in it) and returns a polygon between them to fill
// and its two edges to stroke. The min series (next index) only takes part in the y range; it draws nothing.
// Much cheaper than uPlot's own bands (two line paths plus a clipped fill per channel).
const colX = [], colTop = [], colBot = []; // scratch, shared: paths are built one at a time

function bandPaths(u, sidx, i0, i1) {
  const xs = u.data[0], hi = u.data[sidx], lo = u.data[sidx + 1];
  const scale = u.series[sidx].scale;
  const stroke = new Path2D(), fill = new Path2D();
  let n = 0, px = NaN, cMin = 0, cMax = 0;
  const endCol = () => {
    if (px !== px) return;
    colX[n] = px;
    colTop[n] = u.valToPos(cMax, scale, true);
    colBot[n] = u.valToPos(cMin, scale, true);
    n++;
    px = NaN;
  };
  const endSegment = () => {
    if (!n) return;
    fill.moveTo(colX[0], colTop[0]);
    stroke.moveTo(colX[0], colTop[0]);
    for (let j = 1; j < n; j++) { fill.lineTo(colX[j], colTop[j]); stroke.lineTo(colX[j], colTop[j]); }
    stroke.moveTo(colX[0], colBot[0]);
    for (let j = 1; j < n; j++) stroke.lineTo(colX[j], colBot[j]);
    for (let j = n - 1; j >= 0; j--) fill.lineTo(colX[j], colBot[j]);
    fill.closePath();
    n = 0;
  };
  for (let i = Math.max(0, i0 - 1); i <= Math.min(xs.length - 1, i1 + 1); i++) {
    const a = lo[i], b = hi[i];
    if (a == null || b == null) { endCol(); endSegment(); continue; } // a gap stays a gap
    const p = Math.round(u.valToPos(xs[i], "x", true));
    if (p !== px) { endCol(); px = p; cMin = a; cMax = b; }
    else { if (a < cMin) cMin = a; if (b > cMax) cMax = b; }
  }
  endCol();
  endSegment();
  return { stroke, fill, clip: null, band: null, gaps: null, flags: 0 };
}
const noPath = () => null;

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
    channels.forEach((c, i) => {
      const color = COLORS[i % COLORS.length];
      series.push({ label: `${c.name} max`, scale: c.unit, stroke: color, fill: alpha(color, 0.35), width: 1,
        paths: bandPaths, points: { show: false } });
      series.push({ label: `${c.name} min`, scale: c.unit, stroke: color, width: 1, paths: noPath, points: { show: false } });
    });
    const opts = {
      width: this._width(), height: this.height, pxAlign: 0,
      legend: { show: false }, cursor: { drag: { x: false, y: false }, points: { show: false } },
      scales: { x: { time: false, range: () => { const t = this.buf.lastT;
        return Number.isFinite(t) ? [Math.max(0, t - this.windowS), Math.max(t, this.windowS)] : [0, this.windowS]; } } },
      axes: [{ ...AXIS, label: "simulation time [s]", labelSize: 16 }, ...unitAxes(units)],
      series,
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
  const data = [x.values, ...series.map((s) => s.values)];
  // the same axes and series as drawn already (an editor's live preview): new data only, so the page does
  // not reflow under the operator's pointer
  const sig = JSON.stringify([x.label, x.unit, x.names, series.map((s) => [s.label, s.unit, s.color]), height, dots, zoom]);
  if (container._uplot && container._sig === sig && container.contains(container._uplot.root)) {
    container._uplot.setData(data);
    return container._uplot;
  }
  if (container._uplot) { container._uplot.destroy(); container._ro.disconnect(); }
  container.textContent = "";
  container._sig = sig;
  const units = [...new Set(series.map((s) => s.unit))];
  const xAxis = { ...AXIS, label: `${x.label} [${x.unit}]`, labelSize: 16 };
  if (x.names) {
    xAxis.values = (u, ticks) => ticks.map((t) => (Number.isInteger(t) ? x.names[t] ?? "" : ""));
    xAxis.incrs = [1, 2, 5, 10];
  }
  const opts = {
    width: Math.max(240, container.clientWidth), height,
    cursor: { drag: { x: zoom, y: false } },
    // categories (dots): a fixed range around 0..n-1, also for a single one (uPlot widens a zero-width range)
    scales: { x: { time: false, ...(dots ? { auto: false, range: () => [-0.5, x.values.length - 0.5] } : {}) } },
    axes: [xAxis, ...unitAxes(units)],
    series: [{ label: x.label }, ...series.map((s, i) => {
      const color = s.color || COLORS[i % COLORS.length];
      return { label: `${s.label} [${s.unit}]`, scale: s.unit, stroke: color, width: 1.5, dash: s.dash,
        ...(dots ? { paths: () => null, points: { show: true, size: 10, fill: color } } : {}) };
    })],
  };
  const u = new (U())(opts, data, container);
  container._uplot = u;
  container._ro = new ResizeObserver(() => u.setSize({ width: Math.max(240, container.clientWidth), height }));
  container._ro.observe(container);
  return u;
}
