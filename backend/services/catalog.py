"""Scenarios, schedules and cycles as the API sees them: the library in maps/ (read-only) plus what users
stored in the catalog; and the one way a scenario body is resolved and validated before it is stored or run.

A stored scenario may name a stored schedule (`"schedules": "hill-split"`) and a stored or library cycle
(`"cycle": "my-route"`); both are resolved into the body sent to the worker (a worker on another host has no
catalog). File paths are not accepted for cycles or parameter sets through the API: the server's files are
not the client's to read.
"""

from __future__ import annotations

import copy
import functools

import yaml
from pydantic import ValidationError
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.db import CycleRow, ScenarioRow, ScheduleRow
from rt_worker import cycles, paramset
from rt_worker import scenario as scenario_mod
from rt_worker.params import ParamError


class BodyError(ValueError):
    """Invalid input, FastAPI's error shape: errors = [{"loc": [...], "msg": ..., "type": ...}]."""

    def __init__(self, errors: list[dict]):
        super().__init__("; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in errors))
        self.errors = errors


class NotFound(LookupError):
    pass


def error(loc: list, msg: str, kind: str = "value_error") -> BodyError:
    return BodyError([{"loc": loc, "msg": msg, "type": kind}])


def pydantic_errors(e: ValidationError, prefix: list) -> BodyError:
    return BodyError([{"loc": [*prefix, *e_["loc"]], "msg": e_["msg"], "type": e_["type"]} for e_ in e.errors()])


# ------------------------------------------------------------------------------------------------ cycles


def cycle_names(session: Session) -> list[str]:
    return sorted(cycles.LIBRARY) + sorted(session.scalars(select(CycleRow.name)))


def get_cycle(session: Session, name: str) -> tuple[cycles.DriveCycle, str]:
    """(cycle, "library" | "user")."""
    if name.lower() in cycles.LIBRARY:
        return _library_cycle(name.lower()), "library"
    row = session.scalar(select(CycleRow).where(CycleRow.name == name))
    if row is None:
        raise NotFound(f"no drive cycle '{name}'")
    return scenario_mod.InlineCycle(name=row.name, time_s=row.time_s, speed_kmh=row.speed_kmh).to_cycle(), "user"


# --------------------------------------------------------------------------------------------- scenarios


def library_body(name: str) -> dict:
    path = scenario_mod.SCENARIO_DIR / f"{name}.yaml"
    return copy.deepcopy(_library_body(path, path.stat().st_mtime_ns))  # callers may change their copy


@functools.lru_cache(maxsize=256)
def _library_body(path, mtime_ns: int) -> dict:
    return yaml.safe_load(path.read_text())


@functools.lru_cache(maxsize=32)
def _library_cycle(name: str) -> cycles.DriveCycle:
    return cycles.load_cycle(name)  # a frozen DriveCycle with read-only arrays: safe to share


def lookup_scenario(session: Session, ref: int | str) -> tuple[str, dict, int | None]:
    """(name, stored body, catalog id or None for the library) of a catalog id, stored name or library name."""
    if isinstance(ref, int) or (isinstance(ref, str) and ref.isdigit()):
        row = session.get(ScenarioRow, int(ref)) if 0 < int(ref) <= 2**62 else None
        if row is None:
            raise NotFound(f"no scenario with id {ref}")
        return row.name, row.body, row.id
    row = session.scalar(select(ScenarioRow).where(ScenarioRow.name == ref))
    if row is not None:
        return row.name, row.body, row.id
    if ref in scenario_mod.library():
        return ref, library_body(ref), None
    raise NotFound(f"no scenario '{ref}' (library: {', '.join(scenario_mod.library())})")


def resolve(session: Session, body: dict, loc: list) -> dict:
    """The body with its schedule and cycle references replaced by their content; BodyError on a bad one."""
    if not isinstance(body, dict):
        raise error(loc, "a scenario is a JSON object", "dict_type")
    out = dict(body)
    sched = out.get("schedules")
    if isinstance(sched, str):
        row = session.scalar(select(ScheduleRow).where(ScheduleRow.name == sched))
        if row is None:
            raise error([*loc, "schedules"], f"no stored schedule '{sched}'")
        out["schedules"] = row.body
    cyc = out.get("cycle")
    if isinstance(cyc, str):
        if cyc.lower() not in cycles.LIBRARY:
            row = session.scalar(select(CycleRow).where(CycleRow.name == cyc))
            if row is None:
                raise error([*loc, "cycle"], f"no drive cycle '{cyc}' (library: {', '.join(cycles.LIBRARY)}, "
                                              "or one imported through /api/cycles)")
            out["cycle"] = {"name": row.name, "time_s": row.time_s, "speed_kmh": row.speed_kmh}
    return out


def validate(body: dict, loc: list) -> tuple[scenario_mod.Scenario, str]:
    """(the scenario, its parameter set's sha256) of a resolved body; BodyError naming the field otherwise."""
    try:
        sc = scenario_mod.Scenario.model_validate(body)
    except ValidationError as e:
        raise pydantic_errors(e, loc) from None
    if sc.parameter_set not in paramset.list_sets():
        raise error([*loc, "parameter_set"], f"unknown parameter set '{sc.parameter_set}' "
                                              f"(known: {', '.join(paramset.list_sets())})")
    try:
        ps = paramset.load(sc.parameter_set, sc.overrides)
    except (ParamError, ValueError, TypeError) as e:
        raise error([*loc, "overrides"], str(e)) from None
    return sc, ps.sha256
