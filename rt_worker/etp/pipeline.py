"""`til etp identify`: a directory of recordings in, ETP maps with provenance and a validation out.

Nothing is written unless every step succeeded: the maps and the report go to temporary files that are
renamed into place at the end.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from rt_worker import paramset
from rt_worker.etp import identify, validate
from rt_worker.etp.measurement import load_directory
from rt_worker.model.torque_pulse import EtpMaps, inertia_map, save_etp_maps


@dataclass
class Result:
    maps: EtpMaps
    provenance: dict
    fit_summary: dict
    held_out: list[dict]        # validate.point_metrics per held-out recording
    misfire_held_out: list[dict]
    points: list                # identify.PointPulse, all accepted recordings
    rejected: list[str]


def engine_inertia_map(params: str = "reference"):
    e = paramset.load_components(params)[1]["engine"]
    return inertia_map(e["bore_m"], e["stroke_m"], e["conrod_m"], e["reciprocating_mass_kg"], int(e["cylinders"]),
                       n_points=identify.N_POINTS), e


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def identify_directory(data_dir, params: str = "reference", skip_bad: bool = False,
                       n_basis: int | None = None, progress: Callable[[str], None] | None = None) -> Result:
    t0 = time.perf_counter()
    good, bad = load_directory(data_dir)
    rejected = [str(e) for e in bad]
    if bad and not skip_bad:
        raise identify.IdentificationError(
            f"{len(bad)} recording(s) rejected (nothing written; --skip-bad leaves them out):\n  "
            + "\n  ".join(rejected))
    if progress:
        progress(f"read {len(good)} recordings ({len(bad)} rejected) in {time.perf_counter() - t0:.1f} s")
    g_in, engine = engine_inertia_map(params)
    points = [identify.reduce_point(m, g_in) for m in good]
    maps, summary = identify.fit_maps(points, int(engine["cylinders"]), n_basis=n_basis)
    held = [validate.point_metrics(maps, p) for p in points if p.role == "validate" and p.misfire_cylinder == 0]
    held_mis = [validate.point_metrics(maps, p) for p in points if p.role == "validate" and p.misfire_cylinder > 0]
    fit = [validate.point_metrics(maps, p) for p in points if p.role == "fit" and p.misfire_cylinder == 0]
    prov = {
        "generator": "til etp identify (rt_worker.etp)",
        "date_utc": dt.datetime.now(dt.UTC).replace(microsecond=0).isoformat(),
        "data_dir": str(data_dir),
        "engine_geometry": {k: engine[k] for k in ("bore_m", "stroke_m", "conrod_m", "reciprocating_mass_kg",
                                                   "cylinders")},
        "inputs": [{"file": os.path.basename(m.source), "sha256": _sha256(m.source), "role": m.role,
                    "speed_rpm": round(m.mean_speed_rpm, 2), "pedal": m.pedal, "misfire_cylinder": m.misfire_cylinder,
                    "cycles": p.n_cycles, "cycle_spread_nm": round(p.cycle_spread_nm, 3),
                    "sensor_bandwidth_hz": m.torque_sensor_bandwidth_hz}
                   for m, p in zip(good, points, strict=True)],
        "rejected": rejected,
        "fit": summary,
        "residuals": {"fit_points": _rounded(validate.summarize(fit)),
                      "held_out": _rounded(validate.summarize(held)),
                      "misfire_held_out": _rounded(validate.summarize(held_mis))},
        "map_lookup": "k_c,j bilinear in (speed_rpm, pedal), clamped at the grid edges (torque_pulse.kc_lookup)",
        "mean_torque": "not in the maps: the RT model commands it; maps are zero-mean",
    }
    if progress:
        progress(f"identified {summary['n_basis']} basis maps from {len(fit)} fit points, validated on "
                 f"{len(held)} held-out points in {time.perf_counter() - t0:.1f} s")
    return Result(maps, prov, summary, held, held_mis, points, rejected)


def _rounded(d):
    if isinstance(d, dict):
        return {k: _rounded(v) for k, v in d.items()}
    if isinstance(d, float):
        return round(d, 5)
    return d


def write_outputs(result: Result, out, report=None) -> None:
    """Write the map (and the report figure) atomically: temporary names first, renamed at the end."""
    out = Path(out)
    tmp_map = out.with_name(out.name + ".tmp")
    save_etp_maps(tmp_map, result.maps, result.provenance)
    tmp_png = None
    try:
        if report is not None:
            from rt_worker.etp.report import plot_report

            report = Path(report)
            tmp_png = report.with_name(report.name + ".tmp.png")
            plot_report(result, tmp_png)
            tmp_png.replace(report)
        tmp_map.replace(out)
    finally:
        for p in (tmp_map, tmp_png):
            if p is not None and p.exists():
                p.unlink()
