"""`til warm` from an empty numba cache: a progress line per entry point, every entry point compiled; a second
process then loads every entry point from the cache and compiles nothing."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from rt_worker.worker import warm

REPO = Path(__file__).resolve().parents[2]


def _til_warm(cache_dir: Path) -> tuple[list[dict], str]:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir), PYTHONPATH=str(REPO))
    out = subprocess.run([sys.executable, "-m", "rt_worker.cli", "warm", "--json"], cwd=REPO, env=env,
                         capture_output=True, text=True, stdin=subprocess.DEVNULL, check=False)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout), out.stderr


@pytest.mark.slow
def test_warm_compiles_every_entry_point_once_then_the_cache_serves_them(tmp_path):
    names = [ep.name for ep in warm.ENTRY_POINTS]
    assert names == ["sim", "worker", "bench-server"]

    cold, log = _til_warm(tmp_path / "numba")
    assert [r["name"] for r in cold] == names
    for i, name in enumerate(names, 1):
        tag = f"til warm: [{i}/{len(names)}] {name}: "
        lines = [line for line in log.splitlines() if line.startswith(tag)]
        # one line as it starts (the wait has a name), one when it is done
        assert len(lines) == 2 and lines[1].startswith(f"{tag}compiled "), log
    for r in cold:
        assert r["compiles"] > 0, r
        if r["compiled_in"] == "here":
            assert r["cache_misses"] > 0 and r["cache_hits"] == 0, r
        else:   # two cores or more: the bench server's loop compiled beside the others (warm.py), loaded here
            assert r["name"] == "bench-server" and r["cache_misses"] == 0, r
            assert "til warm: the second process compiled " in log, log
    assert [r["compiled_in"] for r in cold].count("here") >= 2

    cached, log = _til_warm(tmp_path / "numba")
    for r in cached:
        assert r["compiles"] == 0 and r["cache_misses"] == 0 and r["cache_hits"] > 0, r
    assert log.count(": loaded from the cache in ") == len(names), log
