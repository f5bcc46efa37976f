"""The robot daemon against the real server under uvicorn on 127.0.0.1, with the sim-maze backend."""

from __future__ import annotations

import json
import subprocess
import sys
import threading

import httpx
import pytest

from conftest import OPERATOR_TOKEN, FakeClock, LiveServer
from evohil.operator_client import OperatorClient
from robot_clients.backends import UnknownBackendError, create_backend
from robot_clients.daemon import Backoff, Heartbeater, RobotDaemon, TrialProgressDisplay
from robot_clients.outbox import Outbox
from robot_clients.server_client import ServerClient
from sim_fallback.maze import simulate_trial


def make_daemon(url: str, token: str, outbox_dir, stop_after_failed_posts: int | None = None, **backend_options) -> RobotDaemon:
    """A daemon whose waits return at once; optionally it stops after N waits (a dead server)."""
    waits = []

    daemon = None

    def no_wait(seconds: float) -> bool:
        waits.append(seconds)
        if stop_after_failed_posts is not None and len(waits) >= stop_after_failed_posts:
            daemon.stop_requested.set()
        return daemon.stop_requested.is_set()

    daemon = RobotDaemon(
        ServerClient(url, token, timeout=5),
        create_backend("sim-maze", backend_options),
        Outbox(outbox_dir),
        idle_poll_seconds=0.01,
        display=TrialProgressDisplay(use_bar=False),
        sleep=no_wait,
    )
    daemon.waits = waits
    return daemon


def operator(url: str) -> OperatorClient:
    return OperatorClient(url, OPERATOR_TOKEN)


def test_daemon_runs_a_whole_run_and_posts_true_fitness(live_server, tmp_path):
    op = operator(live_server.url)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    run = op.create_run({"ga": {"population_size": 4, "generations": 2}, "seed": 2, "noise": "off"})
    stats = make_daemon(live_server.url, token, tmp_path / "outbox").run(exit_when_idle=True)
    assert stats.trials_run == stats.results_delivered == 8
    shown = op.run(run["id"])
    assert shown["state"] == "completed"
    for individual in op.individuals(run["id"], 1):
        assert individual["fitness_source"] == "real"
    best = shown["best"]
    assert best["fitness"] == max(g["max"] for g in op.generations(run["id"]))


def test_a_result_measured_while_the_server_is_down_is_kept_and_posted_later(settings, tmp_path):
    with LiveServer(settings) as server:
        op = operator(server.url)
        token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
        op.create_run({"ga": {"population_size": 2, "generations": 1}})
        lease = ServerClient(server.url, token).lease()
    # The server is gone: the trial runs, the post fails, the result stays on disk.
    daemon = make_daemon(server.url, token, tmp_path / "outbox", stop_after_failed_posts=3, placement="seeded")
    daemon.run_leased_trial(lease)
    pending = daemon.outbox.pending()
    assert [p.lease_id for p in pending] == [lease["lease_id"]]
    expected = simulate_trial(lease["genome"], seed=lease["trial_seed"]).rotation_count
    assert pending[0].body["fitness"] == expected
    # Back up (a new process on the same database): the outbox is flushed first.
    with LiveServer(settings) as server:
        make_daemon(server.url, token, tmp_path / "outbox").flush_outbox()
        assert Outbox(tmp_path / "outbox").pending() == []
        individuals = operator(server.url).individuals(1, 0)
        assert expected in [i["fitness"] for i in individuals]


def test_a_report_the_server_refuses_is_kept_with_the_reason(settings, tmp_path):
    clock = FakeClock()
    with LiveServer(settings, clock) as server:
        op = operator(server.url)
        slow = op.register_robot("slow", "rcx-wallfollower", "simulated")["token"]
        fast = op.register_robot("fast", "rcx-wallfollower", "simulated")["token"]
        op.create_run({"ga": {"population_size": 2, "generations": 1}})
        stale = ServerClient(server.url, slow).lease()
        clock.advance(settings.lease_seconds + 1)
        assert ServerClient(server.url, fast).lease()["trial_id"] == stale["trial_id"]
        daemon = make_daemon(server.url, slow, tmp_path / "outbox")
        daemon.run_leased_trial(stale)
    assert daemon.stats.reports_rejected == 1
    (kept,) = (tmp_path / "outbox" / "rejected").glob("lease-*.json")
    record = json.loads(kept.read_text())
    assert "HTTP 409" in record["rejected_because"] and record["body"]["fitness"] is not None


def test_an_injected_robot_fault_is_reported_and_the_trial_requeued(live_server, tmp_path):
    op = operator(live_server.url)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    run = op.create_run({"ga": {"population_size": 2, "generations": 1}})
    daemon = make_daemon(live_server.url, token, tmp_path / "outbox", fail_probability=1.0)
    daemon.run(max_trials=1)
    assert daemon.stats.failures_delivered == 1
    assert op.run(run["id"])["trials"]["queued"] == 2  # the failed one is back in the queue


def test_progress_is_heartbeated_to_the_server_during_a_paced_trial(live_server, tmp_path):
    op = operator(live_server.url)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    op.create_run({"ga": {"population_size": 2, "generations": 1}, "trial_seconds": 3})
    lease = ServerClient(live_server.url, token).lease()
    lease["heartbeat_seconds"] = 0.2
    daemon = make_daemon(live_server.url, token, tmp_path / "outbox", realtime_factor=1.5)  # 3 s trial in 2 s
    daemon.run_leased_trial(lease)
    import sqlite3

    with sqlite3.connect(tmp_path / "evohil.db") as con:
        (progress, heartbeat_at) = con.execute("select progress, last_heartbeat_at from leases where id=?", (lease["lease_id"],)).fetchone()
    assert heartbeat_at is not None
    assert "rotation_count" in json.loads(progress)


def test_the_daemon_imports_no_backend_until_one_is_chosen():
    code = "import sys, robot_clients.daemon, robot_clients.backends; print([m for m in sys.modules if m.startswith(('robot_clients.backends.', 'sim_fallback'))])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"


def test_unknown_backend_is_a_clear_error():
    with pytest.raises(UnknownBackendError, match="available: asguard-can, rcx, sim-biped, sim-function, sim-maze"):
        create_backend("lego-nxt")


def test_backoff_grows_and_is_capped():
    import random

    backoff = Backoff(initial=0.5, cap=4.0, rng=random.Random(1))
    delays = [backoff.next_delay() for _ in range(12)]
    assert all(0 <= d <= 4.0 for d in delays)
    assert max(delays[6:]) > 0.5  # it grew past the first step
    backoff.reset()
    assert backoff.next_delay() <= 0.5


def test_robot_cli_refuses_a_missing_token(monkeypatch):
    monkeypatch.delenv("EVOHIL_ROBOT_TOKEN", raising=False)
    result = subprocess.run([sys.executable, "-m", "evohil", "robot", "run", "--backend", "sim-maze"], capture_output=True, text=True)
    assert result.returncode != 0 and "no robot token" in result.stderr


def test_healthz_over_real_http(live_server):
    assert httpx.get(f"{live_server.url}/healthz").json()["status"] == "ok"


def test_a_backend_that_cannot_reach_its_robot_stops_the_daemon_with_a_clear_error(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "evohil", "robot", "run", "--token", "evr_x", "--backend", "rcx", "-o", "port=/dev/nonexistent-tower",
         "--outbox", str(tmp_path / "outbox")],
        capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 2
    assert "backend rcx could not connect to its robot" in result.stderr and "nonexistent-tower" in result.stderr


def test_a_second_signal_aborts_the_running_trial_and_it_is_reported(live_server, tmp_path):
    import signal
    import time

    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    run = op.create_run({"ga": {"population_size": 2, "generations": 1}})
    daemon = subprocess.Popen(
        [sys.executable, "-m", "evohil", "robot", "run", "--server", live_server.url, "--token", token, "-o", "realtime_factor=1",
         "--outbox", str(tmp_path / "outbox"), "--no-progress"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    deadline = time.monotonic() + 30
    while op.run(run["id"])["trials"]["leased"] == 0:  # a 50 s trial at real time is now running
        assert time.monotonic() < deadline, "the daemon never leased a trial"
        time.sleep(0.1)
    daemon.send_signal(signal.SIGINT)
    time.sleep(0.3)
    daemon.send_signal(signal.SIGINT)
    out, _ = daemon.communicate(timeout=30)
    assert daemon.returncode == 0, out
    assert "aborting the current trial" in out and "failure reported: aborted" in out
    assert op.run(run["id"])["trials"]["queued"] == 2  # the aborted trial is back in the queue


def test_an_abort_asked_for_between_lease_and_trial_start_is_not_lost(live_server, tmp_path):
    # The second signal can land while the lease request is still on its way
    # (found by a flake audit): the trial must start aborted, not run 50 s.
    op = operator(live_server.url)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    run = op.create_run({"ga": {"population_size": 2, "generations": 1}})
    daemon = make_daemon(live_server.url, token, tmp_path / "outbox", realtime_factor=1)  # 50 s at real time
    lease = ServerClient(live_server.url, token).lease()
    daemon.abort_current_trial()
    daemon.run_leased_trial(lease)
    assert (daemon.stats.failures_delivered, daemon.stats.results_delivered) == (1, 0)
    assert op.run(run["id"])["trials"]["queued"] == 2, "the aborted trial is back in the queue"


def test_the_first_heartbeat_goes_out_soon_after_the_trial_starts_not_an_interval_later():
    class RecordingClient:
        def __init__(self) -> None:
            self.beats: list[tuple[int, dict]] = []
            self.first = threading.Event()

        def heartbeat(self, lease_id: int, progress: dict) -> dict:
            self.beats.append((lease_id, dict(progress)))
            self.first.set()
            return {"abort": False}

    client = RecordingClient()
    heart = Heartbeater(client, 7, interval=3600.0, abort=threading.Event())
    heart.update(0.4, {"rotation_count": 3})
    with heart:
        # An hour-long interval: only the early first beat can arrive within the wait.
        assert client.first.wait(timeout=Heartbeater.FIRST_BEAT_S + 20)
    assert client.beats[0] == (7, {"elapsed_s": 0.4, "rotation_count": 3})
    assert len(client.beats) == 1


def test_every_backend_says_whether_it_is_a_simulator():
    """The server refuses a simulator's daemon a hardware robot's token (issue 14): each backend must say which it is."""
    from robot_clients.backends import BACKENDS, backend_class

    declared = {name: backend_class(name).simulated for name in BACKENDS}
    assert declared == {"sim-maze": True, "sim-function": True, "sim-biped": True, "rcx": False, "asguard-can": False}


def test_a_simulator_daemon_with_a_hardware_robots_token_stops_at_its_first_lease_and_says_why(live_server, tmp_path):
    """Issue 14: `evohil robot run` defaults to sim-maze; with a real robot's token it ran simulated trials into hardware runs."""
    from robot_clients.daemon import FatalDaemonError

    op = operator(live_server.url)
    token = op.register_robot("rcx-1", "rcx-wallfollower")["token"]  # hardware, the default
    run = op.create_run({"ga": {"population_size": 4, "generations": 2}})
    daemon = make_daemon(live_server.url, token, tmp_path / "outbox")
    with pytest.raises(FatalDaemonError, match="registered as hardware, and sim-maze is a simulator"):
        daemon.run(exit_when_idle=True)
    assert daemon.stats.trials_run == 0
    assert op.run(run["id"])["trials"]["leased"] == 0 and op.run(run["id"])["real_trials"] == 0


def test_the_daemon_declares_what_measured_and_the_run_lists_it(live_server, tmp_path):
    """Issue 14's provenance: backend, version and host with every lease, through the real daemon and server."""
    import socket

    op = operator(live_server.url)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    run = op.create_run({"ga": {"population_size": 4, "generations": 1}})
    make_daemon(live_server.url, token, tmp_path / "outbox").run(exit_when_idle=True)
    with httpx.Client(base_url=live_server.url, headers={"Authorization": f"Bearer {OPERATOR_TOKEN}"}) as http:
        records = http.get(f"/api/v1/runs/{run['id']}/trials").json()
    assert len(records) == 4 and {r["outcome"] for r in records} == {"completed"}
    assert {(r["robot"], r["robot_class"], r["backend"], r["daemon_host"]) for r in records} == {("sim-1", "simulated", "sim-maze", socket.gethostname())}
    assert all(r["backend_version"] for r in records)
    assert all(r["firmware"] is None and r["battery_start_v"] is None for r in records)  # a simulator has neither


def test_a_second_daemon_for_one_robot_is_refused_and_may_start_once_the_first_has_stopped(live_server, tmp_path):
    from robot_clients.daemon import FatalDaemonError

    op = operator(live_server.url)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    op.create_run({"ga": {"population_size": 2, "generations": 50}, "noise": "off"})
    first = make_daemon(live_server.url, token, tmp_path / "first", realtime_factor=20)
    runner = threading.Thread(target=first.run)
    runner.start()
    try:
        for _ in range(500):  # until the first daemon has asked for a lease (its session is on the server)
            if op.list_robots()[0]["session_host"] is not None:
                break
            threading.Event().wait(0.02)
        # Another PC (another outbox): the server refuses it with the reason, before it touches the robot.
        second = make_daemon(live_server.url, token, tmp_path / "second")
        second.backend.connect = lambda: pytest.fail("the refused daemon opened the robot's link")
        with pytest.raises(FatalDaemonError, match="already driven by another daemon session"):
            second.run(max_trials=1)
        # This PC, the same outbox: stopped before it opens the robot's port.
        with pytest.raises(FatalDaemonError, match="already running with the outbox"):
            make_daemon(live_server.url, token, tmp_path / "first").run(max_trials=1)
    finally:
        first.abort_current_trial()
        runner.join(timeout=30)
    assert not runner.is_alive()
    assert op.list_robots()[0]["session_host"] is None  # ended cleanly on shutdown
    stats = make_daemon(live_server.url, token, tmp_path / "second").run(max_trials=1)
    assert stats.trials_run == 1


def test_a_daemon_whose_backend_cannot_run_its_robots_kind_stops_before_it_touches_the_robot(live_server, tmp_path):
    from robot_clients.daemon import FatalDaemonError

    op = operator(live_server.url)
    token = op.register_robot("fn-1", "function-nd", "simulated")["token"]
    daemon = make_daemon(live_server.url, token, tmp_path / "outbox")  # sim-maze: rcx-wallfollower only
    daemon.backend.connect = lambda: pytest.fail("the daemon opened a robot it cannot run")
    with pytest.raises(FatalDaemonError, match="robot fn-1 is of kind function-nd, which backend sim-maze cannot run"):
        daemon.run(max_trials=1)
    assert op.list_robots()[0]["session_host"] is None  # and it left the robot free


def test_a_trial_whose_lease_was_lost_stops_when_another_daemon_takes_the_robot(live_server):
    """Review: once its lease was lost, a daemon measured on with no word to the server, and another could take the robot meanwhile."""
    op = operator(live_server.url)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    abort = threading.Event()
    answers = iter([True, False])  # the session holds once, then another daemon has it
    heart = Heartbeater(ServerClient(live_server.url, token), 999_999, 0.05, abort, keep_session=lambda: next(answers))
    with heart:  # lease 999999 does not exist: the first heartbeat loses it
        assert abort.wait(10), "the trial was not stopped"
    assert heart.lease_lost is not None and heart.session_taken


# ---- a trial that breaks never leaves its lease in flight (issue 29) -----------------------------


def break_first_trial(daemon: RobotDaemon, error: BaseException) -> list[int]:
    """The backend raises ``error`` out of its first trial, as a backend with a bug or an unhandled link error does; the leases it was given."""
    measure = daemon.backend.run_trial
    leases: list[int] = []

    def run_trial(trial, progress, abort):
        leases.append(trial.lease_id)
        if len(leases) == 1:
            raise error
        return measure(trial, progress, abort)

    daemon.backend.run_trial = run_trial
    return leases


def simulated_robot_and_a_run(url: str) -> tuple[OperatorClient, str, dict]:
    """An operator's client, a simulated robot's token, and a run of two trials for it."""
    op = operator(url)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    return op, token, op.create_run({"ga": {"population_size": 2, "generations": 1}, "noise": "off"})


def lease_rows(server_db, *lease_ids: int) -> list[tuple]:
    import sqlite3

    with sqlite3.connect(server_db) as con:
        marks = ",".join("?" * len(lease_ids))
        return con.execute(f"select state, failure_reason, attempt_counted from leases where id in ({marks}) order by id", lease_ids).fetchall()


def test_a_link_error_a_backend_let_out_fails_its_trial_and_the_daemon_reconnects_and_goes_on(live_server, tmp_path):
    import termios

    op, token, run = simulated_robot_and_a_run(live_server.url)
    daemon = make_daemon(live_server.url, token, tmp_path / "outbox")
    leases = break_first_trial(daemon, termios.error(5, "Input/output error"))  # the error that crashed the RCX daemon
    connects = []
    connect = daemon.backend.connect
    daemon.backend.connect = lambda: connects.append(1) or connect()
    stats = daemon.run(exit_when_idle=True)
    assert (stats.failures_delivered, stats.results_delivered) == (1, 2)
    assert len(connects) == 2, "the robot was connected again before the next lease"
    ((state, reason, _),) = lease_rows(tmp_path / "evohil.db", leases[0])
    assert state == "failed" and "the link to the robot failed (error: (5, 'Input/output error'))" in reason
    assert op.run(run["id"])["state"] == "completed"


def test_an_unexpected_error_in_a_trial_fails_its_lease_before_the_daemon_stops_and_its_restart_goes_on(live_server, tmp_path):
    from robot_clients.daemon import FatalDaemonError

    op, token, run = simulated_robot_and_a_run(live_server.url)
    daemon = make_daemon(live_server.url, token, tmp_path / "outbox")
    leases = break_first_trial(daemon, KeyError("rotation_count"))
    with pytest.raises(FatalDaemonError, match="KeyError"):
        daemon.run(exit_when_idle=True)
    ((state, reason, counted),) = lease_rows(tmp_path / "evohil.db", leases[0])
    assert state == "failed" and "the robot daemon failed during this trial (KeyError: 'rotation_count')" in reason and counted
    assert op.list_robots()[0]["session_host"] is None, "nothing left undelivered: the session was ended"
    stats = make_daemon(live_server.url, token, tmp_path / "outbox").run(exit_when_idle=True)  # the same outbox, started again
    assert stats.results_delivered == 2 and op.run(run["id"])["state"] == "completed"


def test_a_trial_lost_before_it_started_is_reported_so_and_costs_no_attempt(live_server, tmp_path):
    from robot_clients.backend import RobotLost

    op, token, run = simulated_robot_and_a_run(live_server.url)
    daemon = make_daemon(live_server.url, token, tmp_path / "outbox")
    leases = break_first_trial(daemon, RobotLost("lost the IR tower /dev/ttyUSB0 (error: (5, 'Input/output error')) before the trial started", started=False))
    stats = daemon.run(exit_when_idle=True)
    assert (stats.failures_delivered, stats.results_delivered) == (1, 2)
    assert lease_rows(tmp_path / "evohil.db", leases[0])[0][::2] == ("failed", False), "the attempt was given back"
    import sqlite3

    with sqlite3.connect(tmp_path / "evohil.db") as con:
        trial = con.execute("select t.state, t.attempt from trials t join leases l on l.trial_id = t.id where l.id = ?", (leases[0],)).fetchone()
    assert trial == ("done", 1), "measured on its second lease, as its first attempt"
    assert op.run(run["id"])["state"] == "completed"


def test_a_daemon_that_stops_with_a_report_undelivered_keeps_its_session_and_its_restart_delivers_it(live_server, tmp_path):
    """Ended, the session would leave the report's lease in flight, and the restarted daemon would be refused (409) until it lapsed."""
    op, token, run = simulated_robot_and_a_run(live_server.url)
    first = make_daemon(live_server.url, token, tmp_path / "outbox")
    first.session.claim()
    assert first._claim_robot_on_server()
    lease = first.client.lease(first._declaration())
    # What a daemon leaves when it stops after its trial failed and before the server answered the report.
    first.outbox.put(lease["lease_id"], "failure", {"reason": "lost the IR tower before the trial started", "started": False})
    first._end_session()
    first.session.release()
    assert op.list_robots()[0]["session_host"] is not None, "the session was kept"
    stats = make_daemon(live_server.url, token, tmp_path / "outbox").run(exit_when_idle=True)
    assert (stats.failures_delivered, stats.results_delivered, stats.reports_rejected) == (1, 2, 0)
    assert lease_rows(tmp_path / "evohil.db", lease["lease_id"])[0][::2] == ("failed", False)
    assert op.run(run["id"])["state"] == "completed" and op.list_robots()[0]["session_host"] is None
