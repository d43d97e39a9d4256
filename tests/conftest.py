"""Shared helpers: scenario runs are cached per test session (the physics is deterministic, so one
run can serve several assertions)."""

import functools

import pytest

from rt_worker import scenario, sim


@functools.cache
def run_library(name: str, duration_s: float | None = None, overrides: tuple = ()):
    sc = scenario.load(name)
    if overrides:
        sc = sc.model_copy(update={"overrides": {**sc.overrides, **dict(overrides)}})
    return sim.simulate(sc, duration_s=duration_s)


@pytest.fixture
def run():
    return run_library
