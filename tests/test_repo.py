"""The repository's own contract: README, CI entry point, compose file, console script."""

from __future__ import annotations

import os
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]


def _last_command(script: str) -> str:
    lines = [ln.strip() for ln in script.splitlines()]
    cmds = [ln for ln in lines if ln and not ln.startswith("#")]
    return cmds[-1]


def test_ci_runs_the_readme_test_command():
    ci = ROOT / ".ci" / "run"
    assert ci.is_file(), ".ci/run is missing"
    assert os.access(ci, os.X_OK), ".ci/run is not executable"
    text = ci.read_text()
    assert text.startswith("#!/usr/bin/env bash") or text.startswith("#!/bin/bash")
    assert "set -euo pipefail" in text
    cmd = _last_command(text)
    assert cmd == "make test", f".ci/run must end with `make test`, ends with `{cmd}`"
    assert cmd in (ROOT / "README.md").read_text(), f"README does not show `{cmd}`"


def test_readme_names_both_targets():
    readme = (ROOT / "README.md").read_text()
    for target in ("make run", "make test"):
        assert target in readme, f"README does not mention `{target}`"
    makefile = (ROOT / "Makefile").read_text()
    for target in ("run:", "test:", "bench:"):
        assert f"\n{target}" in makefile, f"Makefile has no `{target}` target"


def test_pyproject_declares_til_console_script():
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert data["project"]["scripts"]["til"] == "til_cli:main"


def test_docker_compose_validates():
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose not installed; `make test` installs it when run as root "
                    "(apt-get install -y docker-compose)")
    out = subprocess.run([exe, "-f", str(ROOT / "docker-compose.yml"), "config", "-q"], cwd=ROOT,
                         capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=60)
    assert out.returncode == 0, out.stderr
    services = subprocess.run([exe, "-f", str(ROOT / "docker-compose.yml"), "config", "--services"], cwd=ROOT,
                              capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=60)
    assert set(services.stdout.split()) >= {"backend", "rt_worker"}


def test_the_worker_is_reachable_only_on_an_internal_network_and_with_the_keys():
    """Issue 12: the worker's ports were bound to 0.0.0.0 on a network the outside could reach."""
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    worker, backend = compose["services"]["rt_worker"], compose["services"]["backend"]
    assert "ports" not in worker and "expose" not in worker
    assert all(compose["networks"][n].get("internal") is True for n in worker["networks"])
    assert set(worker["networks"]) <= set(backend["networks"])
    assert "--keys" in worker["command"]
    keys_in_worker = {v.split(":")[1] for v in worker["volumes"]}
    assert "/keys" in keys_in_worker and backend["environment"]["TIL_WORKER_KEYS_DIR"] == "/keys"
