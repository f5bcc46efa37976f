"""Issue 29's soak: the emulator behind a daemon's device path is killed and started again, during trials, several times.

A real server process (SQLite or PostgreSQL), a real daemon process
(``evohil robot run --backend rcx`` / ``--backend asguard-can`` over slcan),
and the emulator (``evohil sim rcx`` / ``evohil sim asguard``) on a pty that
``--link`` names with a fixed path, as udev names a tower or a USB-CAN
adapter.  SIGKILL takes the pty away at once, as pulling the adapter out
does; a new emulator on the same path is the adapter plugged back in.

Once the emulator is killed while the daemon waits for work, so that the next
trial is lost before it starts; three times it is killed in the middle of a
trial, each time another trial's.  The run must complete, the daemon must
never exit, every kill must come back as a failure the daemon reported with
its reason (never a lease that expired), and an attempt must be counted only
for a trial the robot had started.
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import STORES
from evohil.operator_client import OperatorClient
from processes import OPERATOR_TOKEN, ServerProcess, sql, start_daemon, wait_for
from robot_kinds.asguard_gait import KIND_NAME as ASGUARD_KIND

pytestmark = [pytest.mark.e2e, pytest.mark.parametrize("store", STORES, indirect=True)]

MID_TRIAL_KILLS = 3


class LinkedEmulator:
    """An emulator process whose pty is always reached at ``link``; killed with SIGKILL and started again on it."""

    def __init__(self, command: list[str], link: Path, log_path: Path) -> None:
        self.command, self.link = [*command, "--link", str(link)], link
        self.log = open(log_path, "a")
        self.process: subprocess.Popen | None = None

    def start(self) -> None:
        self.process = subprocess.Popen([sys.executable, "-m", "evohil", "sim", *self.command], stdout=subprocess.PIPE, stderr=self.log, text=True)
        pty = self.process.stdout.readline().strip()
        assert pty.startswith("/dev/") and self.link.resolve() == Path(pty), f"the emulator printed {pty!r}"

    def kill(self) -> None:
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(timeout=10)

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            self.process.wait(timeout=20)
        self.log.close()


@pytest.fixture
def server(tmp_path, database_url):
    process = ServerProcess(tmp_path, database_url)
    process.start()
    yield process
    process.stop()


@pytest.fixture(scope="module")
def bridge_rcx(tmp_path_factory) -> Path:
    if shutil.which("nqc") is None:
        pytest.skip("nqc is not installed (apt-get install nqc; .ci/run does)")
    from robot_clients.backends.rcx import compile_bridge

    path = tmp_path_factory.mktemp("bridge") / "bridge.rcx"
    path.write_bytes(compile_bridge())
    return path


def soak(server: ServerProcess, tmp_path: Path, emulator: LinkedEmulator, kind: str, run_config: dict, backend: str, options: tuple[str, ...]) -> dict:
    """Kill the emulator once before a trial and MID_TRIAL_KILLS times inside one; the run, and the leases the kills failed."""
    db = server.database_url
    client = OperatorClient(server.url, OPERATOR_TOKEN)
    emulator.start()
    daemon = None
    try:
        token = client.register_robot("robot-1", kind, "emulated")["token"]
        log_path = tmp_path / "robot.log"
        daemon = start_daemon(server, token, tmp_path / "outbox", log_path, realtime_factor=None, backend=backend, options=options)
        wait_for(lambda: "backend connected" in log_path.read_text(), 30, "the daemon to connect", (daemon,))

        def failed_leases() -> list[tuple]:
            return sql(db, "select id from leases where state = 'failed'")

        # Unplugged while the daemon waits for work: the next trial never reaches the robot.
        emulator.kill()
        run = client.create_run(run_config)
        wait_for(lambda: len(failed_leases()) == 1, 30, "the trial lost before it started to be reported", (daemon,))
        emulator.start()

        killed_trials: set[int] = set()

        def running_trial() -> bool:
            # Heartbeated progress: the trial is under way on the robot.  Another trial each time, so none runs out of attempts.
            rows = sql(db, "select trial_id from leases where state = 'active' and progress is not null")
            if rows and rows[0][0] not in killed_trials:
                killed_trials.add(rows[0][0])
                return True
            return False

        for kill in range(1, MID_TRIAL_KILLS + 1):
            wait_for(running_trial, 60, f"a trial running before kill {kill}", (daemon,))
            emulator.kill()
            wait_for(lambda reported=kill + 1: len(failed_leases()) == reported, 30, f"the failure of kill {kill} to be reported", (daemon,))
            emulator.start()
        wait_for(lambda: client.run(run["id"])["state"] == "completed", 90, "the run to complete", (daemon,))
        assert daemon.poll() is None, "the daemon exited"
        return client.run(run["id"])
    finally:
        if daemon is not None and daemon.poll() is None:
            daemon.terminate()
            daemon.wait(timeout=30)
        emulator.stop()
        client.close()


def check_every_kill_was_reported_and_counted_only_if_started(db: str, outbox: Path) -> list[str]:
    """The failed leases' reasons, after the checks every backend shares."""
    failed = sql(db, "select failure_reason, attempt_counted from leases where state = 'failed' order by id")
    assert len(failed) == 1 + MID_TRIAL_KILLS, failed
    assert sql(db, "select count(*) from trial_events where event = 'lease-expired'") == [(0,)], "a kill came back by expiry, not as a report"
    assert sql(db, "select count(*) from trial_events where event = 'robot-failure'") == [(len(failed),)]
    (never_started, counted), *mid_trial = failed
    assert "before the trial started" in never_started and not counted, "the trial the robot never started cost an attempt"
    assert all(counted and "before the trial started" not in reason for reason, counted in mid_trial), mid_trial
    # A trial's attempts are its leases that count: none for the one it never started.
    attempts = sql(db, "select t.id, t.attempt, sum(case when l.attempt_counted then 1 else 0 end) from trials t "
                       "join leases l on l.trial_id = t.id group by t.id, t.attempt")
    assert all(attempt == counted for _, attempt, counted in attempts), attempts
    assert sql(db, "select count(*) from trials where state != 'done'") == [(0,)]
    assert not list(outbox.glob("lease-*.json")), "a report was left undelivered"
    return [reason for reason, _ in failed]


def test_rcx_trials_survive_the_tower_emulator_killed_and_restarted(server, tmp_path, bridge_rcx):
    tower = tmp_path / "tower"
    # 10 s trials at 4x real time: 2.5 s each, long enough for a heartbeat to show one under way.
    emulator = LinkedEmulator(["rcx", "--maze-seed", "4", "--speed", "4", "--preload", str(bridge_rcx)], tower, tmp_path / "emulator.log")
    run = soak(server, tmp_path, emulator, "rcx-wallfollower",
               {"name": "rcx soak", "seed": 3, "trial_seconds": 10, "ga": {"population_size": 4, "generations": 1}, "noise": "off"},
               "rcx", (f"port={tower}", "poll_seconds=0.05"))
    assert run["state"] == "completed" and run["real_trials"] == 4
    reasons = check_every_kill_was_reported_and_counted_only_if_started(server.database_url, tmp_path / "outbox")
    assert all(str(tower) in reason for reason in reasons), reasons


def test_asguard_trials_survive_the_can_board_emulator_killed_and_restarted(server, tmp_path):
    adapter = tmp_path / "can-adapter"
    emulator = LinkedEmulator(["asguard", "--pty", "--realtime-factor", "1"], adapter, tmp_path / "emulator.log")
    run = soak(server, tmp_path, emulator, ASGUARD_KIND,
               {"name": "can soak", "optimizer": "cmaes", "robot_kind": ASGUARD_KIND, "kind_options": {"experiment": "distance"},
                "cmaes": {"popsize": 4, "max_generations": 1}, "trial_seconds": 2.0, "seed": 8},
               "asguard-can", ("can_interface=slcan", f"can_channel={adapter}"))
    assert run["state"] == "completed" and run["real_trials"] == 4
    reasons = check_every_kill_was_reported_and_counted_only_if_started(server.database_url, tmp_path / "outbox")
    assert all(f"channel {adapter}" in reason for reason in reasons), reasons
