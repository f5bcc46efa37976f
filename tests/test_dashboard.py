"""The operator's web page, rendered by headless Chromium against a live server on 127.0.0.1."""

from __future__ import annotations

import re
import shutil
import subprocess

import httpx
import pytest

from conftest import OPERATOR_TOKEN
from evohil.operator_client import OperatorClient
from test_robot_daemon import make_daemon

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium; .ci/run does)")


def chromium(*args: str, profile) -> subprocess.CompletedProcess:
    flags = [
        "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        f"--user-data-dir={profile}", "--virtual-time-budget=8000",
    ]
    return subprocess.run([CHROMIUM, *flags, *args], capture_output=True, text=True, timeout=120)


@pytest.fixture
def finished_run(live_server, tmp_path):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("sim-1", "rcx-wallfollower")["token"]
    run = op.create_run({"name": "page", "ga": {"population_size": 4, "generations": 5}, "seed": 2})
    make_daemon(live_server.url, token, tmp_path / "outbox").run(exit_when_idle=True)
    return op.run(run["id"]), op.generations(run["id"])


def test_the_page_shows_the_run_its_fitness_curve_and_best_table(live_server, finished_run, tmp_path):
    run, generations = finished_run
    page = f"{live_server.url}/#token={OPERATOR_TOKEN}&run={run['id']}"
    dom = chromium("--dump-dom", page, profile=tmp_path / "profile").stdout
    assert 'id="run-state">completed<' in dom
    assert f"real trials {run['real_trials']}" in dom
    for series in ("max", "mean", "min"):
        points = re.search(rf'class="series-{series}"[^>]*points="([^"]+)"', dom) or re.search(rf'points="([^"]+)"[^>]*class="series-{series}"', dom)
        assert points, f"no {series} curve"
        assert len(points.group(1).split()) == len(generations)
    assert dom.count("<tr>") >= 10 and "S9: left &amp; right antenna outward" in dom  # the seed's Table 1 of the best
    assert f"fitness {run['best']['fitness']:.0f}" in dom
    assert "on robots now: none" in dom
    # A finished run accepts no control: every button is disabled.
    for action in ("pause", "resume", "cancel"):
        assert re.search(rf'<button id="control-{action}"[^>]*disabled', dom), action

    shot = tmp_path / "page.png"
    chromium(f"--screenshot={shot}", "--window-size=1400,900", page, profile=tmp_path / "profile")
    assert shot.stat().st_size > 10_000


def test_the_page_without_a_token_shows_no_data_and_the_api_refuses_it(live_server, finished_run, tmp_path):
    dom = chromium("--dump-dom", f"{live_server.url}/", profile=tmp_path / "profile").stdout
    assert "enter the operator token" in dom and 'id="run-state"' not in dom
    wrong = chromium("--dump-dom", f"{live_server.url}/#token=evo_wrong", profile=tmp_path / "profile").stdout
    assert "HTTP 401" in wrong


def test_the_page_shows_each_robot_s_trial_in_flight_with_its_progress(live_server, tmp_path):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("lab-pc-3", "rcx-wallfollower")["token"]
    run = op.create_run({"name": "live", "ga": {"population_size": 4, "generations": 2}, "seed": 5})
    robot = httpx.Client(base_url=live_server.url, headers={"Authorization": f"Bearer {token}"})
    lease = robot.post("/api/v1/leases").json()
    beat = robot.post(f"/api/v1/leases/{lease['lease_id']}/heartbeat", json={"progress": {"elapsed_s": 20.0, "rotation_count": 117}})
    assert beat.status_code == 200, beat.text
    robot.close()
    dom = chromium("--dump-dom", f"{live_server.url}/#token={OPERATOR_TOKEN}&run={run['id']}", profile=tmp_path / "profile").stdout
    row = re.search(rf'<tr data-lease="{lease["lease_id"]}">(.*?)</tr>', dom)
    assert row, "no row for the trial on the robot"
    cells = row.group(1)
    assert "lab-pc-3" in cells and f">{lease['trial_id']}<" in cells
    assert re.search(r'<progress max="50"[^>]*>', cells) and "20/50 s" in cells and "rotation count 117" in cells
    # A running run can be paused or cancelled, not resumed.
    assert not re.search(r'<button id="control-pause"[^>]*disabled', dom)
    assert re.search(r'<button id="control-resume"[^>]*disabled', dom)
    op.close()
