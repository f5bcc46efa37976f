"""The start pose between trials (issue 14): none, random-walk, operator.

A real robot stays where its last trial left it.  Through the RCX emulator,
whose maze robot is never repositioned either, most trials of a GA run
scored 0 once one genome had left the robot wedged.  A run now says what
happens between trials, the backends carry it out (the NQC bridge drives the
random walk on the brick), and a trial that got nowhere says so in raw.
"""

from __future__ import annotations

import shutil
import statistics
import subprocess
import sys
import threading
import time

import pytest

from conftest import OPERATOR_TOKEN, STORES
from evohil.operator_client import OperatorClient
from robot_clients.backend import StartPoseOrder, TrialSpec
from robot_clients.backends import create_backend
from robot_kinds.rcx_wallfollower import WEDGED_MAX_COUNTS
from sim_fallback.maze import ALL_FORWARD_GENOME, HAND_DESIGNED_GENOME, default_maze, simulate_trial, trial_conditions

on_both_stores = pytest.mark.parametrize("store", STORES, indirect=True)
needs_nqc = pytest.mark.skipif(shutil.which("nqc") is None, reason="nqc is not installed (apt-get install nqc; .ci/run does)")


def spec(trial_id: int, genome: str, policy: str = "none", walk_seconds: float = 5.0, seconds: float = 50.0) -> TrialSpec:
    return TrialSpec(trial_id, trial_id, "rcx-wallfollower", genome, seconds, 1000 + trial_id, start_pose=StartPoseOrder(policy, walk_seconds))


def run_trials(backend, specs) -> list:
    return [backend.run_trial(s, lambda *_: None, threading.Event()) for s in specs]


# ---- the run's policy, through the API ------------------------------------------------


@on_both_stores
def test_every_lease_carries_its_runs_start_pose(api):
    token = api.register_robot("rcx-1")
    api.create_run(start_pose={"policy": "random-walk", "walk_seconds": 3})
    assert api.lease_ok(token)["start_pose"] == {"policy": "random-walk", "walk_seconds": 3.0, "pose_card": None}
    api.client.post("/api/v1/runs/1/cancel", headers=api.operator)
    plain = api.create_run()
    assert plain["config"]["start_pose"] == {"policy": "random-walk", "walk_seconds": 5.0, "pose_card": None}  # the kind's choice: default_start_pose
    assert api.lease_ok(token)["start_pose"]["policy"] == "random-walk"
    other = api.client.post("/api/v1/runs", json={"robot_kind": "function-nd", "optimizer": "cmaes"}, headers=api.operator).json()
    assert other["config"]["start_pose"] == {"policy": "none", "walk_seconds": 5.0, "pose_card": None}
    kinds = {k["name"]: k for k in api.client.get("/api/v1/kinds", headers=api.operator).json()}
    assert (kinds["rcx-wallfollower"]["default_start_pose"], kinds["function-nd"]["default_start_pose"]) == ("random-walk", "none")
    assert kinds["function-nd"]["start_pose_policies"] == ["none", "operator"]


@on_both_stores
@pytest.mark.parametrize(
    "config, fragment",
    [
        ({"robot_kind": "function-nd", "optimizer": "cmaes", "start_pose": {"policy": "random-walk"}}, "not carried out by the backends of robot kind function-nd"),
        ({"start_pose": {"policy": "shake"}}, "start_pose.policy"),
        ({"start_pose": {"policy": "random-walk", "walk_seconds": 0}}, "walk_seconds"),
        ({"start_pose": {"policy": "random-walk", "walk_seconds": "5"}}, "walk_seconds"),
    ],
)
def test_a_start_pose_that_cannot_be_carried_out_is_refused_up_front(api, config, fragment):
    response = api.client.post("/api/v1/runs", json=config, headers=api.operator)
    assert response.status_code == 422 and fragment in response.text, response.text
    assert api.sql("select count(*) from runs") == [(0,)]


@on_both_stores
def test_an_operator_policy_trial_waits_until_someone_confirms_the_robot_is_placed(api):
    token = api.register_robot("rcx-1")
    idle = api.register_robot("rcx-2")
    run = api.create_run(start_pose={"policy": "operator"})
    lease = api.lease_ok(token)
    assert lease["start_pose"]["policy"] == "operator"
    early = api.client.post("/api/v1/robots/rcx-1/placed", headers=api.operator)  # before the daemon says it waits
    assert early.status_code == 409 and "has not said yet that it waits" in early.json()["detail"]
    assert api.heartbeat(token, lease["lease_id"], {"awaiting_placement": True}).json()["placed"] is False
    stale = api.client.post("/api/v1/robots/rcx-1/placed", json={"lease_id": lease["lease_id"] + 1}, headers=api.operator)
    assert stale.status_code == 409 and f"it holds lease {lease['lease_id']} now" in stale.json()["detail"]
    # Operator only, for a robot that holds a trial of a run that waits.
    assert api.client.post("/api/v1/robots/rcx-1/placed", headers=api.bearer(token)).status_code == 403
    nothing = api.client.post("/api/v1/robots/rcx-2/placed", headers=api.operator)
    assert nothing.status_code == 409 and "holds no trial" in nothing.json()["detail"]
    assert api.client.post("/api/v1/robots/nobody/placed", headers=api.operator).status_code == 404
    placed = api.client.post("/api/v1/robots/rcx-1/placed", json={"lease_id": lease["lease_id"]}, headers=api.operator)
    assert placed.status_code == 200, placed.text
    assert (placed.json()["lease_id"], placed.json()["run_id"]) == (lease["lease_id"], run["id"])
    assert api.heartbeat(token, lease["lease_id"]).json()["placed"] is True
    again = api.client.post("/api/v1/robots/rcx-1/placed", headers=api.operator)
    assert again.status_code == 200 and again.json()["placed_at"] == placed.json()["placed_at"]  # once is enough
    assert api.sql("select count(*) from trial_events where event = 'placed'") == [(1,)]
    # A run that does not wait for placement refuses the confirmation.
    api.client.post(f"/api/v1/runs/{run['id']}/cancel", headers=api.operator)
    api.create_run()
    other = api.lease_ok(idle)
    refused = api.client.post("/api/v1/robots/rcx-2/placed", headers=api.operator)
    assert refused.status_code == 409 and "does not wait for the robot to be placed" in refused.json()["detail"], other


def test_the_daemon_waits_for_placement_and_starts_once_the_cli_confirms_it(live_server, tmp_path):
    from test_robot_daemon import make_daemon

    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    run = op.create_run({"ga": {"population_size": 2, "generations": 1}, "noise": "off", "start_pose": {"policy": "operator"}})
    daemon = make_daemon(live_server.url, token, tmp_path / "outbox")
    runner = threading.Thread(target=daemon.run, kwargs={"max_trials": 1})
    runner.start()
    try:
        deadline = time.monotonic() + 30
        while not any((t.get("progress") or {}).get("awaiting_placement") for t in op.in_flight(run["id"])):
            assert time.monotonic() < deadline, "the daemon never said it waits for placement"
            time.sleep(0.1)
        time.sleep(1.5)
        assert daemon.stats.trials_run == 0  # still waiting: nothing was measured
        placed = subprocess.run(
            [sys.executable, "-m", "evohil", "robot", "placed", "sim-1", "--server", live_server.url],
            capture_output=True, text=True, timeout=60, env={**__import__("os").environ, "EVOHIL_OPERATOR_TOKEN": OPERATOR_TOKEN},
        )
        assert placed.returncode == 0, placed.stderr
        assert "sim-1 is placed" in placed.stdout
        runner.join(timeout=30)
    finally:
        daemon.abort_current_trial()
        runner.join(timeout=30)
    assert daemon.stats.results_delivered == 1
    trial = [i for i in op.individuals(run["id"], 0) if i["fitness"] is not None]
    assert len(trial) == 1
    attempt = op._call("GET", f"/api/v1/runs/{run['id']}/trials?raw=true")[0]
    assert attempt["placed_at"] is not None
    assert attempt["raw"]["start_pose_policy"] == "operator" and attempt["raw"]["waited_for_placement_s"] >= 1.5
    # The simulated robot was placed afresh: at the pose its trial seed draws, as an operator's hands would put it anywhere.
    assert attempt["raw"]["start_pose"] == list(trial_conditions(default_maze(), attempt["raw"]["seed"])[0])


# ---- the simulated maze keeps its pose, as hardware does ---------------------------------


def test_the_simulated_maze_robot_starts_each_trial_where_the_last_one_left_it():
    kept = create_backend("sim-maze", {})
    first, second = run_trials(kept, [spec(1, HAND_DESIGNED_GENOME), spec(2, HAND_DESIGNED_GENOME)])
    assert second.raw["start_pose"] == first.raw["end_pose"] and second.raw["placement"] == "kept"
    assert first.raw["start_pose"] == list(trial_conditions(default_maze(), 0)[0])  # pose_seed 0 before the first trial
    seeded = create_backend("sim-maze", {"placement": "seeded"})
    outcome = run_trials(seeded, [spec(1, HAND_DESIGNED_GENOME), spec(2, HAND_DESIGNED_GENOME, "random-walk")])[1]
    assert outcome.fitness == simulate_trial(HAND_DESIGNED_GENOME, seed=1002).rotation_count  # an ideal operator's fresh pose
    assert outcome.raw["random_walk_skipped"] is True  # placed right before the trial: the walk would change nothing
    with pytest.raises(ValueError, match="placement must be one of kept, seeded"):
        create_backend("sim-maze", {"placement": "teleport"})


def test_a_simulated_trial_that_fails_half_way_leaves_the_robot_where_it_stopped():
    """Review: the simulated robot went back to where the failed trial began, so its retry was a replay."""
    from robot_clients.backend import TrialFailed

    failing = create_backend("sim-maze", {"fail_probability": 1.0})
    start = trial_conditions(default_maze(), 0)[0]
    with pytest.raises(TrialFailed, match="injected fault at 25.0 s"):
        run_trials(failing, [spec(1, HAND_DESIGNED_GENOME)])
    failing.fail_probability = 0.0
    retry = run_trials(failing, [spec(1, HAND_DESIGNED_GENOME)])[0]
    stopped = simulate_trial(HAND_DESIGNED_GENOME, seed=1001, duration_s=25.0, start_pose=start).end_pose
    assert retry.raw["start_pose"] == list(stopped) != list(start)


def test_a_wedged_simulated_robot_is_reported_in_raw_and_a_random_walk_frees_it():
    """ALL_FORWARD drives into the first wall and stays there: with none every later trial starts wedged."""
    stuck = run_trials(create_backend("sim-maze", {}), [spec(i, ALL_FORWARD_GENOME) for i in range(6)])
    assert [o.raw["wedged"] for o in stuck[1:]] == [True] * 5 and {o.fitness for o in stuck[1:]} == {0.0}
    assert "never got more than 0 counts" in stuck[-1].raw["wedged_why"]
    walked = run_trials(create_backend("sim-maze", {}), [spec(i, ALL_FORWARD_GENOME, "random-walk") for i in range(6)])
    assert sum(o.raw["wedged"] for o in walked[1:]) <= 1
    assert all(o.raw["start_pose"] != before.raw["end_pose"] for before, o in zip(walked, walked[1:]))
    assert all(o.raw["timing"]["random_walk_s"] >= 5.0 and o.raw["random_walk_moves"] >= 5 for o in walked)
    assert not walked[0].raw.get("wedged_why")


# ---- through the RCX emulator, with the NQC bridge's own walk -----------------------------

TRIALS = 30


@pytest.fixture(scope="module")
def random_pose_distribution():
    """ALL_FORWARD's counts from 400 random poses (simulate_trial, seeds 0-399): the 5th, 50th and 95th percentiles."""
    counts = sorted(simulate_trial(ALL_FORWARD_GENOME, seed=seed).rotation_count for seed in range(400))
    cuts = statistics.quantiles(counts, n=20)
    return cuts[0], statistics.median(counts), cuts[-1]


@needs_nqc
def test_thirty_emulated_trials_after_a_random_walk_score_like_trials_from_random_poses(emulator_factory, random_pose_distribution):
    """The test: the median of 30 consecutive trials through the emulator lies inside the central 90 % of the
    random-pose distribution.  With none the same 30 trials, but for the first, start where the last one
    wedged the robot: their median is 0, below the 5th percentile, and every wedged trial says so in raw."""
    from robot_clients.backends.rcx import RcxBackend, flash_bridge

    low, _median, high = random_pose_distribution
    assert low > WEDGED_MAX_COUNTS  # else a wedged median would pass for a random-pose one
    results = {}
    for policy in ("random-walk", "none"):
        emulator = emulator_factory("--maze-seed", "0")
        flash_bridge(emulator.pty)
        backend = RcxBackend(port=emulator.pty, poll_seconds=0.05)
        backend.connect()
        results[policy] = run_trials(backend, [spec(i, ALL_FORWARD_GENOME, policy) for i in range(TRIALS)])
        backend.close()
    walked = [o.fitness for o in results["random-walk"]]
    assert low <= statistics.median(walked) <= high, (low, high, walked)
    # The walk ran on the brick, timed by its own clock, apart from the trial.
    assert all(o.raw["timing"]["random_walk_s"] >= 5.0 for o in results["random-walk"])
    assert all(o.raw["bridge_status"] == "OK" and o.raw["start_pose_policy"] == "random-walk" for o in results["random-walk"])
    left = results["none"]
    assert statistics.median(o.fitness for o in left) < low
    wedged = [o for o in left if o.fitness == 0]
    assert len(wedged) >= TRIALS - 2 and all(o.raw["wedged"] and "got nowhere" in o.raw["wedged_why"] for o in wedged)
    assert all(o.raw["timing"]["random_walk_s"] == 0.0 for o in left)


@pytest.fixture
def emulator_factory():
    from test_rcx_backend import Emulator

    started = []

    def start(*options: str):
        started.append(Emulator(*options))
        return started[-1]

    yield start
    for emulator in started:
        emulator.stop()
