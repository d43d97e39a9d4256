"""A parameter set: one JSON file per component under maps/params/<set>/, validated against each
component's metadata table, plus the ETP crank-angle maps. Produces the numba-ready parameter tuples of
the model side and of the simulated bench, and a hash that identifies exactly what was loaded.

Overlays: results (an applied calibration) are data, not source. When the environment variable
TIL_PARAMS_OVERLAY names a folder (the backend sets it to DATA/params), a file <folder>/<set>/<component>.json
there replaces the same file of maps/params/<set>/ for a set loaded by name, validated the same way; the
sha256 of the set covers what was loaded, overlays included.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

from rt_worker.bench import dynos, tcu
from rt_worker.bench import gearbox as gb
from rt_worker.bench import torque_converter as tc
from rt_worker.bench.plant import BenchParams
from rt_worker.model import brake, driver, ecu, engine, tire, vehicle
from rt_worker.model.side import ModelParams
from rt_worker.model.torque_pulse import inertia_map, load_etp_maps
from rt_worker.params import MAPS_DIR, PARAMS_DIR, ParamError, read_json

# file stem -> (spec, extra validation or None)
COMPONENTS = {
    "engine": (engine.SPEC, engine.validate),
    "ecu": (ecu.SPEC, ecu.validate),
    "torque_cut": (ecu.CUT_SPEC, ecu.validate_cut),
    "tire": (tire.SPEC, tire.validate),
    "brake": (brake.SPEC, None),
    "vehicle": (vehicle.SPEC, vehicle.validate),
    "driver": (driver.SPEC, None),
    "input_dyno": (dynos.INPUT_SPEC, None),
    "output_dyno": (dynos.OUTPUT_SPEC, None),
    "torque_converter": (tc.SPEC, tc.validate),
    "gearbox": (gb.SPEC, gb.validate),
    "tcu": (tcu.SPEC, None),
}
ETP_MAPS = MAPS_DIR / "etp" / "etp_maps.json"


OVERLAY_ENV = "TIL_PARAMS_OVERLAY"


@dataclass(frozen=True)
class ParameterSet:
    name: str
    model: ModelParams
    bench: BenchParams
    values: dict          # component -> key -> value, as loaded (overrides applied)
    sha256: str
    overlaid: tuple[str, ...] = ()  # the components read from the overlay folder


def list_sets() -> list[str]:
    return sorted(p.name for p in PARAMS_DIR.iterdir() if p.is_dir())


def overlay_folder(name: str) -> Path | None:
    """The overlay folder of a named set (TIL_PARAMS_OVERLAY/<name>), None when no overlay is configured."""
    root = os.environ.get(OVERLAY_ENV)
    return Path(root) / name if root else None


def _set_folder(name_or_dir: str | Path) -> tuple[Path, Path | None]:
    """(the set's folder, its overlay folder or None): a folder given as a path has no overlay."""
    folder = Path(name_or_dir)
    if folder.is_dir():
        return folder, None
    folder = PARAMS_DIR / str(name_or_dir)
    if not folder.is_dir():
        raise ParamError(f"parameter set '{name_or_dir}' not found (known: {', '.join(list_sets())})")
    return folder, overlay_folder(str(name_or_dir))


def component_files(name_or_dir: str | Path = "reference") -> dict[str, Path]:
    """The file each component is read from: the overlay's where it has one, else the set's own."""
    folder, overlay = _set_folder(name_or_dir)
    for where in (folder, overlay):
        extra = sorted(p.stem for p in where.glob("*.json") if p.stem not in COMPONENTS) if where else []
        if extra:
            raise ParamError(f"{where / (extra[0] + '.json')}: not a component (known: {', '.join(COMPONENTS)})")
    return {stem: overlay / f"{stem}.json" if overlay and (overlay / f"{stem}.json").is_file()
            else folder / f"{stem}.json" for stem in COMPONENTS}


def load_components(name_or_dir: str | Path = "reference", overrides: dict | None = None):
    """(folder, raw values, validated tuples) of every component of a set, without the ETP maps."""
    folder, _ = _set_folder(name_or_dir)
    files = component_files(name_or_dir)
    raw = {stem: read_json(path) for stem, path in files.items()}
    for dotted, value in (overrides or {}).items():
        comp, _, key = dotted.partition(".")
        if comp not in raw:
            raise ParamError(f"override '{dotted}': unknown component '{comp}' (known: {', '.join(COMPONENTS)})")
        if key not in COMPONENTS[comp][0].params:
            raise ParamError(f"override '{dotted}': unknown key '{key}' in {comp}")
        raw[comp][key] = value
    tuples = {}
    for stem, (spec, check) in COMPONENTS.items():
        src = str(files[stem])
        tuples[stem] = spec.build(raw[stem], src)
        if check is not None:
            check(tuples[stem], src)
    return folder, raw, tuples


def load(name_or_dir: str | Path = "reference", overrides: dict | None = None,
         etp_maps: str | Path | None = None) -> ParameterSet:
    """Load and validate a set; overrides {"component.key": value} replace single values (scenarios use
    them for variants) and are validated like the files. etp_maps: another crank-angle map file than
    maps/etp/etp_maps.json (e.g. one just identified)."""
    folder, raw, tuples = load_components(name_or_dir, overrides)
    etp_path = Path(etp_maps) if etp_maps is not None else ETP_MAPS
    etp = load_etp_maps(etp_path)
    e = tuples["engine"]
    g_in = inertia_map(e.bore_m, e.stroke_m, e.conrod_m, e.reciprocating_mass_kg, int(e.cylinders))
    gp = tuples["gearbox"]
    ip = tuples["input_dyno"]
    model = ModelParams(e, tuples["ecu"], tuples["torque_cut"], tuples["tire"],
                        tire.surface_peaks(tuples["tire"]), tuples["brake"],
                        tuples["vehicle"], tuples["driver"], etp.kc_speed_rpm, etp.kc_pedal, etp.kc_table,
                        ip.rotor_inertia_kg_m2)
    bench = BenchParams(ip, tuples["output_dyno"], tuples["torque_converter"], gp, tuples["tcu"],
                        int(ip.playback_substeps), gb.element_rows(gp), gb.element_capacity(gp),
                        gb.inertias(gp, ip.rotor_inertia_kg_m2, tuples["torque_converter"].pump_inertia_kg_m2),
                        g_in, etp.g_c, etp.g_c_misfire)
    blob = json.dumps(raw, sort_keys=True).encode() + etp_path.read_bytes()
    overlaid = tuple(stem for stem, path in component_files(name_or_dir).items() if path.parent != folder)
    return ParameterSet(folder.name, model, bench, raw, hashlib.sha256(blob).hexdigest(), overlaid)
