"""`evohil export nqc`: an evolved behaviour as a standalone NQC program that the real nqc compiles."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from conftest import OPERATOR_TOKEN
from evohil.operator_client import OperatorClient
from test_cli import evohil
from test_robot_daemon import make_daemon

pytestmark = pytest.mark.skipif(shutil.which("nqc") is None, reason="nqc is not installed (apt-get install nqc; .ci/run does)")


def test_export_nqc_of_the_best_and_of_a_chosen_individual_compiles(live_server, tmp_path):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    run = op.create_run({"ga": {"population_size": 4, "generations": 2}})
    make_daemon(live_server.url, token, tmp_path / "outbox").run(exit_when_idle=True)
    best = op.run(run["id"])["best"]

    out = tmp_path / "best.nqc"
    exported = evohil("export", "nqc", str(run["id"]), "-o", str(out), "--server", live_server.url)
    assert exported.returncode == 0, exported.stderr
    assert f"best individual {best['individual_id']}" in exported.stdout
    compiled = subprocess.run(["nqc", "-TRCX", f"-O{tmp_path / 'best.rcx'}", str(out)], capture_output=True, text=True)
    assert compiled.returncode == 0, compiled.stderr
    assert (tmp_path / "best.rcx").read_bytes()[:4] == b"RCXI"

    other = op.individuals(run["id"], 0)[1]
    to_stdout = evohil("export", "nqc", str(run["id"]), "--individual", str(other["id"]), "--duration", "50", "--server", live_server.url)
    assert to_stdout.returncode == 0 and "task main" in to_stdout.stdout

    missing = evohil("export", "nqc", str(run["id"]), "--individual", "9999", "--server", live_server.url)
    assert missing.returncode == 1 and "HTTP 404" in missing.stderr
