"""A run's report (GET /api/runs/{id}/report): one self-contained HTML page (inline CSS and SVG, no external
request) that prints to PDF on A4, a section a page: the run's identity and provenance (parameter set and its
sha256, software version from the archive's til.run record), its summary, the validity results (EPA cycle,
driveline, shift quality, safety), its events and plots of the main channels (report_plots)."""

from __future__ import annotations

import json
from datetime import UTC, datetime
from html import escape
from pathlib import Path

from backend.db import RunRow
from backend.services import archive, report_plots
from rt_worker.signals import NAMES, by_name

CSS = """
body { font: 10pt/1.35 system-ui, sans-serif; color: #111; margin: 24px auto; max-width: 190mm; }
h1 { font-size: 16pt; margin: 0 0 2px; } h2 { font-size: 13pt; border-bottom: 1px solid #999; }
h3 { font-size: 11pt; margin: 14px 0 4px; } .sub { color: #555; margin: 0 0 12px; }
table { border-collapse: collapse; width: 100%; margin: 4px 0 8px; }
th, td { border: 1px solid #ccc; padding: 2px 5px; text-align: left; vertical-align: top; }
th { background: #eee; } table.kv th { width: 34%; } table.small { font-size: 8pt; }
td.num { text-align: right; font-variant-numeric: tabular-nums; } code { font-size: 8.5pt; word-break: break-all; }
.pass { color: #0a6b2a; font-weight: 700; } .fail { color: #a3161c; font-weight: 700; } .na { color: #666; }
figure { margin: 0 0 10px; break-inside: avoid; } svg { width: 100%; height: auto; display: block; }
tr { break-inside: avoid; }
@page { size: A4; margin: 12mm; }
@media print { body { margin: 0; max-width: none; } section + section { break-before: page; } }
"""


# the page runs no script and fetches nothing, whatever a value in it holds (it opens on the console's origin)
CSP = """<meta http-equiv='Content-Security-Policy' content="default-src 'none'; style-src 'unsafe-inline'">"""

def fmt(value, digits: int = 2, unit: str = "") -> str:
    """A value with its unit, HTML-escaped; "—" for none, yes/no for a flag."""
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        value = f"{value:.{digits}f}"
    return escape(f"{value} {unit}".rstrip())


def _when(t: datetime | float | None) -> str:
    if t is None:
        return "—"
    t = datetime.fromtimestamp(t, UTC) if isinstance(t, int | float) else t.astimezone(UTC)
    return t.strftime("%Y-%m-%d %H:%M:%S UTC")


def _kv(rows) -> str:
    return "<table class='kv'>" + "".join(f"<tr><th>{escape(k)}</th><td>{v}</td></tr>" for k, v in rows) + "</table>"


def _table(head, rows, cls: str = "") -> str:
    th = "".join(f"<th>{escape(h)}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table class='{cls}'><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


def _verdict(v: str) -> str:
    """pass / fail / not applicable, and an end state (finished passes)."""
    cls = {"pass": "pass", "finished": "pass", "fail": "fail"}.get(v, "na" if v == "not applicable" else "fail")
    return f"<span class='{cls}'>{escape(v.upper())}</span>"


def _identity(row: RunRow, run_meta: dict, s: dict) -> str:
    sha = row.parameter_set_sha256
    worker_sha = s.get("parameter_set_sha256")
    note = "" if worker_sha in (None, sha) else f" <span class='fail'>(the worker loaded {escape(worker_sha)})</span>"
    rows = [("run id", escape(row.id)), ("scenario", escape(row.scenario_name)), ("clock", escape(row.clock)),
            ("bench", escape(str(s.get("bench", "—")))),
            ("requested duration", fmt(row.duration_s, 1, "s") if row.duration_s else "whole scenario"),
            ("started by", escape(row.started_by or "—")), ("created", _when(row.created_at)),
            ("started", _when(row.started_at)), ("ended", _when(row.ended_at)),
            ("end state", _verdict(row.state)),
            ("reason", escape(row.reason or "—")), ("stopped by", escape(row.stopped_by or "—")),
            ("parameter set", escape(run_meta.get("parameter_set", "—"))),
            ("parameter set sha256", f"<code>{escape(sha)}</code>{note}"),
            ("software version", escape(run_meta.get("software_version", "—"))),
            ("archive", escape(f"{run_meta.get('archive_format', '—')}, rates: " + ", ".join(
                f"{t} {hz} Hz" for t, hz in json.loads(run_meta.get("rates_hz", "{}")).items())))]
    return _kv(rows)


# a real-time run's pacing (rt_worker/worker/clock.py): (label, key, unit)
TIMING = (("tick period", "period_us", "µs"), ("tick lateness p50", "p50_us", "µs"),
          ("tick lateness p99", "p99_us", "µs"), ("tick lateness p99.9", "p999_us", "µs"),
          ("tick lateness max", "max_us", "µs"), ("work per tick p99", "work_p99_us", "µs"),
          ("overruns", "overruns", "ticks"), ("stalls over 1 ms", "stalls_over_1ms", ""))


def _summary(s: dict) -> str:
    idle, slip, t = s.get("idle") or {}, s.get("max_slip") or {}, s.get("timing") or {}
    ebe = s.get("energy_balance_error")
    rows = [("simulated time", fmt(s.get("sim_time_s"), 2, "s")), ("wall time", fmt(s.get("wall_time_s"), 2, "s")),
            ("real-time factor", fmt(s.get("real_time_factor"), 2, "-")), ("ticks (250 µs)", fmt(s.get("steps"))),
            ("distance", fmt(s.get("distance_km"), 3, "km")),
            ("shifts", f"{fmt(s.get('shifts'))} ({fmt(s.get('upshifts'))} up, {fmt(s.get('downshifts'))} down)"),
            ("gears used", ", ".join(map(str, s.get("gears_used") or [])) or "—"),
            ("final gear", fmt(s.get("final_gear"))),
            ("max wheel slip left / right", f"{fmt(slip.get('left'), 3, '-')} / {fmt(slip.get('right'), 3, '-')}"),
            ("max acceleration", fmt(s.get("max_accel_mps2"), 2, "m/s²")),
            ("idle stops", f"{fmt(idle.get('stops'))}, engine {fmt(idle.get('min_rpm'), 0)}–"
                           f"{fmt(idle.get('max_rpm'), 0, 'rpm')}"),
            ("energy balance error", fmt(None if ebe is None else 100 * ebe, 4, "%")),
            *[(f"energy: {k.replace('_', ' ')}", fmt(v / 1e3, 1, "kJ")) for k, v in (s.get("energy_j") or {}).items()],
            ("input drive at its peak rating", fmt((s.get("input_drive") or {}).get("peak_clipped_s"), 3, "s")),
            ("non-finite values", fmt(s.get("nonfinite")))]
    rows += [(label, fmt(t[k], 1 if k == "period_us" else 0, unit)) for label, k, unit in TIMING if k in t]
    return _kv(rows)


def _cycle(c: dict | None) -> str:
    if not c:
        return "<p class='na'>No drive cycle: the scenario follows a profile.</p>"
    ok = c["violations"] == 0
    head = _kv([("cycle", escape(c["name"])),
                ("EPA validity (±2 mph / ±1 s)", _verdict("pass" if ok else "fail")),
                ("violations", f"{c['violations']}, {fmt(c['violation_time_s'], 1, 's')} in all"),
                ("max speed error", fmt(c["max_speed_error_kmh"], 2, "km/h")),
                ("RMSSE", fmt(c["rmsse_kmh"], 2, "km/h"))])
    rows = [(fmt(v["start_s"], 1, "s"), fmt(v["end_s"], 1, "s"), escape(v["kind"]),
             fmt(v["worst_excess_kmh"], 2, "km/h")) for v in c["violation_list"]]
    return head + (_table(("from", "to", "kind", "worst beyond the band"), rows) if rows else "")


def _driveline(d: dict | None) -> str:
    if not d:
        return "<p class='na'>No driveline checks in this summary.</p>"
    rows = [(escape(it["label"]), fmt(it["value"], 3, it["unit"]), fmt(it["limit"], 3, it["unit"]),
             _verdict(it["verdict"]), fmt(it.get("t_s"), 2, "s")) for it in d["items"]]
    return f"<p>verdict {_verdict(d['verdict'])}</p>" + _table(("check", "value", "limit", "verdict", "worst at"), rows)


# shift quality columns: (heading, key of rt_worker/analysis/shift_quality.py, decimals, unit)
SHIFT_COLUMNS = (("start", "t_start_s", 2, "s"), ("duration", "duration_s", 2, "s"), ("dip", "dip_nm", 0, "N m"),
                 ("overshoot", "overshoot_nm", 0, "N m"), ("jerk p-p", "jerk_pp_mps3", 1, "m/s³"),
                 ("flare", "flare_rpm", 0, "rpm"), ("tie-up", "tie_up_nm", 0, "N m"),
                 ("clutch energy", "clutch_energy_j", 0, "J"), ("cut recovery", "cut_recovery_s", 2, "s"))


def _shifts(shifts: list[dict]) -> str:
    if not shifts:
        return "<p class='na'>No shift in this run.</p>"
    head = ("#", "shift", *(f"{h} [{u}]" for h, _, _, u in SHIFT_COLUMNS), "tie-up over limit")
    rows = [(str(i), escape(f"{sh['kind']} {sh['from']}→{sh['to']}") + ("" if sh["complete"] else " (cut off)"),
             *(fmt(sh[k], d) for _, k, d, _ in SHIFT_COLUMNS), _verdict("fail" if sh["tie_up"] else "pass"))
            for i, sh in enumerate(shifts, 1)]
    return _table(head, rows, "small")


def _unit(channel) -> str:
    return by_name(channel).unit if channel in NAMES else ""


def _limits(a: dict) -> str:
    """A safety limit (a trip, an alarm) in its channel's unit."""
    return f"{fmt(a.get('low'))}..{fmt(a.get('high'), 2, _unit(a['channel']))}"


def _safety(s: dict) -> str:
    sf, down = s.get("safety") or {}, (s.get("teardown") or {}).get("safety") or {}
    trips = "; ".join(f"{escape(t['level'])}: {escape(t['channel'])} outside {_limits(t)}" for t in sf.get("trips", []))
    out = _kv([("safe stop during the run", escape(sf.get("safe_stop") or "none")),
               ("trips during the run", trips or "none"),
               ("closing safe stop", escape(down.get("safe_stop") or "none")),
               ("at rest at the end", fmt(down.get("at_rest")))])
    rows = [(fmt(a.get("sim_time_s"), 3, "s"), escape(str(a["level"]).upper()), escape(a["channel"]),
             fmt(a["value"], 3, _unit(a["channel"])), _limits(a)) for a in s.get("alarms") or []]
    return out + (_table(("sim time", "level", "channel", "value", "limit"), rows) if rows
                  else "<p>No safety alarm in this run.</p>")


_EVENT_KEYS = {"type", "run", "seq", "sim_time_s", "wall_time", "from", "to"}


def _events(events: list[dict]) -> str:
    rows = []
    for e in events:
        if e.get("type") == "summary":  # the summary has its own section
            continue
        what = escape(f"{e['from']} → {e['to']}") if e.get("type") == "state" else ""
        unit = _unit(e.get("channel"))  # an alarm's value and limits are in its channel's unit
        rest = "; ".join(f"{escape(k)}: {fmt(v, 3, unit) if k in ('value', 'low', 'high') else escape(str(v))}"
                         for k, v in e.items() if k not in _EVENT_KEYS)
        rows.append((fmt(e.get("sim_time_s"), 3, "s"), _when(e.get("wall_time")), escape(e.get("type", "?")),
                     " ".join(p for p in (what, rest) if p)))
    return _table(("sim time", "wall clock", "type", "detail"), rows, "small")


def build(row: RunRow, mcap: Path) -> str:
    """The report of an ended run with an archive."""
    run_meta = archive.read_metadata(mcap)["til.run"]
    s = row.summary or {}
    validity = (f"<h3>Drive cycle</h3>{_cycle(s.get('cycle'))}<h3>Driveline</h3>{_driveline(s.get('driveline'))}"
                f"<h3>Shift quality</h3>{_shifts(s.get('shifts_detail') or [])}<h3>Safety</h3>{_safety(s)}")
    figures = "".join(f"<figure data-plot='{escape(t)}'>{svg}</figure>" for t, svg in report_plots.plots(row.id, mcap))
    sections = [("identity", "Run", _identity(row, run_meta, s)),
                ("summary", "Summary", _summary(s) if s else "<p class='na'>The run ended without a summary.</p>"),
                ("validity", "Validity", validity), ("events", "Events", _events(archive.read_events(mcap))),
                ("plots", "Main channels", figures)]
    body = "".join(f"<section id='{i}'><h2>{h}</h2>{c}</section>" for i, h, c in sections)
    title = f"Run report {row.id}"
    return (f"<!doctype html><html lang='en'><head><meta charset='utf-8'>{CSP}<title>{escape(title)}</title>"
            f"<style>{CSS}</style></head><body><h1>{escape(title)}</h1><p class='sub'>{escape(row.scenario_name)}, "
            f"{escape(row.clock)} clock, report made {_when(datetime.now(UTC))}</p>{body}</body></html>")
