"""A schemathesis run over the OpenAPI (its own CLI, as a lab's CI would run it): whatever it generates, the
server answers without a 5xx and in the shape the schema documents. Against the real app with a real worker
(a fuzzed request that happens to start a run runs)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

SCHEMATHESIS = str(Path(sys.executable).parent / "schemathesis")


def test_no_server_error_anywhere(backend_factory, tmp_path):
    b = backend_factory()
    token = b.token("admin", "schemathesis")  # not the bootstrap token: a fuzzed revoke of id 1 is harmless
    p = subprocess.run(
        [SCHEMATHESIS, "run", f"{b.url}/openapi.json", "--checks", "not_a_server_error,response_schema_conformance",
         "--header", f"Authorization: Bearer {token}", "--max-examples", "25", "--seed", "1",
         "--report", "junit", "--report-dir", str(tmp_path), "--workers", "1"],
        capture_output=True, text=True, timeout=900, cwd=tmp_path)
    out = p.stdout + p.stderr
    assert p.returncode == 0, out[-6000:]
    assert "No issues found" in out or "passed" in out, out[-3000:]
