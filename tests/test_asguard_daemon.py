"""The robot daemon with the asguard-can backend, the real server under uvicorn, and the board emulator on a virtual CAN bus."""

from __future__ import annotations

import itertools
import sqlite3
import threading
import time

import can

from conftest import OPERATOR_TOKEN
from evohil.operator_client import OperatorClient
from robot_clients.backends import create_backend
from robot_clients.daemon import RobotDaemon, TrialProgressDisplay
from robot_clients.outbox import Outbox
from robot_clients.server_client import ServerClient
from robot_kinds.asguard_gait import KIND_NAME
from sim_fallback.asguard.board import BoardEmulator, BoardSettings

_channels = itertools.count()
RUN = {
    "name": "can daemon",
    "optimizer": "cmaes",
    "robot_kind": KIND_NAME,
    "kind_options": {"experiment": "distance"},
    "cmaes": {"popsize": 4, "max_generations": 2},
    "trial_seconds": 1.0,
    "seed": 5,
}


def daemon_for(url: str, token: str, channel: str, outbox_dir) -> RobotDaemon:
    daemon = None

    def short_wait(seconds: float) -> bool:  # backoff waits, shortened: the test is about what happens, not when
        return daemon.stop_requested.wait(min(seconds, 0.05))

    daemon = RobotDaemon(
        ServerClient(url, token, timeout=5),
        create_backend("asguard-can", {"can_interface": "virtual", "can_channel": channel, "heartbeat_timeout_s": 0.5}),
        Outbox(outbox_dir),
        idle_poll_seconds=0.01,
        display=TrialProgressDisplay(use_bar=False),
        sleep=short_wait,
    )
    return daemon


def board(channel: str, **settings) -> BoardEmulator:
    return BoardEmulator(can.Bus(interface="virtual", channel=channel), BoardSettings(**settings)).start()


def trials_of(db_path, run_id: int) -> list[tuple]:
    with sqlite3.connect(db_path) as con:
        return con.execute(
            "select t.id, t.state, t.attempt, t.fitness, t.failure_reason from trials t join individuals i on i.id = t.individual_id "
            "where i.run_id = ? order by t.id", (run_id,)).fetchall()


def test_a_cmaes_run_completes_through_the_daemon_over_can(live_server, tmp_path):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("rover-1", KIND_NAME, "emulated")["token"]
    run = op.create_run(RUN)
    channel = f"daemon-{next(_channels)}"
    with board(channel):
        stats = daemon_for(live_server.url, token, channel, tmp_path / "outbox").run(exit_when_idle=True)
    shown = op.run(run["id"])
    assert shown["state"] == "completed" and shown["real_trials"] == 8 == stats.results_delivered
    assert shown["direction"] == "maximize" and shown["best"]["fitness"] > 0.5  # a second of driving forwards
    individual = op.individuals(run["id"], 0)[0]
    assert individual["fitness_source"] == "real"


def test_a_board_killed_mid_trial_fails_that_trial_cleanly_and_the_daemon_waits_for_the_board(live_server, tmp_path):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("rover-1", KIND_NAME, "emulated")["token"]
    run = op.create_run(RUN)
    channel = f"daemon-{next(_channels)}"
    first = board(channel, realtime_factor=2.0)  # 1 s trials take 0.5 s: the kill lands inside the first
    daemon = daemon_for(live_server.url, token, channel, tmp_path / "outbox")
    worker = threading.Thread(target=daemon.run, kwargs={"exit_when_idle": True})
    worker.start()
    try:
        time.sleep(0.25)
        first.close()
        deadline = time.monotonic() + 20
        while not any(reason for *_, reason in trials_of(tmp_path / "evohil.db", run["id"])):
            assert time.monotonic() < deadline, "the killed board's trial was never reported"
            time.sleep(0.05)
        time.sleep(1.0)  # the daemon keeps trying to reconnect: no other trial may be burnt meanwhile
        burnt = [t for t in trials_of(tmp_path / "evohil.db", run["id"]) if t[4]]
        with board(channel):
            worker.join(timeout=60)
        assert not worker.is_alive()
    finally:
        daemon.stop_requested.set()
        daemon.abort_current_trial()
        worker.join(timeout=20)
    assert len(burnt) == 1
    trial_id, _state, attempt, _fitness, reason = burnt[0]
    # The kill lands inside the first trial; on a loaded machine it can land just before its TRIAL_START
    # went out, and then (issue 29) the attempt is given back instead of counted.
    assert "fell silent" in reason or ("before the trial started" in reason and attempt == 0), burnt
    shown = op.run(run["id"])
    assert shown["state"] == "completed" and shown["real_trials"] == 8
    retried = {t[0]: t for t in trials_of(tmp_path / "evohil.db", run["id"])}[trial_id]
    assert retried[1] == "done" and retried[2] == (2 if "fell silent" in reason else 1), retried


def test_a_board_gone_before_the_trial_is_sent_costs_no_attempt_and_the_daemon_waits_for_it(live_server, tmp_path):
    """Issue 29: a trial the board never started is given back, not counted against its attempts."""
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("rover-1", KIND_NAME, "emulated")["token"]
    channel = f"daemon-{next(_channels)}"
    first = board(channel)
    daemon = daemon_for(live_server.url, token, channel, tmp_path / "outbox")
    connected = threading.Event()
    connect = daemon.backend.connect
    daemon.backend.connect = lambda: (connect(), connected.set())[0]
    worker = threading.Thread(target=daemon.run)
    worker.start()
    db = tmp_path / "evohil.db"
    try:
        assert connected.wait(20), "the daemon never connected to the board"
        deadline = time.monotonic() + 20
        time.sleep(0.2)  # polling an empty queue
        first.close()  # unplugged between trials: the daemon does not know yet
        run = op.create_run(RUN)
        while not any(reason for *_, reason in trials_of(db, run["id"])):
            assert time.monotonic() < deadline + 20, "the lost trial was never reported"
            time.sleep(0.05)
        with board(channel):
            while op.run(run["id"])["state"] != "completed":
                assert worker.is_alive() and time.monotonic() < deadline + 80, "the run did not complete"
                time.sleep(0.1)
    finally:
        daemon.abort_current_trial()
        worker.join(timeout=20)
    with sqlite3.connect(db) as con:
        failed = con.execute("select failure_reason, attempt_counted from leases where state = 'failed'").fetchall()
        attempts = con.execute("select max(attempt) from trials").fetchone()[0]
    assert len(failed) == 1 and "before the trial started" in failed[0][0] and not failed[0][1]
    assert attempts == 1, "every trial was measured on what counts as its first attempt"
