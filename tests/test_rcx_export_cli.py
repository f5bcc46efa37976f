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


def test_the_server_writes_the_program_the_page_downloads_and_refuses_what_it_cannot(live_server, tmp_path):
    import httpx

    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    operator = {"Authorization": f"Bearer {OPERATOR_TOKEN}"}
    fresh = op.create_run({"ga": {"population_size": 4, "generations": 2}})
    unmeasured = httpx.get(f"{live_server.url}/api/v1/runs/{fresh['id']}/export/nqc", headers=operator)
    assert unmeasured.status_code == 404 and "no measured individual yet" in unmeasured.text
    cmaes = op.create_run({"optimizer": "cmaes", "robot_kind": "function-nd"})
    other_kind = httpx.get(f"{live_server.url}/api/v1/runs/{cmaes['id']}/export/nqc", headers=operator)
    assert other_kind.status_code == 409 and "NQC programs are for rcx-wallfollower behaviours" in other_kind.text
    refused = evohil("export", "nqc", str(cmaes["id"]), "--server", live_server.url)
    assert refused.returncode == 1 and "NQC programs are for rcx-wallfollower" in refused.stderr and "Traceback" not in refused.stderr
    chosen = op.individuals(fresh["id"], 0)[2]
    program = httpx.get(f"{live_server.url}/api/v1/runs/{fresh['id']}/export/nqc?individual={chosen['id']}&duration=50", headers=operator)
    assert program.headers["content-disposition"] == f'attachment; filename="run-{fresh["id"]}-individual-{chosen["id"]}.nqc"'
    (tmp_path / "chosen.nqc").write_text(program.text)
    compiled = subprocess.run(["nqc", "-TRCX", f"-O{tmp_path / 'chosen.rcx'}", str(tmp_path / "chosen.nqc")], capture_output=True, text=True)
    assert compiled.returncode == 0, compiled.stderr
    assert f"// genome {chosen['genome']}" in program.text
    # A length the bridge's 100 ms units cannot hold is the request's fault, not the server's.
    for duration in (0.01, 3300):
        too = httpx.get(f"{live_server.url}/api/v1/runs/{fresh['id']}/export/nqc?individual={chosen['id']}&duration={duration}", headers=operator)
        assert too.status_code == 422 and "duration" in too.text, too.text
    op.close()
