"""AsGuard end to end: server process -> queue -> daemon process -> python-can slcan on a pty -> emulator process -> MuJoCo.

The daemon uses python-can's own ``slcan`` interface, as a lab with a USB-CAN
adapter does; the board emulator (``evohil sim asguard``) is the device on
the other end of a pseudo-terminal.  The server is SIGKILLed while a CMA-ES
batch is half measured and started again on the same database (SQLite or PostgreSQL); the run
must still complete, every trial measured once on the rover.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from conftest import STORES, from_json
from evohil.operator_client import OperatorClient
from processes import OPERATOR_TOKEN, ServerProcess, done_results, restart_server_mid_run, sql, start_daemon, wait_for
from protocols.asguard import contract
from robot_kinds.asguard_gait import KIND, KIND_NAME
from sim_fallback.asguard.board import trial_seed
from sim_fallback.asguard.rover import RoverSettings, simulate_trial

pytestmark = [pytest.mark.e2e, pytest.mark.parametrize("store", STORES, indirect=True)]

TRIAL_SECONDS = 1.0
RUN = {
    "name": "e2e asguard",
    "optimizer": "cmaes",
    "robot_kind": KIND_NAME,
    "kind_options": {"experiment": "distance"},
    "cmaes": {"popsize": 4, "max_generations": 3},
    "trial_seconds": TRIAL_SECONDS,
    "seed": 21,
}


def start_emulator(log_path, *options: str) -> tuple[subprocess.Popen, str]:
    """`evohil sim asguard --pty`, paced at 2x real time so the kill lands inside a batch; its first line is the pty."""
    process = subprocess.Popen([sys.executable, "-m", "evohil", "sim", "asguard", "--pty", "--realtime-factor", "2", *options],
                               stdout=subprocess.PIPE, stderr=open(log_path, "w"), text=True)
    channel = process.stdout.readline().strip()
    assert channel.startswith("/dev/"), f"the emulator printed {channel!r} first"
    return process, channel


def run_over_slcan_through_a_kill(tmp_path, database_url, config: dict, kill_after: int, emulator_options: tuple[str, ...] = ()):
    """A run of ``config`` on one emulated rover over slcan; the server SIGKILLed after ``kill_after`` results and restarted.

    Returns (the server, the ids of the trials done at the kill, the run as shown at its end, its individuals).
    """
    server = ServerProcess(tmp_path, database_url)
    server.start()
    emulator, channel = start_emulator(tmp_path / "emulator.log", *emulator_options)
    daemon = None
    try:
        client = OperatorClient(server.url, OPERATOR_TOKEN)
        token = client.register_robot("rover-1", KIND_NAME, "emulated")["token"]
        run = client.create_run(config)
        client.close()
        daemon = start_daemon(server, token, tmp_path / "outbox", tmp_path / "robot.log", realtime_factor=None, backend="asguard-can",
                              options=("can_interface=slcan", f"can_channel={channel}"))
        wait_for(lambda: len(done_results(server.database_url)) >= kill_after, 120, f"{kill_after} results", processes=(daemon, emulator))
        at_kill, shown = restart_server_mid_run(server, run["id"], processes=(daemon, emulator))
        client = OperatorClient(server.url, OPERATOR_TOKEN)
        individuals = [i for g in client.generations(run["id"]) for i in client.individuals(run["id"], g["generation"])]
        client.close()
    finally:
        if daemon is not None:
            daemon.terminate()
            daemon.wait(timeout=20)
        emulator.terminate()
        assert emulator.wait(timeout=20) == 0, "the emulator did not stop cleanly on SIGTERM"
        server.stop()
    return server, at_kill, shown, individuals


def test_a_cmaes_gait_run_goes_over_slcan_to_the_emulator_and_survives_a_server_sigkill(tmp_path, database_url):
    server, at_kill, shown, _ = run_over_slcan_through_a_kill(tmp_path, database_url, RUN, kill_after=5)  # half of the second batch

    assert 4 <= len(at_kill) < 12, "the kill did not land mid-run"
    assert shown["state"] == "completed" and shown["real_trials"] == 12 and shown["direction"] == "maximize"
    stored = sql(server.database_url, "select t.id, i.genome, t.fitness, t.raw_result from trials t join individuals i on i.id = t.individual_id "
                 "where t.state = 'done' order by t.id")
    assert len(stored) == 12
    options = KIND.parse_options(RUN["kind_options"])
    for trial_id, genome, fitness, raw in stored[:3]:  # each one is a MuJoCo trial: three suffice to pin the path
        sent = KIND.gait(json.loads(genome), options)
        start = contract.decode(contract.encode_trial_start(trial_id, TRIAL_SECONDS, contract.FitnessMode.DISTANCE, sent.omega_max))
        received = contract.decode(contract.encode_gait(sent.params)).gait(start.omega_max)
        expected = simulate_trial(received, TRIAL_SECONDS, seed=trial_seed(0, trial_id))
        assert fitness == pytest.approx(expected.distance_m, abs=0.0011)  # one 2 mm step of TRIAL_RESULT
        report = from_json(raw)
        assert report["backend"] == "asguard-can" and report["telemetry_vertical_deviation_mm"] is not None
    # Issue 14: each measured attempt names its backend, and the board's battery from its heartbeats at the trial's start and end.
    provenance = sql(server.database_url, "select backend, battery_start_v, battery_end_v from leases where state = 'completed'")
    assert len(provenance) == 12 and all(backend == "asguard-can" and 0 < end <= start for backend, start, end in provenance), provenance


# Issue 27: the Gaussian-process optimizer on the noisy rover.  Four design points, then eight from the model.
GP_RUN = {
    "name": "e2e asguard gp-bo",
    "optimizer": "gp-bo",
    "robot_kind": KIND_NAME,
    "kind_options": {"experiment": "distance", "trial_variation": "lab"},
    "gp_bo": {"max_evaluations": 12, "initial_samples": 4},
    "trial_seconds": TRIAL_SECONDS,
    "seed": 27,
}


def test_a_gp_bo_run_on_the_noisy_rover_goes_over_slcan_and_survives_a_server_sigkill(tmp_path, database_url):
    # Killed once two of the model's candidates are in.
    server, at_kill, shown, individuals = run_over_slcan_through_a_kill(tmp_path, database_url, GP_RUN, kill_after=6,
                                                                        emulator_options=("--trial-variation", "lab"))

    assert 6 <= len(at_kill) < 12, "the kill did not land while the model was choosing"
    assert shown["state"] == "completed" and shown["real_trials"] == 12, shown
    assert "max_evaluations 12" in shown["end_reason"]
    assert len(individuals) == 12 and all(i["told"] for i in individuals), "every candidate told once"
    operators = sorted(i["operator"] for i in individuals)
    assert operators == ["latin-hypercube"] * 4 + ["noisy-ei"] * 8, operators
    stored = sql(server.database_url, "select t.id, i.genome, t.fitness from trials t join individuals i on i.id = t.individual_id "
                 "where t.state = 'done' order by t.id")
    assert len(stored) == 12 and len({genome for _, genome, _ in stored}) == 12, "each candidate measured once, none twice"
    # The board drew this trial's heading, friction, motor gains and encoder zeros from its seed, as the simulator does.
    options = KIND.parse_options(GP_RUN["kind_options"])
    lab = RoverSettings.for_variation("lab")
    for trial_id, genome, fitness in stored[:2]:
        sent = KIND.gait(json.loads(genome), options)
        start = contract.decode(contract.encode_trial_start(trial_id, TRIAL_SECONDS, contract.FitnessMode.DISTANCE, sent.omega_max))
        received = contract.decode(contract.encode_gait(sent.params)).gait(start.omega_max)
        varied = simulate_trial(received, TRIAL_SECONDS, settings=lab, seed=trial_seed(0, trial_id))
        assert fitness == pytest.approx(varied.distance_m, abs=0.0011)
        assert varied.distance_m != pytest.approx(simulate_trial(received, TRIAL_SECONDS, seed=trial_seed(0, trial_id)).distance_m, abs=0.002)
