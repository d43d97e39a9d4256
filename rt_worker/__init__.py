"""TiL test-cell: real-time models, simulated bench, worker."""

import hashlib
import os
from pathlib import Path

# Modules with no numba code whose names no numba code reads (the njit code lives in model/, bench/,
# safety.py, sim.py, worker/paced.py, wire.py, handover.py, bench_serve.py,
# analysis/driveline_validity.py; constants come from
# signals.py, params, the components, worker/clock.py). Editing these must not recompile the step: the suite
# and every worker process would spend minutes on it.
_PURE_PYTHON_DIRS = ("analysis", "calibration", "etp", "worker")
_PURE_PYTHON_FILES = ("cli.py", "benchmark.py", "plot.py", "cycles.py", "scenario.py")
_NUMBA_IN_PURE_DIRS = ("worker/paced.py", "worker/clock.py",  # the compiled loop
                       "worker/wire.py", "worker/handover.py", "worker/bench_serve.py",
                       "analysis/driveline_validity.py")                        # and what they read


def _pure_python(rel: Path) -> bool:
    if rel.as_posix() in _NUMBA_IN_PURE_DIRS:
        return False
    return rel.parts[0] in _PURE_PYTHON_DIRS or rel.as_posix() in _PURE_PYTHON_FILES


def _numba_cache_dir() -> str:
    """numba's on-disk cache checks only the file of the cached function, not the files of the
    functions it inlined, so a stale cache would silently run old physics. Key the cache folder on
    the hash of every source file of the package instead."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        if _pure_python(p.relative_to(root)):
            continue
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    base = Path(os.environ.get("TIL_CACHE_DIR", Path.home() / ".cache" / "til"))
    return str(base / "numba" / h.hexdigest()[:16])


if "NUMBA_CACHE_DIR" not in os.environ:
    os.environ["NUMBA_CACHE_DIR"] = _numba_cache_dir()
    try:  # numba imported before us: its config has already read the environment
        import sys

        if "numba" in sys.modules:
            sys.modules["numba"].config.CACHE_DIR = os.environ["NUMBA_CACHE_DIR"]
    except AttributeError:
        pass
