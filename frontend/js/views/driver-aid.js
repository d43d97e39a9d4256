// The driver's aid: the drive-cycle schedule from 5 s behind to 15 s ahead of the vehicle, with the EPA
// tolerance band (40 CFR 86.115: within 2 mph of the highest / lowest schedule point in t ± 1 s, as
// rt_worker/analysis/cycle_validity.py checks it) and a cursor at the current simulation time.

import { api } from "../api.js";
import { alpha } from "../charts.js";

export const TOL_KMH = 2 * 1.609344; // 2 mph
const WINDOW_S = 1.0;
const DT = 0.1; // grid of the precomputed schedule and band
const BEHIND_S = 5;
const AHEAD_S = 15;
const N = Math.round((BEHIND_S + AHEAD_S) / DT) + 1;

export class DriverAid {
  constructor(plotBox, noteBox) {
    this.plotBox = plotBox;
    this.noteBox = noteBox;
    this.grid = null; // {sched, lo, hi: Float64Array on the DT grid}
    this.runId = null;
    this.t = 0;
    // the arrays handed to uPlot: allocated once, refilled in place
    this.data = [new Array(N).fill(0), new Array(N).fill(null), new Array(N).fill(null), new Array(N).fill(null),
      new Array(N).fill(null)];
    this.u = null;
  }

  // Load the schedule of a run's scenario (resolved by the backend: a cycle name or the samples inline).
  // Returns the run's detail (the caller takes the clock from it), or null.
  async load(runId) {
    if (runId === this.runId) return null;
    this.runId = runId;
    let run;
    try {
      run = await api(`/runs/${encodeURIComponent(runId)}`);
      const cyc = run.scenario?.cycle;
      if (!cyc) {
        this._none("no drive cycle in this run (a profile program)");
        return run;
      }
      const samples = typeof cyc === "string" ? await api(`/cycles/${encodeURIComponent(cyc)}`) : cyc;
      this._build(samples.time_s, samples.speed_kmh);
      this.noteBox.textContent = `cycle ${samples.name || cyc}: band ±2 mph (±${TOL_KMH.toFixed(2)} km/h) within ±1 s`;
    } catch (e) {
      this._none(`cannot load the drive cycle: ${e.message}`);
    }
    return run;
  }

  _none(text) {
    this.grid = null;
    this.noteBox.textContent = text;
    if (this.u) { this.u.destroy(); this.u = null; }
  }

  _build(ts, vs) {
    const n = Math.floor(ts[ts.length - 1] / DT) + 1;
    const sched = new Float64Array(n);
    let j = 0;
    for (let i = 0; i < n; i++) { // piecewise linear through the samples
      const t = i * DT;
      while (j < ts.length - 2 && ts[j + 1] < t) j++;
      const w = Math.min(1, Math.max(0, (t - ts[j]) / (ts[j + 1] - ts[j])));
      sched[i] = vs[j] + w * (vs[j + 1] - vs[j]);
    }
    const k = Math.round(WINDOW_S / DT);
    const lo = new Float64Array(n);
    const hi = new Float64Array(n);
    for (let i = 0; i < n; i++) {
      let mn = Infinity, mx = -Infinity;
      for (let m = Math.max(0, i - k); m <= Math.min(n - 1, i + k); m++) {
        if (sched[m] < mn) mn = sched[m];
        if (sched[m] > mx) mx = sched[m];
      }
      lo[i] = mn - TOL_KMH; // no clamp at 0: a car creeping back at -0.1 km/h is within the band
      hi[i] = mx + TOL_KMH;
    }
    this.grid = { sched, lo, hi, n };
    this._plot();
  }

  _plot() {
    if (this.u) this.u.destroy();
    const axis = { stroke: "#c8d0da", grid: { stroke: "#2a3440" } };
    this.u = new window.uPlot({
      width: Math.max(300, this.plotBox.clientWidth), height: 210, legend: { show: false },
      cursor: { drag: { x: false, y: false } },
      scales: { x: { time: false }, y: { range: (u, lo, hi) => [0, Math.max(20, hi * 1.1)] } },
      axes: [{ ...axis, label: "simulation time [s]", labelSize: 16 }, { ...axis, label: "speed [km/h]", labelSize: 16 }],
      series: [{}, { stroke: alpha("#81c784", 0.7), width: 1 }, { stroke: alpha("#81c784", 0.7), width: 1 },
        { stroke: "#ffffff", width: 2, dash: [6, 4] }, { stroke: "#4fc3f7", width: 3 }],
      bands: [{ series: [1, 2], fill: alpha("#81c784", 0.18) }],
      hooks: { draw: [(u) => this._cursor(u)] },
    }, this.data, this.plotBox);
    if (!this.ro) { // one observer for the box, whichever plot is in it now
      this.ro = new ResizeObserver(() => this.u && this.u.setSize({ width: Math.max(300, this.plotBox.clientWidth), height: 210 }));
      this.ro.observe(this.plotBox);
    }
  }

  _cursor(u) {
    const x = u.valToPos(this.t, "x", true);
    const ctx = u.ctx;
    ctx.save();
    ctx.strokeStyle = "#ffd600";
    ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.moveTo(x, u.bbox.top);
    ctx.lineTo(x, u.bbox.top + u.bbox.height);
    ctx.stroke();
    ctx.restore();
  }

  // {sched, lo, hi} at time t (km/h), or null without a cycle
  envelope(t) {
    const g = this.grid;
    if (!g || !Number.isFinite(t)) return null;
    const i = Math.min(g.n - 1, Math.max(0, Math.round(t / DT)));
    return { sched: g.sched[i], lo: g.lo[i], hi: g.hi[i] };
  }

  // redraw around the buffer's current time, with the vehicle's recent trace
  update(buffer) {
    const g = this.grid;
    if (!g || !this.u) return;
    const t = Number.isFinite(buffer.lastT) ? buffer.lastT : 0;
    this.t = t;
    const [xs, hi, lo, sc, veh] = this.data;
    const i0 = Math.round((t - BEHIND_S) / DT);
    const vx = buffer.x;
    const col = buffer.ch.get("vehicle_speed_kmh");
    let j = 0;
    for (let k = 0; k < N; k++) {
      const gi = i0 + k;
      const x = gi * DT;
      xs[k] = x;
      const inside = gi >= 0 && gi < g.n;
      hi[k] = inside ? g.hi[gi] : null;
      lo[k] = inside ? g.lo[gi] : null;
      sc[k] = inside ? g.sched[gi] : null;
      veh[k] = null;
      if (col && x <= t && vx.length) {
        while (j < vx.length - 1 && vx[j + 1] <= x) j++;
        if (vx[j] <= x && x - vx[j] < 0.5 && col.max[j] != null) veh[k] = (col.max[j] + col.min[j]) / 2;
      }
    }
    this.u.setData(this.data);
  }
}
