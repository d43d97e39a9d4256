"""Torque-cut calibration: the ECU's table (rt_worker/model/ecu.py, `torque_cut`; maps/params/<set>/
torque_cut.json) of cut depth, start delay and ramp-out per power-on upshift 1-2 .. 5-6 and pedal, found by
simulating each shift and minimising a shift-quality cost.

One case = one upshift g -> g+1 at one pedal p:
    scenario   pedal held at p, gear g held (force_gear) from the start at a speed a little below the shift
               map's upshift line v_line(g, p) (ecu.upshift_speed_kmh over shift_pedal), by as much as the car
               gains in the settle time (SearchSettings.settle_for: 1 s, 3 s below pedal 0.5); then the ECU
               is made to ask for g+1 (force_gear g+1, held after), so
               the shift runs at the line's speed whether or not the car could reach it (at low pedal in 4th
               and 5th the road load wins: left to the map these upshifts never come). Recorded at
               SearchSettings.rate_hz (2 kHz); the run stops once the shift and the cut's ramp-out are over
               and the metrics' windows are full. The case fails (CalibrationError) when the upshift does
               not happen, is not complete within MAX_SHIFT_S, or is power-off (the TCU then never asks for
               a cut: there is nothing to calibrate)
    metrics    rt_worker.analysis.shift_quality of that shift
    cost       `shift_cost` (weights and normalisation in CostWeights)
    search     deterministic: the no-cut point, the current table's point, a coarse grid over (depth, start,
               ramp-out), then a compass (pattern) search from the best point: each round tries +-step on each
               parameter in a fixed order, moves to the best strict improvement, halves the steps when there is
               none; stops at the minimum steps or the evaluation budget. Values are clamped to the ECU's
               parameter ranges (ecu.CUT_SPEC) and rounded to 1e-3; ties keep the earlier point. The search's
               runs continue a copy of the run up to the shift (made once per case: the cut table is not read
               before the shift, so this is the same run bit for bit, a third cheaper)
    compare    the case is then run from t = 0 with three whole tables: no cut (depth 0 everywhere), the set's
               current table (the shipped stand-in until a calibration is applied), and the calibrated one

The calibrated table keeps the current table's pedal breakpoints and adds the grid's pedals that are not
among them; cells the grid does not cover (other pedal columns, shifts not asked for) keep the current
table's values (interpolated on it at an added breakpoint, which leaves those rows' curves as they were).
"""

from __future__ import annotations

import copy
import dataclasses
import datetime
import hashlib
import itertools
import json
import math
import os
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rt_worker.calibration import batch

SHIFTS = ("1-2", "2-3", "3-4", "4-5", "5-6")
KEYS = ("depth_frac", "start_s", "ramp_out_s")
MAX_SHIFT_S = 5.0      # after SETTLE_S: the shift and the ramp-out must be over by then
CHUNK_S = 0.05         # simulated between checks for the end of the shift
ROUND = 3              # table values are rounded to 1e-3
TABLE_NAME = "torque_cut.json"


class CalibrationError(RuntimeError):
    """A case that cannot be calibrated (the shift did not happen, or is not one the ECU cuts)."""


CalibrationCancelled = batch.Cancelled   # raised by calibrate() when cancelled (the backend's name for it)


@dataclass(frozen=True)
class CostWeights:
    """cost = dip * dip_nm / T + overshoot * overshoot_nm / T + jerk * jerk_pp / jerk_ref
            + energy * clutch_energy_j / E0 + duration * (duration_s + cut_recovery_s) / D0
            + flare * f + hard * max(0, f - 1),  f = flare_rpm / flare_max_rpm
            + tie_up * u + hard * max(0, u - 1), u = tie_up_nm / tie_up_threshold_nm
    normalised per case by the same shift without a cut: T = max(|pre-shift output torque|, torque_ref_min_nm)
    (the pre-shift level is the same for every table: the cut starts later), E0 its clutch energy, D0 its
    duration. Every term is ~1 for a plain shift; flare and tie-up past their thresholds cost `hard` (100) per
    threshold, so no smoothness gain can buy them."""
    dip: float = 2.0
    overshoot: float = 2.0
    jerk: float = 1.0
    energy: float = 1.0
    duration: float = 1.0
    flare: float = 5.0
    tie_up: float = 5.0
    hard: float = 100.0
    jerk_ref_mps3: float = 10.0
    flare_max_rpm: float = 50.0
    torque_ref_min_nm: float = 50.0


@dataclass(frozen=True)
class SearchSettings:
    depth_grid: tuple = (0.15, 0.3, 0.5, 0.7, 0.9)
    start_grid: tuple = (0.0, 0.05)          # the TCU asks at the inertia phase's start, where its pull
                                              # rises: a cut later than that shows as a torque hump; 0.05 in
                                              # the grid lets the search see that (with (0.0,) alone and a
                                              # clamp at 0 it could only ever report 0.000)
    ramp_grid: tuple = (0.05, 0.15, 0.3, 0.6)
    steps: tuple = (0.08, 0.04, 0.08)         # first compass steps (depth, start s, ramp-out s)
    min_steps: tuple = (0.01, 0.005, 0.01)    # stop once every step is below these
    max_evals: int = 60                       # simulations per case, seeds and grid included
    rate_hz: float = 2000.0                   # recording rate of the case runs
    settle_s: float = 1.0                     # held in the old gear before the shift ...
    settle_low_pedal_s: float = 3.0           # ... and below low_pedal: the start-up driveline ringing (~4-5 Hz,
    low_pedal: float = 0.5                    # lightly damped) must be gone, or at 10-20 N m its trough in the
                                              # torque phase reads as a tie-up (3-4 at pedal 0.2 did at 1 s);
                                              # at high pedal 3 s in the old gear runs far past the line

    def settle_for(self, pedal: float) -> float:
        return self.settle_low_pedal_s if pedal < self.low_pedal else self.settle_s


REDUCED_SEARCH = SearchSettings(depth_grid=(0.2, 0.4), start_grid=(0.0,), ramp_grid=(0.05, 0.2),
                                steps=(0.1, 0.05, 0.1), min_steps=(0.05, 0.05, 0.05), max_evals=14)


def _bounds():
    from rt_worker.model import ecu

    return [(ecu.CUT_SPEC.params[k].min, ecu.CUT_SPEC.params[k].max) for k in KEYS]


def shift_cost(m: dict, ref: dict, w: CostWeights = CostWeights()) -> tuple[float, dict]:
    """(cost, its terms) of one shift's metrics; ref = {"torque_nm", "energy_j", "duration_s"} of the no-cut run."""
    t_ref = max(abs(ref["torque_nm"]), w.torque_ref_min_nm)
    f = m["flare_rpm"] / w.flare_max_rpm
    u = m["tie_up_nm"] / max(m["tie_up_threshold_nm"], 1e-9)
    terms = {
        "dip": w.dip * m["dip_nm"] / t_ref,
        "overshoot": w.overshoot * m["overshoot_nm"] / t_ref,
        "jerk": w.jerk * m["jerk_pp_mps3"] / w.jerk_ref_mps3,
        "energy": w.energy * m["clutch_energy_j"] / max(ref["energy_j"], 1.0),
        "duration": w.duration * (m["duration_s"] + m["cut_recovery_s"]) / max(ref["duration_s"], 0.05),
        "flare": w.flare * f + w.hard * max(0.0, f - 1.0),
        "tie_up": w.tie_up * u + w.hard * max(0.0, u - 1.0),
    }
    return float(sum(terms.values())), terms


def _interp(x: float, xp, fp) -> float:
    """The ECU's own lookup (rt_worker/model/engine.interp), so a table point is what the ECU will read."""
    from rt_worker.model.engine import interp

    return float(interp(float(x), np.asarray(xp, dtype=np.float64), np.asarray(fp, dtype=np.float64)))


def table_point(table: dict, shift: str, pedal: float) -> dict:
    row = SHIFTS.index(shift)
    return {k: _interp(pedal, table["pedal"], table[k][row]) for k in KEYS}


def assemble_table(base: dict, cells: dict) -> dict:
    """base table with cells {(shift, pedal): {depth_frac, start_s, ramp_out_s}} put in; the grid's pedals
    join the breakpoints, every other cell keeps (or is interpolated on) the base."""
    axis = sorted(set(float(p) for p in base["pedal"]) | {float(p) for _, p in cells})
    out = {"pedal": axis}
    for k in KEYS:
        out[k] = [[_interp(p, base["pedal"], base[k][r]) for p in axis] for r in range(len(SHIFTS))]
    for (shift, pedal), vals in cells.items():
        r, c = SHIFTS.index(shift), axis.index(float(pedal))
        for k in KEYS:
            out[k][r][c] = float(vals[k])
    return out


def no_cut_table(base: dict) -> dict:
    t = copy.deepcopy({k: base[k] for k in ("pedal", *KEYS)})
    t["depth_frac"] = [[0.0] * len(t["pedal"]) for _ in t["depth_frac"]]
    return t


# ----------------------------------------------------------------------------------------------- one case

class _Case:
    """Everything a case's simulations share: the parameter set, the scenario, the approach speed."""

    def __init__(self, param_set: str, shift: str, pedal: float, settings: SearchSettings):
        from rt_worker import paramset

        self.param_set, self.shift, self.pedal, self.s = param_set, shift, float(pedal), settings
        self.g = SHIFTS.index(shift) + 1
        self.base = paramset.load(param_set)
        v = self.base.values
        self.table = {k: v["torque_cut"][k] for k in ("pedal", *KEYS)}
        self.ratios, self.fd = v["gearbox"]["gear_ratios"], v["gearbox"]["final_drive"]
        ecu = v["ecu"]
        self.v_line = float(np.interp(self.pedal, ecu["shift_pedal"], ecu["upshift_speed_kmh"][self.g - 1]))
        self.settle = settings.settle_for(self.pedal)
        self.v0 = self._approach()
        self._snapshot = None

    def scenario_dict(self, v0: float, table: dict | None, shift_at: float | None) -> dict:
        events = [{"t_s": 0.0, "force_gear": self.g}]
        if shift_at is not None:
            events.append({"t_s": shift_at, "force_gear": self.g + 1})
        d = {"name": f"torque-cut-{self.shift}-pedal-{self.pedal:g}",
             "description": f"power-on upshift {self.shift} at pedal {self.pedal:g} (torque-cut calibration)",
             "parameter_set": self.param_set,
             "profile": {"pedal": [[0.0, self.pedal], [1.0, self.pedal]], "selector": [[0.0, "D"]]},
             "duration_s": self.settle + (MAX_SHIFT_S if shift_at is not None else 0.0),
             "initial": {"speed_kmh": v0, "gear": self.g},
             "events": events,
             "recording": {"rate_hz": self.s.rate_hz}}
        if table is not None:
            d["overrides"] = {f"torque_cut.{k}": table[k] for k in ("pedal", *KEYS)}
        return d

    def _approach(self) -> float:
        """Start speed: the line less what the car gains while held in gear g for settle_s, then once more
        from that start (the gain depends on the speed: in 1st at pedal 0.4 the first estimate arrived
        1.2 km/h above the line, since the run starts at its torque equilibrium)."""
        from rt_worker import scenario, sim

        def end_speed(v0: float) -> float:
            tr = sim.simulate(scenario.parse(self.scenario_dict(v0, None, None))).trace
            return float(tr["vehicle_speed_kmh"][-1])

        v0 = min(max(2.0 * self.v_line - end_speed(self.v_line), 0.0), 250.0)
        v0 += self.v_line - end_speed(v0)
        return round(min(max(v0, 0.0), 250.0), 2)

    def params_with(self, table: dict):
        from rt_worker.model import ecu

        src = f"{self.param_set}/{TABLE_NAME} (candidate)"
        cut = ecu.CUT_SPEC.build(table, src)
        ecu.validate_cut(cut, src)
        values = {**self.base.values, "torque_cut": table}
        return dataclasses.replace(self.base, model=self.base.model._replace(cut=cut), values=values)

    def _simulation(self, table: dict, resume: bool):
        """A Simulation of the case with `table`, at t = 0, or (resume) a copy of the run up to the shift made
        once with the set's own table: the ECU reads its cut table only when the TCU asks for a cut, so up to
        the shift every table gives the same state, bit for bit (tests/calibration checks it)."""
        from rt_worker import scenario, sim

        if not resume:
            sc = scenario.parse(self.scenario_dict(self.v0, table, self.settle))
            return sim.Simulation(sc, params=self.params_with(table))
        if self._snapshot is None:
            sc = scenario.parse(self.scenario_dict(self.v0, None, self.settle))
            snap = sim.Simulation(sc, params=self.base)
            snap.advance(int(round(self.settle / sim.DT)))   # the force_gear event is on the next tick
            self._snapshot = snap
        snap = self._snapshot
        s = copy.deepcopy(snap, memo={id(snap.params): snap.params})  # the parameters are read-only
        s.params = self.params_with(table)
        return s

    def run(self, table: dict, keep_trace: bool = False, resume: bool = False) -> dict:
        """Simulate the case with a whole table; the shift's metrics (+ the trace when asked)."""
        from rt_worker import sim
        from rt_worker.analysis import shift_quality as sq
        from rt_worker.signals import CH, as_records

        s = self._simulation(table, resume)
        chunk = max(1, int(round(CHUNK_S / sim.DT)))
        margin = sq.SETTLE_S + sq.POST_S + 4.0 / self.s.rate_hz
        while s.tick < s.n_ticks:
            s.advance(chunk)
            rows = s.trace[: s.rows]
            ph = rows[:, CH.shift_phase]
            on = np.flatnonzero(ph != 0)
            if not on.size:
                continue
            off = np.flatnonzero(ph[on[0]:] == 0)
            if not off.size:
                continue
            i1 = on[0] + off[0]
            z = np.flatnonzero(rows[i1:, CH.torque_cut_nm] <= 0.0)
            if z.size and rows[-1, CH.time_s] >= rows[i1 + z[0], CH.time_s] + margin:
                break
        tr = as_records(s.trace[: s.rows])
        shifts = sq.shift_metrics(tr, self.ratios, self.fd)
        mine = [m for m in shifts if m["from"] == self.g and m["to"] == self.g + 1 and m["complete"]]
        where = f"upshift {self.shift} at pedal {self.pedal:g}"
        if not mine:
            raise CalibrationError(
                f"{where}: the shift did not happen or did not end within {MAX_SHIFT_S:g} s (gears seen "
                f"{sorted(set(int(g) for g in tr['gear']))}, speed {tr['vehicle_speed_kmh'][-1]:.1f} km/h)")
        m = mine[0]
        if not m["torque_reduction"]:
            raise CalibrationError(f"{where}: a power-off upshift (input torque at most the TCU's power_on_threshold"
                                   "_nm): the TCU never asks the ECU for a cut, there is nothing to calibrate")
        i0 = int(np.searchsorted(tr["time_s"], m["t_start_s"]))
        m = {**m, "shift_speed_kmh": float(tr["vehicle_speed_kmh"][i0])}
        if keep_trace:
            m["_trace"] = tr
        return m


def _key(x) -> tuple:
    return tuple(round(min(max(float(v), lo), hi), ROUND) for v, (lo, hi) in zip(x, _bounds(), strict=True))


def _search(case: _Case, weights: CostWeights) -> dict:
    s = case.s
    evals: dict = {}          # key -> (cost, terms, metrics), in evaluation order
    row = SHIFTS.index(case.shift)
    ref: dict = {}

    def point_table(key):
        t = copy.deepcopy(case.table)
        for k, v in zip(KEYS, key, strict=True):
            t[k][row] = [v] * len(t["pedal"])
        return t

    def ev(x):
        key = _key(x)
        if key not in evals:
            if len(evals) >= s.max_evals:
                return None
            m = case.run(point_table(key), resume=True)
            if not ref:  # the first point is the no-cut one
                ref.update(torque_nm=m["pre_torque_nm"], energy_j=m["clutch_energy_j"],
                           duration_s=m["duration_s"] + m["cut_recovery_s"])
            c, terms = shift_cost(m, ref, weights)
            evals[key] = (c, terms, m)
        return evals[key]

    standin = table_point(case.table, case.shift, case.pedal)
    seed_no_cut = (0.0, standin["start_s"], standin["ramp_out_s"])
    seed_standin = tuple(standin[k] for k in KEYS)
    for x in (seed_no_cut, seed_standin, *itertools.product(s.depth_grid, s.start_grid, s.ramp_grid)):
        ev(x)

    def best():
        return min(evals, key=lambda k: evals[k][0])   # min keeps the first of equal costs

    x = best()
    step = list(s.steps)
    while len(evals) < s.max_evals and any(st >= mn for st, mn in zip(step, s.min_steps, strict=True)):
        c_best, moved = evals[x][0], None
        for i, sign in itertools.product(range(3), (1.0, -1.0)):
            if step[i] < s.min_steps[i]:
                continue
            y = list(x)
            y[i] += sign * step[i]
            r = ev(y)
            if r is not None and r[0] < c_best:
                c_best, moved = r[0], _key(y)
        if moved is None:
            step = [st / 2.0 for st in step]
        else:
            x = moved
    x = best()
    return {"point": dict(zip(KEYS, x, strict=True)), "cost": evals[x][0], "evaluations": len(evals),
            "ref": ref, "standin": standin}


def calibrate_case(payload: dict) -> dict:
    """The batch task: search one case, then compare the three tables on it. payload: param_set, shift,
    pedal, settings (SearchSettings as a dict), weights (CostWeights as a dict)."""
    settings = SearchSettings(**{k: tuple(v) if isinstance(v, list) else v for k, v in payload["settings"].items()})
    weights = CostWeights(**payload["weights"])
    case = _Case(payload["param_set"], payload["shift"], payload["pedal"], settings)
    found = _search(case, weights)
    tables = {"no_cut": no_cut_table(case.table), "standin": case.table,
              "calibrated": assemble_table(case.table, {(case.shift, case.pedal): found["point"]})}
    out = {"shift": case.shift, "from": case.g, "to": case.g + 1, "pedal": case.pedal,
           "line_speed_kmh": case.v_line, "start_speed_kmh": case.v0, "evaluations": found["evaluations"],
           "standin": found["standin"], "calibrated": found["point"], "search_best_cost": found["cost"],
           "ref": found["ref"], "metrics": {}, "terms": {}}
    for name, table in tables.items():
        m = case.run(table)
        out[f"cost_{name}"], out["terms"][name] = shift_cost(m, found["ref"], weights)
        out["metrics"][name] = m
    cal = out["metrics"]["calibrated"]
    out.update(shift_speed_kmh=cal["shift_speed_kmh"], flare_rpm=cal["flare_rpm"], tie_up=cal["tie_up"],
               tie_up_nm=cal["tie_up_nm"], tie_up_threshold_nm=cal["tie_up_threshold_nm"],
               # the calibrated cell flat, as the console's table reads it
               depth=found["point"]["depth_frac"], start_s=found["point"]["start_s"],
               ramp_s=found["point"]["ramp_out_s"])
    return out


# ------------------------------------------------------------------------------------------ the whole job

def _check_grid(pedals, shifts, table) -> tuple[list[float], list[str]]:
    pedals = [float(p) for p in (table["pedal"] if pedals is None else pedals)]
    if not pedals or any(not (0.0 <= p <= 1.0) or not math.isfinite(p) for p in pedals):
        raise ValueError(f"pedals must lie in 0..1, got {pedals}")
    if len(set(pedals)) != len(pedals):
        raise ValueError(f"pedals repeat: {pedals}")
    shifts = list(SHIFTS if shifts is None else shifts)
    bad = [s for s in shifts if s not in SHIFTS]
    if bad or not shifts or len(set(shifts)) != len(shifts):
        raise ValueError(f"shifts must be distinct ones of {', '.join(SHIFTS)}, got {shifts}")
    return sorted(pedals), [s for s in SHIFTS if s in shifts]


def _set_folder(param_set: str) -> Path:
    from rt_worker.params import PARAMS_DIR

    p = Path(param_set)
    return p if p.is_dir() else PARAMS_DIR / str(param_set)


def calibrate(pedals=None, shifts=None, *, param_set: str = "reference", workers: int | None = None, cluster=None,
              progress=None, cancel=None, search: SearchSettings | None = None,
              weights: CostWeights | None = None) -> dict:
    """Calibrate the torque cut of `param_set` (a name under maps/params or a folder) on pedals x shifts
    (default: the table's pedal breakpoints x all five upshifts), one batch task per case through the local
    pool (workers, default all cores) or a Dask cluster. progress(done, total) after each case; cancel (an
    Event or a callable) is checked between cases (raises batch.Cancelled). Writes nothing: see `apply`."""
    from rt_worker import paramset

    t0 = time.perf_counter()
    search = search or SearchSettings()
    weights = weights or CostWeights()
    folder, raw, _ = paramset.load_components(param_set)
    base = {k: raw["torque_cut"][k] for k in ("pedal", *KEYS)}
    pedals, shifts = _check_grid(pedals, shifts, base)
    payloads = [{"param_set": str(param_set), "shift": s, "pedal": p, "settings": dataclasses.asdict(search),
                 "weights": dataclasses.asdict(weights)} for s in shifts for p in pedals]
    cases = batch.run_tasks(calibrate_case, payloads, workers=workers, cluster=cluster, progress=progress,
                            cancel=cancel)
    table = assemble_table(base, {(c["shift"], c["pedal"]): c["calibrated"] for c in cases})
    per_shift = []
    for s in shifts:
        cs = [c for c in cases if c["shift"] == s]
        per_shift.append({"shift": s, **{f"cost_{k}_mean": float(np.mean([c[f"cost_{k}"] for c in cs]))
                                         for k in ("no_cut", "standin", "calibrated")}})
    return {
        "kind": "torque-cut",
        "parameter_set": str(param_set),
        "base_table_sha256": hashlib.sha256((folder / TABLE_NAME).read_bytes()).hexdigest(),
        "pedals": pedals,
        "shifts": shifts,
        "engine": batch.engine_name(workers, cluster),
        "search": dataclasses.asdict(search),
        "weights": dataclasses.asdict(weights),
        "cases": cases,
        "per_shift": per_shift,
        "table": table,
        "wall_time_s": time.perf_counter() - t0,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }


# --------------------------------------------------------------------------------------------- writing

def software_version() -> dict:
    import rt_worker

    info = {"package": "til"}
    try:
        from importlib.metadata import version

        info["version"] = version("til")
    except Exception:  # not installed as a distribution
        info["version"] = None
    root = Path(rt_worker.__file__).resolve().parent
    info["model_source_sha"] = Path(rt_worker._numba_cache_dir()).name   # hash of the numba-keyed sources
    try:
        git = ["git", "-C", str(root)]
        info["git_commit"] = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True,
                                            timeout=5, check=True).stdout.strip()
        dirty = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no", "--", "."],
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
        info["git_dirty"] = bool(dirty)
    except (OSError, subprocess.SubprocessError):
        info["git_commit"] = None
    return info


def provenance(result: dict) -> dict:
    return {
        "tool": "til calibrate torque-cut",
        "date": result["date"],
        "software": software_version(),
        "parameter_set": result["parameter_set"],
        "base_table_sha256": result["base_table_sha256"],
        "engine": result["engine"],
        "wall_time_s": round(result["wall_time_s"], 2),
        "pedals": result["pedals"],
        "shifts": result["shifts"],
        "search": result["search"],
        "cost_weights": result["weights"],
        "cost": "shift_quality metrics, weighted and normalised by the same shift without a cut "
                "(rt_worker/calibration/torque_cut.py, CostWeights)",
        "uncovered_cells": "kept from the base table (interpolated on it at added pedal breakpoints)",
        "cases": [{k: c[k] for k in ("shift", "pedal", "cost_no_cut", "cost_standin", "cost_calibrated",
                                     "flare_rpm", "tie_up", "evaluations")} for c in result["cases"]],
    }


def _validate_file(path: Path) -> None:
    from rt_worker.model import ecu
    from rt_worker.params import read_json

    cut = ecu.CUT_SPEC.build(read_json(path), str(path))
    ecu.validate_cut(cut, str(path))


def write_table(table: dict, path: str | Path, prov: dict | None = None) -> Path:
    """Write a torque-cut table atomically (temp file in the same folder, checked with the parameter loader,
    then os.replace). The provenance goes under a top-level `_provenance` key when the loader accepts it,
    else under `_comment` (the one extra key rt_worker/params.py read_json drops today)."""
    from rt_worker.params import ParamError

    path = Path(path)
    doc = {"_comment": "calibrated torque cut (rows 1-2..5-6 vs pedal): `til calibrate torque-cut`",
           **{k: table[k] for k in ("pedal", *KEYS)}}
    docs = [doc]
    if prov is not None:
        docs = [{**doc, "_provenance": prov},
                {**doc, "_comment": {"note": doc["_comment"], "_provenance": prov}}]
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(tmp)
    try:
        for i, d in enumerate(docs):
            tmp.write_text(json.dumps(d, indent=2, allow_nan=False) + "\n")
            try:
                _validate_file(tmp)
                break
            except ParamError as e:
                if i + 1 == len(docs) or "_provenance" not in str(e):
                    raise
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, path.stat().st_mode & 0o777 if path.exists() else 0o666 & ~mask)   # mkstemp made it 0600
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def read_provenance(path: str | Path) -> dict | None:
    doc = json.loads(Path(path).read_text())
    if "_provenance" in doc:
        return doc["_provenance"]
    c = doc.get("_comment")
    return c.get("_provenance") if isinstance(c, dict) else None


def apply(result: dict, param_set: str | None = None, out: str | Path | None = None) -> Path:
    """Write the result's table to maps/params/<param_set>/torque_cut.json (default: the set it was calibrated
    from) or to `out`, atomically, with its provenance."""
    path = Path(out) if out is not None else _set_folder(param_set or result["parameter_set"]) / TABLE_NAME
    return write_table(result["table"], path, provenance(result))


def case_traces(result: dict, shift: str, pedal: float, tables: dict | None = None) -> dict:
    """Re-simulate one case of a result (in this process) with named tables (default: no cut, stand-in,
    calibrated); {name: structured trace}."""
    payload_settings = SearchSettings(**{k: tuple(v) if isinstance(v, list) else v
                                         for k, v in result["search"].items()})
    case = _Case(result["parameter_set"], shift, pedal, payload_settings)
    if tables is None:
        tables = {"no cut": no_cut_table(case.table), "stand-in": case.table, "calibrated": result["table"]}
    return {name: case.run(t, keep_trace=True)["_trace"] for name, t in tables.items()}
