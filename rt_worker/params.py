"""Parameters as data: each component declares a metadata table (key, unit, min, max) and its values live
in a JSON file under maps/params/<set>/. Loading validates: an unknown key, a missing key, a value out of
range or a table of the wrong length is an error naming the file, the key and the allowed range.

Loaded values become a namedtuple (floats and float64 arrays) that numba compiles to constant-offset
field access, so the 4 kHz step reads parameters by name at no cost.
"""

from __future__ import annotations

import json
import math
import sys
from collections import namedtuple
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MAPS_DIR = Path(__file__).resolve().parent.parent / "maps"
PARAMS_DIR = MAPS_DIR / "params"


class ParamError(ValueError):
    """A parameter file is wrong; the message names the file, the key and what is allowed."""


@dataclass(frozen=True)
class Param:
    key: str
    unit: str
    min: float
    max: float
    description: str
    # None: a scalar; "n": a table of any length >= 2; an int: a table of exactly that length;
    # "same:<key>": a table as long as another table of the same component; a tuple (rows, cols) of
    # those: a 2-D table (a list of rows).
    shape: None | str | int | tuple = None


class ParamSpec:
    """The metadata table of one component; `tuple_type` is the numba-friendly namedtuple."""

    def __init__(self, component: str, params: list[Param], module: str):
        self.component = component
        self.params = {p.key: p for p in params}
        name = f"{component.title().replace('_', '')}Params"
        self.tuple_type = namedtuple(name, list(self.params), module=module)
        # a module attribute, so pickle (and numba's on-disk cache) can find the class by name
        setattr(sys.modules[module], name, self.tuple_type)

    def table(self) -> list[dict]:
        """The metadata as rows, for documentation and the API."""
        return [dict(key=p.key, unit=p.unit, min=p.min, max=p.max, description=p.description,
                     shape=p.shape) for p in self.params.values()]

    def build(self, values: dict, source: str):
        unknown = sorted(set(values) - set(self.params))
        if unknown:
            raise ParamError(f"{source}: unknown key '{unknown[0]}' in {self.component} "
                             f"(allowed: {', '.join(self.params)})")
        missing = [k for k in self.params if k not in values]
        if missing:
            raise ParamError(f"{source}: missing key '{missing[0]}' in {self.component}")
        out = {}
        for key, p in self.params.items():
            out[key] = self._check(p, values[key], values, source)
        return self.tuple_type(**out)

    def _check(self, p: Param, v, values: dict, source: str):
        rng = f"allowed [{p.min:g}, {p.max:g}] {p.unit}"
        if p.shape is None:
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ParamError(f"{source}: key '{p.key}' must be a number ({rng}), got {v!r}")
            if not p.min <= v <= p.max:
                raise ParamError(f"{source}: key '{p.key}' = {v:g} is out of range ({rng})")
            return float(v)
        shape = p.shape if isinstance(p.shape, tuple) else (p.shape,)
        rows = v if len(shape) == 2 and isinstance(v, list) else [v]
        for row in rows:
            if not isinstance(row, list) or not all(isinstance(x, int | float) and not isinstance(x, bool)
                                                    for x in row):
                what = "a list of lists" if len(shape) == 2 else "a list"
                raise ParamError(f"{source}: key '{p.key}' must be {what} of numbers ({rng}), got {v!r}")
        arr = np.asarray(v, dtype=np.float64)
        for axis, want in enumerate(shape):
            if isinstance(want, str) and want.startswith("same:"):
                want = len(values.get(want[5:], []))
            n = arr.shape[axis] if arr.ndim > axis else 0
            if (want == "n" and n < 2) or (want != "n" and n != want) or arr.ndim != len(shape):
                need = "at least 2" if want == "n" else str(want)
                raise ParamError(f"{source}: key '{p.key}' needs {need} entries on axis {axis}, "
                                 f"got shape {list(arr.shape)}")
        bad = np.argwhere(~np.isfinite(arr) | (arr < p.min) | (arr > p.max))
        if bad.size:
            i = tuple(int(j) for j in bad[0])
            idx = "".join(f"[{j}]" for j in i)
            raise ParamError(f"{source}: key '{p.key}'{idx} = {arr[i]:g} is out of range ({rng})")
        return arr


def read_json(path: Path) -> dict:
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ParamError(f"{path}: file not found") from None
    except json.JSONDecodeError as e:
        raise ParamError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(data, dict):
        raise ParamError(f"{path}: the top level must be an object of key: value")
    # "_"-keys are notes for people and tools (`_comment`, a calibration's `_provenance`), not parameters;
    # every other unknown key stays an error
    return {k: v for k, v in data.items() if not k.startswith("_")}


def require_increasing(params, key: str, source: str) -> None:
    """Interpolation tables need strictly increasing breakpoints."""
    arr = getattr(params, key)
    if np.any(np.diff(arr) <= 0):
        raise ParamError(f"{source}: key '{key}' must be strictly increasing")
