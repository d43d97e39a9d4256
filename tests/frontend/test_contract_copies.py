"""The console holds no copy of the worker/backend contract (issue 14): no list of run states, no settable range
written into its sources; it reads them from GET /api/contract (tests/frontend/test_console.py checks what the
page then shows)."""

import re
from pathlib import Path

from rt_worker.worker import contract

FRONTEND = Path(__file__).resolve().parents[2] / "frontend"
SOURCES = sorted([*(FRONTEND / "js").rglob("*.js"), FRONTEND / "index.html"])
# states only a run has (calibration jobs are "running", "finished", "failed" too)
RUN_ONLY = ("loading", "stopping", "aborted", "faulted")


def test_no_source_lists_run_states():
    assert len(SOURCES) > 5
    for path in SOURCES:
        text = path.read_text()
        named = {s for s in RUN_ONLY if re.search(rf"""["'`]{s}["'`]|\b{s}\s*:""", text)}
        assert len(named) < 2, f"{path.relative_to(FRONTEND)} lists run states {sorted(named)}: read the contract"


def test_no_source_writes_a_settable_range():
    for path in SOURCES:
        text = path.read_text()
        for s in contract.SETTABLE.values():
            for bound in {f"{s.low:g}", f"{s.high:g}"} - {"0", "1"}:
                b = re.escape(bound)
                hits = re.findall(rf"""(?:min|max)=["']?{b}\b|\({b}\.\.|±{bound.lstrip('-')}\b""", text)
                assert not hits, f"{path.relative_to(FRONTEND)} writes {s.name}'s bound {bound}: read the contract"
