"""The rcx backend on the RCX emulator's pseudo-terminal, with the real bridge bytecode.

The bridge is compiled by the real nqc and downloaded over the emulator's pty
(by the stock nqc once, by our own link layer otherwise); the emulator runs
that bytecode against the maze simulator.
"""

from __future__ import annotations

import json
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time

import pytest


from conftest import OPERATOR_TOKEN as LIVE_OPERATOR_TOKEN
from robot_kinds.rcx_wallfollower import GENOME_BITS
from evohil.operator_client import OperatorClient
from robot_clients.backend import RobotLost, TrialFailed, TrialSpec
from robot_clients.backends.rcx import BridgeNotInstalled, RcxBackend, compile_bridge, flash_bridge
from robot_clients.daemon import RobotDaemon, TrialProgressDisplay
from robot_clients.outbox import Outbox
from robot_clients.server_client import ServerClient
from protocols.rcx.bridge_map import BRIDGE_SOURCE
from sim_fallback.maze import HAND_DESIGNED_GENOME, simulate_trial
from test_end_to_end import OPERATOR_TOKEN, ServerProcess, wait_for

pytestmark = pytest.mark.skipif(shutil.which("nqc") is None, reason="nqc is not installed (apt-get install nqc; .ci/run does)")


class Emulator:
    """`evohil sim rcx` in its own process; the first line it prints is the pty path."""

    def __init__(self, *options: str) -> None:
        # stderr to a file: an undrained pipe would block a chatty emulator
        self.log = tempfile.TemporaryFile(mode="w+")
        self.process = subprocess.Popen([sys.executable, "-m", "evohil", "sim", "rcx", *options], stdout=subprocess.PIPE, stderr=self.log, text=True)
        self.pty = self.process.stdout.readline().strip()
        assert self.pty.startswith("/dev/"), self.read_log()

    def read_log(self) -> str:
        self.log.seek(0)
        return self.log.read()

    def kill(self) -> None:
        """SIGKILL: the tower's device vanishes at once, as a USB tower pulled out does."""
        self.process.kill()
        self.process.wait(timeout=10)

    def stop(self) -> str:
        self.process.send_signal(signal.SIGTERM)
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        log = self.read_log()
        self.log.close()
        return log


@pytest.fixture
def emulator_factory():
    started: list[Emulator] = []

    def start(*options: str) -> Emulator:
        emulator = Emulator(*options)
        started.append(emulator)
        return emulator

    yield start
    for emulator in started:
        emulator.stop()


@pytest.fixture(scope="module")
def bridge_rcx(tmp_path_factory):
    """The bridge compiled once by the real nqc, for bricks that were flashed before the test."""
    path = tmp_path_factory.mktemp("bridge") / "bridge.rcx"
    path.write_bytes(compile_bridge())
    return path


def run_one(backend: RcxBackend, genome: str, seconds: float = 50.0):
    return backend.run_trial(TrialSpec(1, 1, "rcx-wallfollower", genome, seconds, 0), lambda *_: None, threading.Event())


RANDOM_GENOMES = ["0110100111010010101101001011010010011010111001010010110101001011", "1" * GENOME_BITS]


@pytest.mark.parametrize("genome, maze_seed", [(HAND_DESIGNED_GENOME, 2), (RANDOM_GENOMES[0], 3), (RANDOM_GENOMES[1], 5)])
def test_the_emulated_bridge_reproduces_the_maze_simulator(emulator_factory, genome, maze_seed):
    """Same genome, same start pose: the count through nqc bytecode equals simulate_trial's exactly.

    The tolerance is zero at the emulator's default 50 us per bytecode
    instruction; a slower assumed instruction time lets a control tick spill
    into the next one, which moved counts by about 2 in the emulator's tests.
    """
    emulator = emulator_factory("--maze-seed", str(maze_seed))
    flash_bridge(emulator.pty)
    backend = RcxBackend(port=emulator.pty, poll_seconds=0.02)
    backend.connect()
    outcome = run_one(backend, genome)
    backend.close()
    assert outcome.fitness == simulate_trial(genome, seed=maze_seed).rotation_count
    assert outcome.raw["bridge_status"] == "OK" and outcome.raw["battery_mv_before"] > 0


def test_stock_nqc_downloads_the_bridge_and_the_backend_runs_it(emulator_factory):
    emulator = emulator_factory("--maze-seed", "2")
    download = subprocess.run(["nqc", "-TRCX", f"-S{emulator.pty}", "-d", str(BRIDGE_SOURCE)], capture_output=True, text=True, timeout=60)
    assert download.returncode == 0, download.stdout + download.stderr
    backend = RcxBackend(port=emulator.pty, poll_seconds=0.02)
    assert backend.connect()["bridge_version"] == backend.bridge.version  # connect starts task 0 itself
    assert run_one(backend, HAND_DESIGNED_GENOME).fitness == simulate_trial(HAND_DESIGNED_GENOME, seed=2).rotation_count
    backend.close()


def test_a_brick_without_the_bridge_is_refused_with_the_fix(emulator_factory):
    emulator = emulator_factory()
    backend = RcxBackend(port=emulator.pty)
    with pytest.raises(BridgeNotInstalled, match="evohil robot flash"):
        backend.connect()
    backend.close()


def test_low_battery_refuses_the_trial(emulator_factory):
    emulator = emulator_factory("--battery-mv", "6500")
    flash_bridge(emulator.pty)
    backend = RcxBackend(port=emulator.pty, min_battery_mv=7000)
    backend.connect()
    with pytest.raises(TrialFailed, match="battery at 6500 mV"):
        run_one(backend, HAND_DESIGNED_GENOME)
    backend.close()


def test_a_reset_mid_trial_fails_the_trial_and_no_count_is_taken(emulator_factory):
    emulator = emulator_factory("--maze-seed", "2", "--speed", "10", "--reset-after", "4")  # slow enough that the reset lands mid-trial under load
    flash_bridge(emulator.pty)
    backend = RcxBackend(port=emulator.pty, poll_seconds=0.05)
    backend.connect()
    with pytest.raises(TrialFailed, match="reset"):
        run_one(backend, HAND_DESIGNED_GENOME, seconds=20)
    # the brick is back: the next trial restarts the bridge and completes
    assert run_one(backend, HAND_DESIGNED_GENOME, seconds=5).raw["bridge_status"] == "OK"
    backend.close()


def test_corrupted_bytes_are_retried_and_never_become_a_fitness(emulator_factory, bridge_rcx):
    # 2 % corrupted and 1 % dropped, both ways: a 22-byte exchange survives
    # only ~50 % of tries, so this link needs more than nqc's 4 tries.
    emulator = emulator_factory("--maze-seed", "2", "--corrupt-rate", "0.02", "--drop-rate", "0.01", "--fault-seed", "7", "--preload", str(bridge_rcx))
    backend = RcxBackend(port=emulator.pty, poll_seconds=0.02, tries=16)
    backend.connect()
    outcome = run_one(backend, HAND_DESIGNED_GENOME, seconds=10)
    backend.close()
    assert outcome.raw["link"]["retries"] > 0, "the fault injection was exercised"
    assert outcome.fitness == simulate_trial(HAND_DESIGNED_GENOME, seed=2, duration_s=10).rotation_count


def test_server_and_daemon_complete_a_run_on_a_faulty_emulated_brick(tmp_path, emulator_factory, bridge_rcx):
    """2 % of bytes corrupted and one brick reset: every individual credited once, nothing lost.

    The brick holds the bridge from an earlier flash (--preload): a program
    download over a link that garbles 2 % of bytes fails as it would for nqc.
    """
    emulator = emulator_factory(
        "--maze-seed", "4", "--corrupt-rate", "0.02", "--fault-seed", "3", "--speed", "10", "--reset-after", "15", "--preload", str(bridge_rcx)
    )
    server = ServerProcess(tmp_path)
    server.start()
    daemon = None
    try:
        client = OperatorClient(server.url, OPERATOR_TOKEN)
        token = client.register_robot("rcx-1", "rcx-wallfollower", "emulated")["token"]
        run = client.create_run({"name": "rcx e2e", "seed": 2, "trial_seconds": 10, "ga": {"population_size": 4, "generations": 2}, "noise": "off"})
        daemon = subprocess.Popen(
            [sys.executable, "-m", "evohil", "robot", "run", "--server", server.url, "--token", token, "--backend", "rcx",
             "--port", emulator.pty, "-o", "poll_seconds=0.05", "-o", "tries=8", "--outbox", str(tmp_path / "outbox"), "--poll-seconds", "0.05", "--no-progress"],
            stdout=open(tmp_path / "robot.log", "w"), stderr=subprocess.STDOUT,
        )
        wait_for(lambda: client.run(run["id"])["state"] == "completed", 240, "the rcx run to complete", processes=(daemon, emulator.process))
    finally:
        if daemon:
            daemon.terminate()
            daemon.wait(timeout=20)
        server.stop()
    with sqlite3.connect(server.db_path) as con:
        per_individual = con.execute(
            "select i.id, count(t.id) from individuals i left join trials t on t.individual_id = i.id and t.state = 'done' group by i.id"
        ).fetchall()
        failures = [r for (r,) in con.execute("select detail from trial_events where event = 'robot-failure'")]
        raws = [r for (r,) in con.execute("select raw_result from trials where state = 'done'")]
        provenance = con.execute("select backend, firmware, battery_start_v, battery_end_v from leases where state = 'completed'").fetchall()
    assert len(per_individual) == 8 and all(n == 1 for _, n in per_individual)
    # Issue 14: every measured attempt says it was the rcx backend, which bridge, and the brick's battery around it.
    assert len(provenance) == 8
    for backend, firmware, battery_start, battery_end in provenance:
        # Issue 28: the emulator said so in its Get Versions answer, and the daemon declared it.
        assert backend == "rcx" and firmware.startswith("emulator: evohil sim rcx (firmware 0003.e009), NQC bridge v") and "bridge.nqc sha256:" in firmware
        assert 5.0 < battery_end <= battery_start < 10.0
    assert any("reset" in f for f in failures), f"the injected reset failed a trial cleanly: {failures}"
    results = [json.loads(raw) for raw in raws]
    assert all(r["bridge_status"] == "OK" for r in results)
    assert len({r["trial_tag"] for r in results}) == len(results), "each result was read back under its own trial's tag"
    assert sum(r["overhead"]["download_and_start"]["retries"] + r["overhead"]["result_read"]["retries"] for r in results) > 0
    assert list((tmp_path / "outbox").glob("lease-*.json")) == []


def test_a_trial_given_up_half_way_is_stopped_on_the_brick_and_the_next_one_runs(emulator_factory, bridge_rcx):
    """Review finding: an abandoned trial kept running, and the next trial waited for its own tag forever."""
    emulator = emulator_factory("--maze-seed", "2", "--speed", "20", "--preload", str(bridge_rcx))
    backend = RcxBackend(port=emulator.pty, poll_seconds=0.02)
    backend.connect()

    def crash(*_):
        raise RuntimeError("the daemon's progress display broke")

    spec = TrialSpec(1, 1, "rcx-wallfollower", HAND_DESIGNED_GENOME, 50.0, 0)
    with pytest.raises(RuntimeError):
        backend.run_trial(spec, crash, threading.Event())
    wait_for(lambda: backend._rcx.get_variable(backend.bridge.var("status")) != backend.bridge.Status.RUNNING, 5, "the bridge to take the abort")
    started = time.monotonic()
    assert run_one(backend, HAND_DESIGNED_GENOME, seconds=2).raw["bridge_status"] == "OK"
    assert time.monotonic() - started < 30
    backend.close()


def test_a_result_that_never_comes_fails_the_trial_at_its_deadline(emulator_factory, bridge_rcx, monkeypatch):
    import robot_clients.backends.rcx as rcx_backend

    monkeypatch.setattr(rcx_backend, "RESULT_DEADLINE_FACTOR", 0.0)
    monkeypatch.setattr(rcx_backend, "RESULT_DEADLINE_MARGIN_S", 0.3)
    emulator = emulator_factory("--maze-seed", "2", "--speed", "1", "--preload", str(bridge_rcx))  # real time: 50 s
    backend = RcxBackend(port=emulator.pty, poll_seconds=0.05)
    backend.connect()
    with pytest.raises(TrialFailed, match="no result from the brick"):
        run_one(backend, HAND_DESIGNED_GENOME)
    status = lambda: backend._rcx.get_variable(backend.bridge.var("status"))  # noqa: E731
    wait_for(lambda: status() != backend.bridge.Status.RUNNING, 5, "the bridge to take the abort")
    assert status() == backend.bridge.Status.ABORTED
    backend.close()


# -- the tower's link vanishes (issue 29) ------------------------------------------------


def test_an_emulator_killed_mid_trial_is_a_lost_robot_and_one_started_again_on_the_same_path_is_reconnected(emulator_factory, bridge_rcx, tmp_path):
    tower = str(tmp_path / "tower")  # a stable name for the pty, as udev gives a tower
    options = ("--maze-seed", "2", "--speed", "10", "--preload", str(bridge_rcx), "--link", tower)
    emulator = emulator_factory(*options)
    backend = RcxBackend(port=tower, poll_seconds=0.02)
    backend.connect()

    def kill_once_running(elapsed: float, measured: dict) -> None:
        if "rotation_count" in measured and emulator.process.poll() is None:
            emulator.kill()

    with pytest.raises(RobotLost, match=tower) as mid_trial:
        backend.run_trial(TrialSpec(1, 1, "rcx-wallfollower", HAND_DESIGNED_GENOME, 20.0, 0), kill_once_running, threading.Event())
    assert mid_trial.value.started, "the brick had acknowledged START: the attempt counts"

    emulator = emulator_factory(*options)
    backend.close()
    backend.connect()
    emulator.kill()  # between trials: the next trial finds the tower gone before anything reached the brick
    with pytest.raises(RobotLost, match="before the trial started") as before_start:
        run_one(backend, HAND_DESIGNED_GENOME, seconds=5)
    assert not before_start.value.started

    emulator_factory(*options)
    backend.close()
    backend.connect()
    assert run_one(backend, HAND_DESIGNED_GENOME, seconds=5).raw["bridge_status"] == "OK"
    backend.close()


class DaemonThread(threading.Thread):
    """A daemon run in a thread, watched as wait_for watches a process: poll() is None while it runs."""

    def __init__(self, robot_daemon: RobotDaemon) -> None:
        super().__init__(daemon=True)
        self.robot_daemon = robot_daemon
        self.error: BaseException | None = None
        self.returncode: int | None = None

    def run(self) -> None:
        try:
            self.robot_daemon.run()
        except BaseException as exc:
            self.error = exc
            raise
        finally:
            self.returncode = 1 if self.error else 0

    def poll(self) -> int | None:
        return self.returncode


def test_a_daemon_whose_emulator_is_killed_mid_trial_reports_the_loss_reconnects_and_the_run_completes(live_server, tmp_path, emulator_factory, bridge_rcx):
    """Issue 29: the daemon died of termios.error from drain() with its lease in flight; the trial came back only by expiry."""
    tower = str(tmp_path / "tower")
    options = ("--maze-seed", "4", "--speed", "4", "--preload", str(bridge_rcx), "--link", tower)
    emulator = emulator_factory(*options)
    op = OperatorClient(live_server.url, LIVE_OPERATOR_TOKEN)
    token = op.register_robot("rcx-1", "rcx-wallfollower", "emulated")["token"]
    run = op.create_run({"name": "tower pulled", "seed": 2, "trial_seconds": 10, "ga": {"population_size": 2, "generations": 2}, "noise": "off"})
    robot_daemon = None

    def short_wait(seconds: float) -> bool:  # back-off waits, shortened: what happens matters here, not when
        return robot_daemon.stop_requested.wait(min(seconds, 0.1))

    robot_daemon = RobotDaemon(ServerClient(live_server.url, token, timeout=5), RcxBackend(port=tower, poll_seconds=0.02), Outbox(tmp_path / "outbox"),
                               idle_poll_seconds=0.05, display=TrialProgressDisplay(use_bar=False), sleep=short_wait)
    worker = DaemonThread(robot_daemon)
    db = tmp_path / "evohil.db"

    def query(sql: str) -> list[tuple]:
        with sqlite3.connect(db) as con:
            return con.execute(sql).fetchall()

    worker.start()
    try:
        # The first heartbeat goes out a second into the trial, 2.5 s long at --speed 4.
        wait_for(lambda: query("select id from leases where state = 'active' and progress is not null"), 30, "a trial running on the brick", (worker,))
        emulator.kill()
        wait_for(lambda: query("select id from leases where state = 'failed'"), 10, "the lost trial's failure", (worker,))
        emulator_factory(*options)  # the tower is plugged back in
        wait_for(lambda: op.run(run["id"])["state"] == "completed", 60, "the run to complete", (worker,))
    finally:
        robot_daemon.abort_current_trial()
        worker.join(timeout=30)
    assert worker.error is None
    (reason,) = [r for (r,) in query("select detail from trial_events where event = 'robot-failure'")]
    assert tower in reason and "lost the IR tower" in reason
    assert query("select count(*) from trial_events where event = 'lease-expired'") == [(0,)], "the trial came back by its report, not by expiry"
    assert list((tmp_path / "outbox").glob("lease-*.json")) == []
