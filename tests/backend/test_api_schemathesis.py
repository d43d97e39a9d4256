"""A schemathesis run over the OpenAPI (its own CLI, as a lab's CI would run it): whatever it generates, the
server answers without a 5xx and in the shape the schema documents. Against the real app with a real worker
(a fuzzed request that happens to start a run runs). The hooks (schemathesis_hooks.py) also send what JSON
Schema has no words for: NaN, ±Infinity, numbers beyond the float range and huge integers, in bodies, queries
and paths (issue 12: they gave 500s)."""

from __future__ import annotations

import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

SCHEMATHESIS = str(Path(sys.executable).parent / "schemathesis")
HOOKS = Path(__file__).with_name("schemathesis_hooks.py")


def test_no_server_error_anywhere_nan_infinity_and_huge_numbers_included(backend_factory, tmp_path):
    b = backend_factory()
    token = b.token("admin", "schemathesis")  # not the bootstrap token: a fuzzed revoke of id 1 is harmless
    p = subprocess.run(
        [SCHEMATHESIS, "run", f"{b.url}/openapi.json", "--checks", "not_a_server_error,response_schema_conformance",
         "--header", f"Authorization: Bearer {token}", "--max-examples", "25", "--seed", "1",
         "--report", "junit", "--report-dir", str(tmp_path), "--workers", "1",
         # revoking its own token would leave the rest of the run 401s (revocation: test_api_roles.py)
         "--exclude-operation-id", "revoke_token"],
        capture_output=True, text=True, timeout=900, cwd=tmp_path, env={**os.environ, "SCHEMATHESIS_HOOKS": str(HOOKS)})
    out = p.stdout + p.stderr
    assert p.returncode == 0, out[-6000:]
    assert "No issues found" in out or "passed" in out, out[-3000:]
    suites = ET.parse(next(tmp_path.rglob("*.xml"))).getroot()
    cases = suites.iter("testcase")
    assert sum(1 for _ in cases) > 20  # every operation was tried, not a run that tested nothing
    assert "Server error" not in out
