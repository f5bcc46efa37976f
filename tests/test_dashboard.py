"""The operator's web page, rendered by headless Chromium against a live server on 127.0.0.1."""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess

import httpx
import pytest

from conftest import OPERATOR_TOKEN
from evohil.operator_client import OperatorClient
from robot_clients.backends import create_backend
from robot_clients.daemon import RobotDaemon, TrialProgressDisplay
from robot_clients.outbox import Outbox
from robot_clients.server_client import ServerClient

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium; .ci/run does)")


def chromium(*args: str, profile) -> subprocess.CompletedProcess:
    flags = [
        "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        f"--user-data-dir={profile}", "--virtual-time-budget=8000",
    ]
    return subprocess.run([CHROMIUM, *flags, *args], capture_output=True, text=True, timeout=120)


def run_robot_until_idle(url: str, token: str, backend: str, outbox_dir) -> None:
    """A simulated robot (backend sim-maze, sim-function, ...) that takes trials until the server has none."""
    daemon = RobotDaemon(
        ServerClient(url, token, timeout=5), create_backend(backend, {}), Outbox(outbox_dir),
        idle_poll_seconds=0.01, display=TrialProgressDisplay(use_bar=False), sleep=lambda seconds: daemon.stop_requested.is_set(),
    )
    daemon.run(exit_when_idle=True)


def series_points(dom: str, series: str) -> list[str]:
    points = re.search(rf'class="series-{series}"[^>]*points="([^"]*)"', dom) or re.search(rf'points="([^"]*)"[^>]*class="series-{series}"', dom)
    assert points, f"no {series} curve"
    return points.group(1).split()


def four_digits(x: float) -> str:
    """How the page shows a fitness between 1e-3 and 1e6 that is not an integer."""
    return f"{float(f'{x:.4g}'):g}"


@pytest.fixture
def finished_run(live_server, tmp_path):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    run = op.create_run({"name": "page", "ga": {"population_size": 4, "generations": 5}, "seed": 2, "noise": "off"})
    run_robot_until_idle(live_server.url, token, "sim-maze", tmp_path / "outbox")
    return op.run(run["id"]), op.generations(run["id"])


def test_the_page_shows_the_run_its_fitness_curve_and_best_table(live_server, finished_run, tmp_path):
    run, generations = finished_run
    page = f"{live_server.url}/#token={OPERATOR_TOKEN}&run={run['id']}"
    dom = chromium("--dump-dom", page, profile=tmp_path / "profile").stdout
    assert 'id="run-state">completed<' in dom
    # Robot time as measured (the leases' grant to end), not the nominal 50 s a trial.
    assert f"measured ({run['real_trials']} real trials, " in dom and "nominal 50 s" in dom and run["robot_seconds"] > 0
    for series in ("max", "mean", "min"):
        assert len(series_points(dom, series)) == len(generations)
    assert 'data-scale="linear"' in dom and "max real fitness (best)" in dom and "min real fitness (best)" not in dom
    assert re.search(r'<text[^>]*id="fitness-axis"[^>]*>fitness \(counts\)</text>', dom), "the axis names the kind's unit"
    # The runs table: one run, so its unit heads the column and the value stands alone.
    assert '<th id="runs-best">reported best (counts)</th>' in dom
    row = re.search(rf'<tr class="run selected" data-run="{run["id"]}">(.*?)</tr>', dom).group(1)
    assert f"<td>{four_digits(run['best']['fitness'])}</td>" in row
    assert "rcx-wallfollower, bitstring-ga, maximize, seed 2" in dom and f"generation {run['generation'] + 1} of 5" in dom and run["generation_label"] == "generation 5 of 5"
    # The seed's Table 1 of the best, in the kind's display columns: S1..S9, one row each.
    table = re.search(r'<table id="best-table">(.*?)</table>', dom).group(1)
    assert re.findall(r"<th>(.*?)</th>", table) == ["state", "sensor state", "left", "left ms", "right", "right ms"]
    assert table.count("<tr>") == 10 and "<tr><td>S9</td><td>left &amp; right antenna outward</td>" in table
    assert f"<code id=\"best-genome\">{run['best']['genome']}</code>" in dom
    assert f"best single trial {run['best']['fitness']:.0f}" in dom and "by its luckiest single trial (noise off)" in dom
    assert "on robots now: none" in dom
    assert '<p id="best-measured-by" class="muted">measured by: sim-1 (simulated, sim-maze)</p>' in dom
    assert "measured by any robot of the kind; between trials: a 5 s random walk" in dom  # the kind's default start pose
    # A finished run accepts no control: every button is disabled.
    for action in ("pause", "resume", "cancel"):
        assert re.search(rf'<button id="control-{action}"[^>]*disabled', dom), action

    shot = tmp_path / "page.png"
    chromium(f"--screenshot={shot}", "--window-size=1400,900", page, profile=tmp_path / "profile")
    assert shot.stat().st_size > 10_000


def test_the_page_shows_the_budget_the_racing_finale_and_the_estimate_beside_the_luckiest_trial(live_server, tmp_path):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    config = {"name": "noisy", "ga": {"population_size": 4, "generations": 100}, "seed": 3, "max_real_trials": 24, "noise": {"race_fraction": 0.34, "race_candidates": 4}}
    run = op.create_run(config)
    run_robot_until_idle(live_server.url, token, "sim-maze", tmp_path / "outbox")
    run = op.run(run["id"])
    assert run["best_basis"] == "race" and run["state"] == "completed"
    dom = chromium("--dump-dom", f"{live_server.url}/#token={OPERATOR_TOKEN}&run={run['id']}", profile=tmp_path / "profile").stdout
    best = run["best"]
    assert "by the racing finale's survivor" in dom
    assert f"over {best['trials']} real trials" in dom and f"best single trial {best['fitness']:.0f}" in dom
    assert best["interval_95"] is not None and ", 95 %: " in dom  # not a bare "± stderr" beside the estimate, which reads as 95 % and is 68 %
    assert re.search(r'<p id="budget">real-trial budget: 24 of 24; racing finale decided, round 2 of 2, 1 genome\(s\) left <progress max="24" value="24"', dom), dom[:3000]
    if run["best_single_trial"]["genome"] != best["genome"]:
        assert f"The luckiest single trial, {run['best_single_trial']['fitness']:.0f}, was another genome" in dom


def test_the_page_without_a_token_shows_no_data_and_the_api_refuses_it(live_server, finished_run, tmp_path):
    dom = chromium("--dump-dom", f"{live_server.url}/", profile=tmp_path / "profile").stdout
    assert "enter the operator token" in dom and 'id="run-state"' not in dom
    wrong = chromium("--dump-dom", f"{live_server.url}/#token=evo_wrong", profile=tmp_path / "profile").stdout
    assert "HTTP 401" in wrong


def test_the_page_shows_each_robot_s_trial_in_flight_with_its_progress(live_server, tmp_path):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("lab-pc-3", "rcx-wallfollower", "simulated")["token"]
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


def test_the_page_shows_the_fleet_and_a_robot_waiting_to_be_placed(live_server, tmp_path):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("rcx-1", "rcx-wallfollower")["token"]
    op.register_robot("sim-1", "rcx-wallfollower", "simulated")
    op.register_robot("old-rcx", "rcx-wallfollower")
    op.revoke_robot("old-rcx")
    run = op.create_run({"name": "placed by hand", "robots": {"robot_class": "hardware", "names": ["rcx-1"]}, "start_pose": {"policy": "operator"}})
    robot = httpx.Client(base_url=live_server.url, headers={"Authorization": f"Bearer {token}"})
    lease = robot.post("/api/v1/leases", json={"backend": "rcx", "simulated": False, "host": "lab-pc-9", "session": "page-test-session"}).json()
    assert robot.post(f"/api/v1/leases/{lease['lease_id']}/heartbeat", json={"progress": {"awaiting_placement": True}}).status_code == 200
    robot.close()
    dom = chromium("--dump-dom", f"{live_server.url}/#token={OPERATOR_TOKEN}&run={run['id']}", profile=tmp_path / "profile").stdout
    fleet = {name: cells for name, cells in re.findall(r'<tr data-robot="([^"]+)"[^>]*>(.*?)</tr>', dom)}
    assert set(fleet) == {"rcx-1", "sim-1", "old-rcx"}
    cells = re.findall(r"<td[^>]*>(.*?)</td>", fleet["rcx-1"])
    assert cells[1:3] + cells[4:] == ["hardware", "rcx-wallfollower", "lab-pc-9", "0 / 0 / 0"] and re.fullmatch(r"\d+ s ago", cells[3])
    assert '<td class="class-simulated">simulated</td>' in fleet["sim-1"] and "<td>never</td>" in fleet["sim-1"]
    assert "<td>revoked</td>" in fleet["old-rcx"] and '<tr data-robot="old-rcx" class="robot revoked">' in dom
    assert "measured by hardware robots, only rcx-1; between trials: the operator places the robot" in dom
    row = re.search(rf'<tr data-lease="{lease["lease_id"]}">(.*?)</tr>', dom).group(1)
    assert 'waiting to be placed <button class="placed" data-robot="rcx-1">robot placed</button>' in row
    op.close()


@pytest.fixture
def finished_cmaes_run(live_server, tmp_path):
    """CMA-ES minimising the 3-D sphere through the server, measured by a sim-function robot."""
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("fn-1", "function-nd", "simulated")["token"]
    run = op.create_run({
        "name": "sphere", "optimizer": "cmaes", "robot_kind": "function-nd",
        "kind_options": {"function": "sphere", "dimension": 3}, "cmaes": {"popsize": 5, "max_generations": 12}, "seed": 2,
    })
    run_robot_until_idle(live_server.url, token, "sim-function", tmp_path / "outbox")
    yield op.run(run["id"]), op.generations(run["id"])
    op.close()


def test_the_page_shows_a_minimised_cmaes_run_on_a_log_axis_with_the_kind_s_columns(live_server, finished_cmaes_run, tmp_path):
    run, generations = finished_cmaes_run
    assert run["state"] == "completed" and run["direction"] == "minimize" and len(generations) == 12
    page = f"{live_server.url}/#token={OPERATOR_TOKEN}&run={run['id']}"
    dom = chromium("--dump-dom", page, profile=tmp_path / "profile").stdout
    shown = dom.split("<script>")[0]  # what is rendered, not the page's code
    assert 'id="run-state">completed<' in shown and "NaN" not in shown and "undefined" not in shown
    assert "function-nd (function sphere, dimension 3), cmaes, minimize, seed 2" in dom
    assert f"{run['generation_label']}; {run['end_reason']}" in dom and run["generation_label"] == "generation 12 of 12"
    for series in ("max", "mean", "min"):
        assert len(series_points(dom, series)) == len(generations)
    assert "min real fitness (best)" in dom and "max real fitness (best)" not in dom
    # CMA-ES closes in on the optimum: the measured values span more than two decades, so the axis is log10.
    values = [g[k] for g in generations for k in ("max", "mean", "min")]
    assert min(values) > 0 and math.log10(max(values) / min(values)) > 2
    assert 'data-scale="log"' in dom and "fitness, log scale" in dom
    ticks = re.findall(r'<text[^>]*class="tick"[^>]*>([^<]*)</text>', dom)
    decades = range(math.floor(math.log10(min(values))), math.ceil(math.log10(max(values))) + 1)
    assert ticks == [f"{10.0 ** e:g}" if -2 <= e <= 3 else f"1e{e}" for e in decades], ticks  # one line a decade: 0.1, 1, 10, 100
    # The best row's point, best by the run's direction, in function-nd's display columns.
    best = run["best"]
    assert best["fitness"] == min(g["min"] for g in generations)
    assert f"best single trial {four_digits(best['fitness'])}" in dom
    table = re.search(r'<table id="best-table">(.*?)</table>', dom).group(1)
    assert re.findall(r"<th>(.*?)</th>", table) == ["k", "genome g_k", "x_k"]
    rows = re.findall(r"<tr><td>(\d+)</td><td>([^<]+)</td><td>([^<]+)</td></tr>", table)
    assert [int(k) for k, _, _ in rows] == [0, 1, 2]
    for (_, g, _), g_k in zip(rows, best["genome"]):
        assert float(g) == pytest.approx(g_k, rel=1e-3)
    # The genome as a compact JSON list, rounded for reading; its full value on hover.
    code = re.search(r'<code id="best-genome" title="([^"]+)">([^<]+)</code>', dom)
    assert json.loads(code.group(1)) == best["genome"]
    listed = json.loads(code.group(2))
    assert isinstance(listed, list) and listed == pytest.approx(best["genome"], rel=1e-3) and len(code.group(2)) < 40
    # The runs table: gen as generation/limit counted from 1, best fitness not rounded to an integer.
    row = re.search(rf'<tr class="run selected" data-run="{run["id"]}">(.*?)</tr>', dom).group(1)
    assert '<td title="generation 12 of 12">12/12</td>' in row and f"<td>{four_digits(best['fitness'])}</td>" in row
    assert '<th id="runs-best">reported best</th>' in dom  # function-nd's fitness is a pure number: no unit anywhere

    shot = tmp_path / "page.png"
    chromium(f"--screenshot={shot}", "--window-size=1400,900", page, profile=tmp_path / "profile")
    assert shot.stat().st_size > 10_000


def test_the_runs_table_puts_each_run_s_unit_beside_its_value_when_the_kinds_differ(live_server, tmp_path):
    """Issue 28: counts and a pure number in one column; the header names a unit only when every run listed shares it."""
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    maze = op.create_run({"name": "maze", "ga": {"population_size": 2, "generations": 1}, "seed": 1, "noise": "off"})
    sphere = op.create_run({
        "name": "sphere", "optimizer": "cmaes", "robot_kind": "function-nd", "kind_options": {"function": "sphere", "dimension": 2},
        "cmaes": {"popsize": 4, "max_generations": 3}, "seed": 1,
    })
    for name, kind, values in (("rcx-1", "rcx-wallfollower", (412.5, 37.0)), ("fn-1", "function-nd", (1.5, 2.25, 3.0, 4.0))):
        token = op.register_robot(name, kind, "simulated")["token"]
        with httpx.Client(base_url=live_server.url, headers={"Authorization": f"Bearer {token}"}) as robot:
            for value in values:
                lease = robot.post("/api/v1/leases")
                assert lease.status_code == 200, lease.text
                assert robot.post(f"/api/v1/leases/{lease.json()['lease_id']}/result", json={"fitness": value}).status_code == 200
    assert (op.run(maze["id"])["best"]["fitness"], op.run(sphere["id"])["best"]["fitness"]) == (412.5, 1.5)
    dom = chromium("--dump-dom", f"{live_server.url}/#token={OPERATOR_TOKEN}&run={maze['id']}", profile=tmp_path / "profile").stdout
    assert '<th id="runs-best">reported best</th>' in dom
    cells = {run["id"]: re.findall(r"<td[^>]*>(.*?)</td>", re.search(rf'<tr class="run[^"]*" data-run="{run["id"]}">(.*?)</tr>', dom).group(1)) for run in (maze, sphere)}
    assert cells[maze["id"]][4] == "412.5 counts" and cells[sphere["id"]][4] == "1.5"
    op.close()


def test_an_archived_run_and_robot_are_off_the_tables_but_a_link_still_opens_them(live_server, tmp_path):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    kept, archived = (op.create_run({"name": name, "ga": {"population_size": 2, "generations": 1}, "noise": "off"}) for name in ("kept", "archived"))
    op.register_robot("rcx-old", "rcx-wallfollower", "simulated")
    op.change_state(archived["id"], "cancel")
    op.archive_run(archived["id"])
    op.archive_robot("rcx-old")
    dom = chromium("--dump-dom", f"{live_server.url}/#token={OPERATOR_TOKEN}&run={archived['id']}", profile=tmp_path / "run").stdout
    assert f'data-run="{kept["id"]}"' in dom and f'data-run="{archived["id"]}"' not in dom  # off the runs table
    assert re.search(r'id="run-state"[^>]*>cancelled<', dom), "the archived run opens by its link"
    dom = chromium("--dump-dom", f"{live_server.url}/#token={OPERATOR_TOKEN}&robot=rcx-old", profile=tmp_path / "robot").stdout
    assert 'data-robot="rcx-old"' not in dom and 'id="robot-info"' in dom and "no robot named" not in dom
    op.close()


def test_the_api_docs_render_without_internet_access(live_server, tmp_path):
    """Swagger UI and ReDoc come from the package: with every host but 127.0.0.1 unresolvable, both still render the API."""
    for path, script in (("/docs", "swagger-ui-bundle.js"), ("/redoc", "redoc.standalone.js")):
        html = httpx.get(f"{live_server.url}{path}").text
        assert "cdn." not in html and "fonts.googleapis" not in html and f"/static/docs/{script}" in html
        assert httpx.get(f"{live_server.url}/static/docs/{script}").status_code == 200
    offline = ("--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1", "--dump-dom")
    swagger = chromium(*offline, f"{live_server.url}/docs", profile=tmp_path / "profile").stdout
    # Rendered from /openapi.json (OpenAPI 3.1): the operations, not "Unable to render this definition".
    assert "Unable to render" not in swagger and "/api/v1/runs" in swagger and "/api/v1/leases/{lease_id}/result" in swagger
    redoc = chromium(*offline, f"{live_server.url}/redoc", profile=tmp_path / "profile2").stdout
    assert "evohil" in redoc and "/api/v1/runs" in redoc
