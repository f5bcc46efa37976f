"""Schemathesis against a real server: no 5xx, no response outside the schema, no undocumented status (issue 12).

The fuzzing itself is ``bench/api_fuzz.py`` (one code path for the CI gate
and the figures in docs/benchmarks.md): a real ``evohil server`` with runs of
every optimizer, queued trials, a leased and a measured one; schemathesis with
``--checks all`` (but positive_data_acceptance, see the bench), a fixed seed,
the operator's token and a robot's.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import STORES

ROOT = Path(__file__).resolve().parent.parent
pytestmark = [pytest.mark.e2e, pytest.mark.parametrize("store", STORES, indirect=True)]


def test_schemathesis_finds_no_server_error_schema_violation_or_undocumented_status(database_url, tmp_path):
    figures_path = tmp_path / "api_fuzz.json"
    args = [sys.executable, str(ROOT / "bench" / "api_fuzz.py"), "--json", str(figures_path), "--seed", "1", "--max-examples", "20"]
    if not database_url.startswith("sqlite"):
        args += ["--database-url", database_url]
    done = subprocess.run(args, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    figures = json.loads(figures_path.read_text())
    print(f"schemathesis on {figures['store']}: {figures['cases']} cases, server answered {figures['requests_answered']}")  # the count this test saw
    assert set(figures["runs"]) == {"operator any ids", "operator seeded ids", "robot any ids", "robot seeded ids"}
    assert figures["cases"] >= 1000
    for name, run in figures["runs"].items():
        assert (run["failures"], run["errors"], run["exit_code"]) == ({}, {}, 0), f"{name}:\n{run['output_tail']}"
    assert figures["requests_answered"].get("5xx", 0) == 0
    # The seeded passes reached the code behind the ids: some requests succeeded.
    assert figures["requests_answered"]["2xx"] > 0
