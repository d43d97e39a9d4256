"""Bench adapters by name (`til worker --bench NAME`, WorkerRun(bench=NAME)), as python-can finds its interfaces.

Built-ins: `inprocess` (this process's SimulatedBench) and `udp` (`til bench-server`, or any gateway that speaks
docs/bench-protocol.md). Others come from installed packages through the entry-point group `til.benches`:

    [project.entry-points."til.benches"]
    mydrive = "my_package.adapter:MyDriveBench"

or from register(name, factory) at run time. A factory is a callable taking the run's BenchSettings and returning
a bench/interface.py Bench; it is loaded only when its name is asked for.

This module lives in worker/ (not bench/, the plant's package) because it holds no numba code: editing it must not
change the numba cache key (rt_worker/__init__.py).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any

from rt_worker.bench.interface import Bench

ENTRY_POINT_GROUP = "til.benches"
BUILTIN = {"inprocess": "rt_worker.worker.inprocess_bench:InProcessBench",
           "udp": "rt_worker.worker.udp_bench:from_settings"}
_registered: dict[str, Callable[[BenchSettings], Bench]] = {}


@dataclass(frozen=True)
class BenchSettings:
    """What the worker knows about the run when it makes its bench; an adapter takes what it needs.

    clock: realtime | stepped | batch. address: where a remote bench listens (the adapter's own type, e.g. a
    udp_bench.BenchAddress), None for its default. reply_timeout_s: None for the adapter's default for the clock.
    max_lost: replies lost in a row that fault the run."""

    clock: str = "stepped"
    address: Any = None
    reply_timeout_s: float | None = None
    max_lost: int = 8


class UnknownBench(ValueError):
    """A bench name that no built-in, register() call or installed `til.benches` entry point provides."""


def register(name: str, factory: Callable[[BenchSettings], Bench]) -> None:
    """Make `factory` available as bench `name` in this process (a built-in name cannot be replaced)."""
    if not name or not name.replace("-", "").replace("_", "").isalnum():
        raise ValueError(f"bench name {name!r}: letters, digits, '-' and '_' only")
    if name in BUILTIN:
        raise ValueError(f"bench name {name!r} is a built-in adapter")
    if not callable(factory):
        raise TypeError(f"bench {name!r}: the factory must be callable, not {type(factory).__name__}")
    _registered[name] = factory


def _installed() -> dict:
    """The `til.benches` entry points of the installed distributions (sys.path as it is now)."""
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def names() -> list[str]:
    """Every bench name known now: built-ins, registered, installed."""
    return sorted(set(BUILTIN) | set(_registered) | set(_installed()))


def _load(ref: str):
    module, _, attr = ref.partition(":")
    return getattr(importlib.import_module(module), attr)


def factory(name: str) -> Callable[[BenchSettings], Bench]:
    """The factory of bench `name`; UnknownBench (listing the known names) if there is none."""
    if name in BUILTIN:
        return _load(BUILTIN[name])
    if name in _registered:
        return _registered[name]
    ep = _installed().get(name)
    if ep is None:
        raise UnknownBench(f"unknown bench {name!r}; known: {', '.join(names())} (adapters register through the "
                           f"'{ENTRY_POINT_GROUP}' entry-point group)")
    return ep.load()


def create(name: str, settings: BenchSettings) -> Bench:
    """A new adapter of bench `name` for one run."""
    bench = factory(name)(settings)
    if not isinstance(bench, Bench):
        raise TypeError(f"bench {name!r}: its factory returned a {type(bench).__name__}, not a "
                        f"rt_worker.bench.interface.Bench")
    return bench
