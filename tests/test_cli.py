"""The evohil command line against a live server on 127.0.0.1."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import httpx

from conftest import OPERATOR_TOKEN
from evohil.operator_client import OperatorClient
from test_robot_daemon import make_daemon


def evohil(*args: str, env_extra: dict | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "EVOHIL_OPERATOR_TOKEN": OPERATOR_TOKEN, **(env_extra or {})}
    return subprocess.run([sys.executable, "-m", "evohil", *args], capture_output=True, text=True, env=env, timeout=120)


def test_run_create_and_show_through_the_cli(live_server, tmp_path):
    config = tmp_path / "run.json"
    config.write_text(json.dumps({"name": "cli", "ga": {"population_size": 4, "generations": 2}, "surrogate": {"enabled": True, "warmup_samples": 4}}))
    created = evohil("run", "create", str(config), "--server", live_server.url)
    assert created.returncode == 0, created.stderr
    assert "run 1 created" in created.stdout

    registered = evohil("robot", "register", "cli-robot", "--class", "simulated", "--server", live_server.url)
    token = registered.stdout.strip().split()[-1]
    assert token.startswith("evr_")

    # A trial on the robot shows in `run show` with what its heartbeat said.
    with httpx.Client(base_url=live_server.url, headers={"Authorization": f"Bearer {token}"}) as robot:
        lease = robot.post("/api/v1/leases").json()
        robot.post(f"/api/v1/leases/{lease['lease_id']}/heartbeat", json={"progress": {"elapsed_s": 30, "rotation_count": 222}})
        live = evohil("run", "show", "1", "--server", live_server.url)
        assert live.returncode == 0, live.stderr
        assert f"cli-robot: trial {lease['trial_id']}" in live.stdout and "30/50 s {'rotation_count': 222}" in live.stdout
        as_json = json.loads(evohil("run", "show", "1", "--json", "--server", live_server.url).stdout)
        assert [t["lease_id"] for t in as_json["in_flight"]] == [lease["lease_id"]]
        robot.post(f"/api/v1/leases/{lease['lease_id']}/failure", json={"reason": "handed back by the test"})
    make_daemon(live_server.url, token, tmp_path / "outbox").run(exit_when_idle=True)

    shown = evohil("run", "show", "1", "--server", live_server.url)
    assert shown.returncode == 0, shown.stderr
    assert "completed" in shown.stdout and "real trials" in shown.stdout and "on robots now: none" in shown.stdout
    assert "surrogate: on" in shown.stdout and "Kendall tau" in shown.stdout
    assert "S9: left & right antenna outward" in shown.stdout  # the best genome as the seed's Table 1


def test_a_surrogate_run_completes_end_to_end_through_the_daemon(live_server, tmp_path):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    run = op.create_run({"ga": {"population_size": 6, "generations": 4}, "seed": 3, "noise": "off",
                         "surrogate": {"enabled": True, "real_per_generation": 2, "full_real_every": 3, "warmup_samples": 6}})
    stats = make_daemon(live_server.url, token, tmp_path / "outbox").run(exit_when_idle=True)
    shown = op.run(run["id"])
    assert shown["state"] == "completed"
    assert shown["real_trials"] == stats.results_delivered < shown["individuals_bred"]
    assert shown["surrogate"]["predicted_individuals"] > 0
    assert shown["best"]["fitness"] == max(g["max"] for g in op.generations(run["id"]) if g["max"] is not None)


def test_cli_errors_are_clear(live_server, tmp_path):
    missing = evohil("run", "create", str(tmp_path / "nope.json"), "--server", live_server.url)
    assert missing.returncode != 0 and "cannot read run config" in missing.stderr
    bad = tmp_path / "bad.json"
    bad.write_text('{"ga": {"population_size": 1}}')
    refused = evohil("run", "create", str(bad), "--server", live_server.url)
    assert refused.returncode == 1 and "HTTP 422: ga.population_size: Input should be greater than or equal to 2\n" in refused.stderr
    # Several errors: one 'field: message' line each, not a Python repr of the server's list.
    bad.write_text('{"ga": {"population_size": 1, "generations": 0}}')
    refused = evohil("run", "create", str(bad), "--server", live_server.url)
    assert "HTTP 422: \n  ga.population_size: Input should be greater than or equal to 2\n  ga.generations: Input should be greater than or equal to 1\n" in refused.stderr
    assert "{'type'" not in refused.stderr and "Traceback" not in refused.stderr
    wrong = evohil("run", "list", "--server", live_server.url, "--token", "evo_wrong")
    assert wrong.returncode == 1 and "HTTP 401" in wrong.stderr


def test_a_server_that_cannot_be_reached_is_one_line_naming_the_url_and_the_fix(tmp_path):
    from evohil.demo import free_port

    url = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    refused = evohil("run", "list", "--server", url)
    assert refused.returncode == 1 and refused.stdout == ""
    assert refused.stderr.strip().splitlines() == [refused.stderr.strip()]  # one line
    assert f"cannot reach the server at {url}" in refused.stderr and "is `evohil server` running there?" in refused.stderr
    no_scheme = evohil("robot", "register", "r1", "--server", "127.0.0.1:8000")
    assert no_scheme.returncode == 1 and "did you mean http://127.0.0.1:8000?" in no_scheme.stderr
    for result in (refused, no_scheme):
        assert "Traceback" not in result.stderr


def test_a_closed_pipe_ends_the_cli_quietly(live_server):
    """`evohil run show 1 | head`: the reader left before the output was written."""
    OperatorClient(live_server.url, OPERATOR_TOKEN).create_run({"ga": {"population_size": 4, "generations": 2}, "noise": "off"})
    env = {**os.environ, "EVOHIL_OPERATOR_TOKEN": OPERATOR_TOKEN}
    process = subprocess.Popen(
        [sys.executable, "-m", "evohil", "run", "show", "1", "--server", live_server.url], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env
    )
    process.stdout.close()  # before the child has started: its first write meets a closed pipe
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 0 and b"Traceback" not in stderr and b"BrokenPipeError" not in stderr, stderr


def test_the_daemon_stops_at_once_on_a_url_without_a_scheme_and_names_the_url_when_the_server_is_down(tmp_path):
    from evohil.demo import free_port

    bad = evohil("robot", "run", "--server", "localhost:8000", "--token", "evr_x", "--backend", "sim-maze", "--outbox", str(tmp_path / "o1"))
    assert bad.returncode != 0 and "did you mean http://localhost:8000?" in bad.stderr and "Traceback" not in bad.stderr
    url = f"http://127.0.0.1:{free_port()}"
    down = evohil(
        "robot", "run", "--server", url, "--token", "evr_x", "--backend", "sim-maze", "--outbox", str(tmp_path / "o2"), "--max-trials", "0",
    )
    # --max-trials 0 ends the loop before the first lease: what is printed is the outbox flush and the stop line.
    assert down.returncode == 0 and "stopped: 0 trial(s) run" in down.stderr and "DaemonStats(" not in down.stderr


def test_a_daemon_that_cannot_reach_its_server_says_which_url_it_tried():
    import pytest

    from evohil.demo import free_port
    from robot_clients.server_client import ServerClient, ServerUnavailable

    url = f"http://127.0.0.1:{free_port()}"
    client = ServerClient(url, "evr_x", timeout=2)
    with pytest.raises(ServerUnavailable, match=f"cannot reach the server at {url}: .*is `evohil server` running there"):
        client.lease()
    client.close()


def test_backend_option_mistakes_name_the_option_and_what_was_meant(tmp_path):
    for option, words in (
        ("realtime=50", "has no option realtime (did you mean realtime_factor?); its options (with defaults): realtime_factor=0.0"),
        ("realtime_factor=fast", "option realtime_factor must be float, not 'fast'"),
        ("realtime_factor=-1", "backend sim-maze: realtime_factor must be >= 0"),
    ):
        done = evohil("robot", "run", "--token", "evr_x", "--backend", "sim-maze", "-o", option, "--outbox", str(tmp_path / "o"))
        assert done.returncode != 0 and words in done.stderr and "Traceback" not in done.stderr, (option, done.stderr)


def test_a_robot_registered_with_a_token_file_runs_from_it_and_registering_again_does_nothing(live_server, tmp_path):
    token_file = tmp_path / "tokens" / "sim-9"
    first = evohil("robot", "register", "sim-9", "--class", "simulated", "--token-file", str(token_file), "--server", live_server.url)
    assert first.returncode == 0, first.stderr
    token = token_file.read_text().strip()
    assert token.startswith("evr_") and token not in first.stdout and oct(token_file.stat().st_mode & 0o777) == "0o600"
    again = evohil("robot", "register", "sim-9", "--token-file", str(token_file), "--server", live_server.url)
    assert again.returncode == 0 and "not registered again" in again.stdout and token_file.read_text().strip() == token
    OperatorClient(live_server.url, OPERATOR_TOKEN).create_run({"ga": {"population_size": 2, "generations": 1}, "noise": "off"})
    ran = evohil("robot", "run", "--server", live_server.url, "--token-file", str(token_file), "--exit-when-idle", "--no-progress",
                 "--outbox", str(tmp_path / "outbox"), "-o", "realtime_factor=1000", "--poll-seconds", "0.05")
    assert ran.returncode == 0, ran.stderr
    robots = httpx.get(f"{live_server.url}/api/v1/robots", headers={"Authorization": f"Bearer {OPERATOR_TOKEN}"}).json()
    assert [r["name"] for r in robots] == ["sim-9"]
    assert OperatorClient(live_server.url, OPERATOR_TOKEN).list_runs()[-1]["real_trials"] == 2


def test_robot_list_revoke_and_rotate_token_through_the_cli(live_server):
    server = ("--server", live_server.url)
    token = evohil("robot", "register", "rcx-1", *server).stdout.strip().split()[-1]
    evohil("robot", "register", "sim-1", "--class", "simulated", *server)
    with httpx.Client(base_url=live_server.url, headers={"Authorization": f"Bearer {token}"}) as robot:
        assert robot.post("/api/v1/leases", json={"backend": "rcx", "session": "cli-test-session", "host": "lab-pc-7"}).status_code == 204
    listed = evohil("robot", "list", *server)
    assert listed.returncode == 0, listed.stderr
    rows = {line.split()[0]: line for line in listed.stdout.splitlines()[1:]}
    assert rows["rcx-1"].split()[1:3] == ["hardware", "rcx-wallfollower"] and rows["rcx-1"].endswith("driven from lab-pc-7")
    assert rows["sim-1"].split()[1] == "simulated" and "never" in rows["sim-1"]
    rotated = evohil("robot", "rotate-token", "rcx-1", *server)
    assert rotated.returncode == 0 and "the old one no longer works" in rotated.stdout
    new_token = rotated.stdout.strip().split()[-1]
    assert new_token.startswith("evr_") and new_token != token
    assert evohil("robot", "revoke", "rcx-1", *server).stdout.strip() == "robot rcx-1 revoked: its token no longer works"
    assert evohil("robot", "list", *server).stdout.splitlines()[1].endswith("revoked")
    again = evohil("robot", "rotate-token", "rcx-1", *server)
    assert again.returncode != 0 and "revoked" in again.stderr and "Traceback" not in again.stderr
    # A refused daemon's robot says so, with the reason, instead of "never" alone.
    sim_token = httpx.post(f"{live_server.url}/api/v1/robots", json={"name": "sim-2", "kind": "rcx-wallfollower"}, headers={"Authorization": f"Bearer {OPERATOR_TOKEN}"}).json()["token"]
    with httpx.Client(base_url=live_server.url, headers={"Authorization": f"Bearer {sim_token}"}) as robot:
        assert robot.post("/api/v1/leases", json={"backend": "sim-maze", "simulated": True}).status_code == 403
    rows = {line.split()[0]: line for line in evohil("robot", "list", *server).stdout.splitlines()[1:]}
    assert "refused " in rows["sim-2"] and "sim-maze is a simulator" in rows["sim-2"]
    archived = evohil("robot", "archive", "sim-1", *server)
    assert archived.returncode == 0 and archived.stdout.startswith("robot sim-1 archived")
    assert "sim-1" not in evohil("robot", "list", *server).stdout
    assert "archived" in [line for line in evohil("robot", "list", "--archived", "only", *server).stdout.splitlines() if line.startswith("sim-1")][0]


def test_run_archive_and_list_archived_through_the_cli(live_server):
    server = ("--server", live_server.url)
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    run = op.create_run({"ga": {"population_size": 3, "generations": 1}})
    running = evohil("run", "archive", str(run["id"]), *server)
    assert running.returncode != 0 and "only an ended run is archived" in running.stderr and "Traceback" not in running.stderr
    op.change_state(run["id"], "cancel")
    assert evohil("run", "archive", str(run["id"]), *server).stdout.startswith(f"run {run['id']} archived")
    assert len(evohil("run", "list", *server).stdout.splitlines()) < len(evohil("run", "list", "--archived", "include", *server).stdout.splitlines())
    assert evohil("run", "unarchive", str(run["id"]), *server).stdout.strip() == f"run {run['id']} is listed again"


def test_a_runs_trials_export_with_their_provenance_as_csv_and_json(live_server, tmp_path):
    import csv

    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    run = op.create_run({"ga": {"population_size": 3, "generations": 1}, "noise": "off"})
    make_daemon(live_server.url, token, tmp_path / "outbox").run(exit_when_idle=True)
    out = tmp_path / "export" / "trials.csv"
    written = evohil("export", "trials", str(run["id"]), "-o", str(out), "--server", live_server.url)
    assert written.returncode == 0, written.stderr
    assert written.stdout.strip() == f"wrote {out}: 3 attempts of run {run['id']}"
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 3 and {r["outcome"] for r in rows} == {"completed"}
    assert {(r["robot"], r["robot_class"], r["backend"]) for r in rows} == {("sim-1", "simulated", "sim-maze")}
    assert all(r["daemon_host"] and r["granted_at"] and r["fitness (counts)"] for r in rows)  # the header names the kind's unit
    as_json = json.loads(evohil("export", "trials", str(run["id"]), "--format", "json", "--raw", "--server", live_server.url).stdout)
    assert [r["lease_id"] for r in as_json] == [int(r["lease_id"]) for r in rows]
    assert all(r["raw"]["backend"] == "sim-maze" and "wedged" in r["raw"] for r in as_json)
    # The other tables, the same way: the event log names each result's lease.
    events = tmp_path / "events.json"
    written = evohil("export", "events", str(run["id"]), "--format", "json", "-o", str(events), "--server", live_server.url)
    logged = json.loads(events.read_text())
    assert written.stdout.strip() == f"wrote {events}: {len(logged)} events of run {run['id']}"
    assert {e["lease_id"] for e in logged if e["event"] == "result"} == {r["lease_id"] for r in as_json}
    generations = evohil("export", "generations", str(run["id"]), "--server", live_server.url).stdout
    assert list(csv.DictReader(generations.splitlines()))[0]["real_trials"] == "3"
    refused = evohil("export", "events", str(run["id"]), "--raw", "--server", live_server.url)
    assert refused.returncode == 2 and "unrecognized arguments: --raw" in refused.stderr


def test_a_typo_in_a_run_config_is_named_with_the_field_meant(live_server, tmp_path):
    config = tmp_path / "run.json"
    config.write_text(json.dumps({"sed": 3, "ga": {"population_sise": 10}}))
    refused = evohil("run", "create", str(config), "--server", live_server.url)
    assert refused.returncode != 0 and "Traceback" not in refused.stderr
    assert "sed: unknown field; did you mean 'seed'?" in refused.stderr
    assert "ga.population_sise: unknown field; did you mean 'population_size'?" in refused.stderr


def test_the_demo_keeps_its_database_and_logs_when_asked_and_says_how_to_serve_them(tmp_path):
    import re
    import sqlite3

    kept = subprocess.run(
        [sys.executable, "-m", "evohil", "demo", "--generations", "2", "--population", "4", "--robots", "1", "--start-pose", "seeded", "--keep"],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )
    assert kept.returncode == 0, kept.stderr[-2000:]
    where = re.search(r"kept (\S+evohil\.db) \(and the logs in (\S+)\); to look at the run on the web page:\n  EVOHIL_DATABASE_URL=sqlite:///(\S+) ", kept.stdout)
    assert where, kept.stdout[-1500:]
    database, folder = Path(where.group(1)), Path(where.group(2))
    try:
        assert where.group(3) == str(database) and database.parent == folder and any(folder.glob("*.log"))
        with sqlite3.connect(database) as db:
            assert db.execute("select state from runs").fetchall() == [("completed",)]
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def test_a_finished_runs_best_is_re_measured_through_the_cli_and_the_daemon(live_server, tmp_path):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    empty = op.create_run({"ga": {"population_size": 4, "generations": 1}, "seed": 5, "noise": "off"})
    refused = evohil("run", "remeasure", str(empty["id"]), "--server", live_server.url)
    assert refused.returncode != 0 and "no measured best yet" in refused.stderr and "Traceback" not in refused.stderr
    op.change_state(empty["id"], "cancel")

    run = op.create_run({"ga": {"population_size": 4, "generations": 2}, "seed": 3, "noise": "off"})
    make_daemon(live_server.url, token, tmp_path / "outbox").run(exit_when_idle=True)
    before = op.run(run["id"])
    assert before["state"] == "completed"

    asked = evohil("run", "remeasure", str(run["id"]), "--trials", "3", "--server", live_server.url)
    assert asked.returncode == 0, asked.stderr
    assert f"3 re-measurement(s) of individual {before['best']['individual_id']} queued (about 2.5 min of robot time)" in asked.stdout
    assert "re-measurements asked: 3 queued" in asked.stdout
    stats = make_daemon(live_server.url, token, tmp_path / "outbox").run(exit_when_idle=True)
    assert stats.results_delivered == 3

    shown = evohil("run", "show", str(run["id"]), "--server", live_server.url)
    assert shown.returncode == 0, shown.stderr
    assert "completed" in shown.stdout and "re-measurements asked: 3 done" in shown.stdout
    after = op.run(run["id"])
    # Noise off reports the luckiest single trial: trials of the same genome cannot hand that to another one.
    assert after["best"]["genome"] == before["best"]["genome"] and after["best"]["trials"] == before["best"]["trials"] + 3
    assert f"over {after['best']['trials']} trial" in shown.stdout

    evohil("run", "remeasure", str(run["id"]), "--trials", "2", "--server", live_server.url)
    withdrawn = evohil("run", "remeasure", str(run["id"]), "--withdraw", "--server", live_server.url)
    assert withdrawn.returncode == 0, withdrawn.stderr
    assert "2 queued re-measurement(s) withdrawn; re-measurements asked: 3 done, 2 cancelled" in withdrawn.stdout


def test_an_idle_daemons_last_line_says_why_it_stopped(live_server, tmp_path):
    """Issue 28: --exit-when-idle ended with a line that gave no reason."""
    registered = evohil("robot", "register", "idle-robot", "--class", "simulated", "--server", live_server.url)
    token = next(line.split()[-1] for line in registered.stdout.splitlines() if "evr_" in line)
    idle = evohil("robot", "run", "--server", live_server.url, "--token", token, "--backend", "sim-maze", "--outbox", str(tmp_path / "o"),
                  "--exit-when-idle", "--no-progress", "--poll-seconds", "0.05")
    last = idle.stderr.strip().splitlines()[-1]
    assert idle.returncode == 0 and "stopped: 0 trial(s) run" in last and "nothing left for this robot" in last, idle.stderr
