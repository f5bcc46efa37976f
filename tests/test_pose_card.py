"""The operator's pose card (issue 26): marked start poses, the mark each trial starts on, and a finale paired on the marks.

Under the ``operator`` start-pose policy a run may name a pose card: N marked
poses in the kind's arena.  Each lease names the mark its trial seed picks,
the daemon and the page tell the operator which, the simulated maze starts
the trial there, and the racing finale gives every survivor of a round the
same seeds, so the same marks.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from conftest import OPERATOR_TOKEN, STORES
from evohil.operator_client import OperatorClient
from robot_clients.backend import StartPoseOrder, TrialSpec
from robot_clients.backends import create_backend
from robot_kinds import get_kind
from robot_kinds.base import PoseMark, mark_of_trial
from sim_fallback.maze import HAND_DESIGNED_GENOME, check_start_pose, default_maze, simulate_trial

on_both_stores = pytest.mark.parametrize("store", STORES, indirect=True)
RCX = get_kind("rcx-wallfollower")
CARD = {"policy": "operator", "pose_card": {"marks": 6}}


# ---- the card itself: the kind's, pure ----------------------------------------------------


def test_a_longer_card_extends_a_shorter_one_and_every_mark_is_placeable_by_hand():
    card = RCX.pose_card({}, 20)
    assert [m.number for m in card] == list(range(1, 21))
    assert RCX.pose_card({}, 8) == card[:8]  # a lab that marked 8 and adds 12 keeps its marks
    assert len({(m.x_cm, m.y_cm) for m in card}) == 20
    for m in card:  # what an operator can place by hand
        assert (round(m.x_cm, 1), round(m.y_cm, 1)) == (m.x_cm, m.y_cm) and m.heading_deg == round(m.heading_deg) and 0 <= m.heading_deg < 360


def test_the_kind_s_card_and_arena_are_what_the_simulator_draws_and_every_mark_is_a_start_pose_it_accepts():
    """The kind carries them as data (it sits beneath the simulators); scripts/make_rcx_pose_card.py writes it from the maze."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    from make_rcx_pose_card import MODULE, module_text

    assert MODULE.read_text() == module_text(), "robot_kinds/rcx_pose_card.py is out of date: run python scripts/make_rcx_pose_card.py"
    world = default_maze()
    assert RCX.arena({}) == world.description()
    x_min, y_min, x_max, y_max = world.start_region()
    for m in RCX.pose_card({}, 64):
        assert x_min <= m.x_cm <= x_max and y_min <= m.y_cm <= y_max
        check_start_pose(world, m.pose)  # rounded to 0.1 cm and 1 degree, still clear of every wall and can
        assert PoseMark.from_dict(m.as_dict()) == m
        assert m.pose[2] == pytest.approx(math.radians(m.heading_deg))
    mark = RCX.pose_card({}, 8)[2]
    first = simulate_trial(HAND_DESIGNED_GENOME, seed=11, start_pose=mark.pose)
    again = simulate_trial(HAND_DESIGNED_GENOME, seed=11, start_pose=mark.pose)
    assert first.start_pose == mark.pose and first.rotation_count == again.rotation_count


def test_the_trial_seed_picks_the_mark_uniformly():
    counts = [0] * 8
    for seed in range(8000):
        counts[mark_of_trial(seed * 7919 + 13, 8) - 1] += 1
    assert min(counts) > 0 and max(counts) - min(counts) <= 2  # consecutive residues: as even as can be
    assert all(1 <= mark_of_trial(s, 5) <= 5 for s in (0, 4, 5, 2**31 - 1))


def test_kinds_without_an_arena_name_no_card():
    assert get_kind("function-nd").pose_card({}, 8) is None and get_kind("function-nd").arena({}) is None


# ---- through the API ----------------------------------------------------------------------


@on_both_stores
def test_each_lease_names_the_mark_its_trial_seed_picks_and_the_card_is_served_with_its_arena(api):
    token = api.register_robot("rcx-1")
    run = api.create_run(start_pose=CARD, ga={"population_size": 4, "generations": 2}, noise="off")
    assert run["config"]["start_pose"] == {**CARD, "walk_seconds": 5.0}
    card = api.client.get(f"/api/v1/runs/{run['id']}/pose-card", headers=api.operator)
    assert card.status_code == 200, card.text
    body = card.json()
    assert body["marks"] == [m.as_dict() for m in RCX.pose_card({}, 6)]
    assert body["arena"]["outer"] and body["arena"]["cans"]  # the seed's maze, to draw the marks in
    leases = [api.lease_ok(token) for _ in range(4)]
    for lease in leases:
        expected = body["marks"][mark_of_trial(lease["trial_seed"], 6) - 1]
        assert lease["start_mark"] == expected
    # The page reads each trial's mark from the server, whatever the daemon heartbeats (an older one sends none).
    in_flight = api.client.get(f"/api/v1/runs/{run['id']}/in-flight", headers=api.operator).json()
    assert {t["lease_id"]: t["start_mark"] for t in in_flight} == {lease["lease_id"]: lease["start_mark"]["number"] for lease in leases}
    # Only an operator reads it; a robot's token does not.
    assert api.client.get(f"/api/v1/runs/{run['id']}/pose-card", headers=api.bearer(token)).status_code == 403


@on_both_stores
def test_a_run_without_a_card_has_no_mark_and_no_card(api):
    token = api.register_robot("rcx-1")
    run = api.create_run(start_pose={"policy": "operator"})
    assert api.lease_ok(token)["start_mark"] is None
    assert [t["start_mark"] for t in api.client.get(f"/api/v1/runs/{run['id']}/in-flight", headers=api.operator).json()] == [None]
    missing = api.client.get(f"/api/v1/runs/{run['id']}/pose-card", headers=api.operator)
    assert missing.status_code == 404 and "has no pose card" in missing.json()["detail"]
    assert api.client.get("/api/v1/runs/99/pose-card", headers=api.operator).status_code == 404


@on_both_stores
@pytest.mark.parametrize(
    "config, fragment",
    [
        ({"start_pose": {"policy": "random-walk", "pose_card": {"marks": 8}}}, "pose_card needs policy operator"),
        ({"start_pose": {"policy": "none", "pose_card": {"marks": 8}}}, "pose_card needs policy operator"),
        ({"robot_kind": "function-nd", "optimizer": "cmaes", "start_pose": {"policy": "operator", "pose_card": {"marks": 8}}}, "names no arena"),
        ({"start_pose": {"policy": "operator", "pose_card": {"marks": 1}}}, "marks"),
        ({"start_pose": {"policy": "operator", "pose_card": {"marks": 65}}}, "marks"),
        ({"start_pose": {"policy": "operator", "pose_card": {"marks": 8, "where": "floor"}}}, "where"),
    ],
)
def test_a_card_that_cannot_be_placed_is_refused_and_nothing_is_stored(api, config, fragment):
    response = api.client.post("/api/v1/runs", json=config, headers=api.operator)
    assert response.status_code == 422 and fragment in response.text, response.text
    assert api.sql("select count(*) from runs") == [(0,)]


@on_both_stores
def test_the_finale_puts_every_survivor_of_a_round_on_the_same_marks(api):
    """On a card the finale is paired whatever noise.race_poses says: the round's seeds, so its marks, are the same for each survivor."""
    from server.service.local_robot import measure_queued_trials

    api.register_robot("rcx-1")
    run = api.create_run(start_pose=CARD, ga={"population_size": 6, "generations": 100}, noise="race", max_real_trials=60)
    robot_id = api.sql("select id from robots where name = 'rcx-1'")[0][0]
    card = RCX.pose_card({}, 6)
    on_its_mark = lambda genome, seed, _s: simulate_trial(genome, seed=seed, start_pose=card[mark_of_trial(seed, 6) - 1].pose).rotation_count  # noqa: E731
    measure_queued_trials(api.client.app.state.db, robot_id, on_its_mark)
    assert api.run(run["id"])["state"] == "completed"
    rows = api.sql(
        "select i.genome, i.operator, t.trial_seed from trials t join individuals i on i.id = t.individual_id "
        f"where t.run_id = {run['id']} and i.purpose = 'race' and t.state = 'done' order by t.id"
    )
    assert rows, "the run had no finale"
    by_round: dict[str, dict[str, list[int]]] = {}
    for genome, operator, seed in rows:
        by_round.setdefault(operator, {}).setdefault(genome, []).append(seed)
    for round_name, survivors in by_round.items():
        assert len(survivors) >= 2, round_name
        marks = {g: sorted(mark_of_trial(s, 6) for s in seeds) for g, seeds in survivors.items()}
        assert len({tuple(m) for m in marks.values()}) == 1, (round_name, marks)  # every survivor on the same marks


# ---- the daemon, the simulated maze, the page and the CLI -----------------------------------


def trials_waiting_to_be_placed(op: OperatorClient, run_id: int, seconds: float = 60) -> list[dict]:
    """The run's trials in flight whose daemon says it waits for the robot to be placed, once there is one."""
    deadline = time.monotonic() + seconds
    while not (waiting := [t for t in op.in_flight(run_id) if (t.get("progress") or {}).get("awaiting_placement")]):
        assert time.monotonic() < deadline, "the daemon never said it waits for placement"
        time.sleep(0.1)
    return waiting


def test_the_simulated_maze_starts_an_operator_trial_on_its_mark_whatever_its_placement():
    mark = RCX.pose_card({}, 8)[4]
    for placement in ("kept", "seeded"):
        backend = create_backend("sim-maze", {"placement": placement, "record": "false"})
        trial = TrialSpec(1, 1, "rcx-wallfollower", HAND_DESIGNED_GENOME, 5.0, 1234, start_pose=StartPoseOrder("operator", 5.0, mark.as_dict()))
        raw = backend.run_trial(trial, lambda *_: None, threading.Event()).raw
        assert raw["start_pose"] == list(mark.pose) and raw["start_mark"] == 5, placement
    assert StartPoseOrder("operator", 5.0, mark.as_dict()).mark_text == f"mark 5 (x {mark.x_cm:g} cm, y {mark.y_cm:g} cm, facing {mark.heading_deg:g} deg)"


def test_the_daemon_names_the_mark_the_page_shows_it_and_the_trial_starts_there(live_server, tmp_path, caplog):
    from test_dashboard import chromium
    from test_robot_daemon import make_daemon

    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    run = op.create_run({"name": "on the card", "ga": {"population_size": 2, "generations": 1}, "noise": "off", "start_pose": CARD})
    daemon = make_daemon(live_server.url, token, tmp_path / "outbox")
    runner = threading.Thread(target=daemon.run, kwargs={"max_trials": 1})
    caplog.set_level("WARNING", logger="robot_clients.daemon")
    runner.start()
    try:
        waiting = trials_waiting_to_be_placed(op, run["id"])
        number = waiting[0]["progress"]["mark"]
        mark = RCX.pose_card({}, 6)[number - 1]
        assert any(f"put it on mark {number} (x {mark.x_cm:g} cm" in r.getMessage() for r in caplog.records), [r.getMessage() for r in caplog.records]
        dom = chromium("--dump-dom", f"{live_server.url}/#token={OPERATOR_TOKEN}&run={run['id']}", profile=tmp_path / "profile").stdout
        assert f'<span class="place-on-mark">waiting to be placed on mark {number} </span>' in dom
        assert "between trials: the operator places the robot on one of the 6 marks of the pose card (below)" in dom
        drawn = re.findall(r'<g class="pose-mark(?: wanted)?" data-mark="(\d+)">', dom)
        assert drawn == [str(n) for n in range(1, 7)] and 'id="pose-card-map" data-marks="6"' in dom
        assert re.findall(r'<g class="pose-mark wanted" data-mark="(\d+)">', dom) == [str(number)]  # the mark the robot waits on stands out
        assert len(re.findall(r"<tr><td>\d+</td><td>-?[\d.]+</td><td>-?[\d.]+</td><td>\d+°</td></tr>", dom)) == 6
        printed = subprocess.run(
            [sys.executable, "-m", "evohil", "run", "pose-card", str(run["id"]), "--server", live_server.url],
            capture_output=True, text=True, timeout=60, env={**os.environ, "EVOHIL_OPERATOR_TOKEN": OPERATOR_TOKEN},
        )
        assert printed.returncode == 0, printed.stderr
        lines = printed.stdout.splitlines()
        assert lines[0] == f"run {run['id']}: pose card, 6 marks (x, y in cm; facing counter-clockwise from +x)"
        assert lines[1 + number].split() == [str(number), f"{mark.x_cm:.1f}", f"{mark.y_cm:.1f}", f"{mark.heading_deg:.0f}°"]
        placed = httpx.post(f"{live_server.url}/api/v1/robots/sim-1/placed", json={"lease_id": waiting[0]["lease_id"]}, headers={"Authorization": f"Bearer {OPERATOR_TOKEN}"})
        assert placed.status_code == 200, placed.text
        runner.join(timeout=30)
    finally:
        daemon.abort_current_trial()
        runner.join(timeout=30)
    assert daemon.stats.results_delivered == 1
    attempt = op._call("GET", f"/api/v1/runs/{run['id']}/trials?raw=true")[0]
    assert attempt["raw"]["start_mark"] == number and attempt["raw"]["start_pose"] == list(mark.pose)
    assert json.loads(json.dumps(attempt["raw"]["start_pose"])) == [mark.x_cm, mark.y_cm, math.radians(mark.heading_deg)]
    op.close()


# ---- the RCX emulator: the operator's hands through its control socket ---------------------


def test_the_emulator_s_control_socket_places_the_robot_and_refuses_a_pose_in_a_can_or_a_malformed_request(tmp_path):
    from sim_fallback.rcx.control import place, request, serve_control
    from sim_fallback.rcx.server import RcxEmulator

    emulator = RcxEmulator.for_maze(maze_seed=2)
    server = serve_control(emulator, str(tmp_path / "control"))
    try:
        mark = RCX.pose_card({}, 8)[0]
        assert place(str(tmp_path / "control"), mark.x_cm, mark.y_cm, mark.heading_deg) == mark.pose == emulator.robot.pose
        can = default_maze().cans[0]
        with pytest.raises(ValueError, match="into an obstacle"):
            place(str(tmp_path / "control"), can.x, can.y, 0.0)
        for bad in ({"place": {"x_cm": 1}}, {"place": {"x_cm": float("nan"), "y_cm": 0, "heading_deg": 0}}, {"move": 1}, [1, 2],
                    {"place": {"x_cm": 10**400, "y_cm": 0, "heading_deg": 0}}):
            assert "error" in request(str(tmp_path / "control"), bad), bad
        assert request(str(tmp_path / "control"), {"pose": None}) == {"pose": list(mark.pose)}  # nothing moved it
    finally:
        server.shutdown()
        server.server_close()
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not a socket"):
        serve_control(emulator, str(tmp_path / "notes.txt"))  # a mistyped path does not delete a file
    assert (tmp_path / "notes.txt").read_text() == "mine"


needs_nqc = pytest.mark.skipif(__import__("shutil").which("nqc") is None, reason="nqc is not installed (apt-get install nqc; .ci/run does)")


@needs_nqc
def test_an_emulated_rcx_put_on_its_mark_measures_what_the_simulator_measures_from_that_mark(live_server, tmp_path):
    """The whole loop on the emulator: the lease names the mark, the operator puts the robot there (`evohil sim place`) and confirms,
    and the count through the NQC bridge is the simulator's from that mark, to the count."""
    from robot_clients.backends.rcx import RcxBackend, compile_bridge
    from robot_clients.daemon import RobotDaemon, TrialProgressDisplay
    from robot_clients.outbox import Outbox
    from robot_clients.server_client import ServerClient
    from test_rcx_backend import Emulator

    (tmp_path / "bridge.rcx").write_bytes(compile_bridge())
    control = str(tmp_path / "control")
    emulator = Emulator("--maze-seed", "4", "--preload", str(tmp_path / "bridge.rcx"), "--control", control)
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("rcx-1", "rcx-wallfollower", "emulated")["token"]
    run = op.create_run({"trial_seconds": 10, "ga": {"population_size": 2, "generations": 1}, "noise": "off", "start_pose": CARD})
    daemon = RobotDaemon(ServerClient(live_server.url, token, timeout=5), RcxBackend(port=emulator.pty, poll_seconds=0.02), Outbox(tmp_path / "outbox"),
                         idle_poll_seconds=0.05, display=TrialProgressDisplay(use_bar=False))
    runner = threading.Thread(target=daemon.run, kwargs={"max_trials": 1})
    runner.start()
    try:
        waiting = trials_waiting_to_be_placed(op, run["id"])
        mark = RCX.pose_card({}, 6)[waiting[0]["progress"]["mark"] - 1]
        hands = subprocess.run([sys.executable, "-m", "evohil", "sim", "place", control, str(mark.x_cm), str(mark.y_cm), str(mark.heading_deg)],
                               capture_output=True, text=True, timeout=60)
        assert hands.returncode == 0 and hands.stdout.startswith(f"placed at x {mark.x_cm:g} cm, y {mark.y_cm:g} cm"), hands.stdout + hands.stderr
        op.robot_placed("rcx-1", waiting[0]["lease_id"])
        runner.join(timeout=60)
        from sim_fallback.rcx.control import request

        ended_at = request(control, {"pose": None})["pose"]
    finally:
        daemon.abort_current_trial()
        runner.join(timeout=30)
        emulator.stop()
    attempt = op._call("GET", f"/api/v1/runs/{run['id']}/trials?raw=true")[0]
    assert attempt["raw"]["start_mark"] == mark.number
    genome = [i for i in op.individuals(run["id"], 0) if i["fitness"] is not None][0]["genome"]
    # The emulator's robot keeps its motors (maze seed 4); only its pose is the mark's.
    expected = simulate_trial(genome, seed=4, start_pose=mark.pose, duration_s=10)
    assert attempt["fitness"] == expected.rotation_count
    # Where the trial left it, to the last digit: a random genome's count says little, its path says where it started.
    assert ended_at == list(expected.end_pose) != list(simulate_trial(genome, seed=4, duration_s=10).end_pose)
    op.close()


# ---- the search's side: a generation on one pose ---------------------------------------------


@on_both_stores
def test_search_poses_generation_starts_a_generation_s_candidates_from_one_pose_and_the_next_from_another(api):
    token = api.register_robot("rcx-1")
    run = api.create_run(ga={"population_size": 4, "generations": 3}, noise={"search_poses": "generation"})
    for _ in range(4):
        lease = api.lease_ok(token)
        assert api.result(token, lease["lease_id"], 100.0).status_code == 200
    api.client.app.state.conductor.conduct_due()
    seeds = api.sql(f"select i.generation, t.trial_seed from trials t join individuals i on i.id = t.individual_id where t.run_id = {run['id']} and i.purpose = 'search'")
    by_generation: dict[int, set[int]] = {}
    for generation, seed in seeds:
        by_generation.setdefault(generation, set()).add(seed)
    assert set(by_generation) == {0, 1} and all(len(s) == 1 for s in by_generation.values()) and by_generation[0] != by_generation[1]
    plain = api.create_run(ga={"population_size": 4, "generations": 3})  # the default: every candidate its own pose
    own = api.sql(f"select t.trial_seed from trials t where t.run_id = {plain['id']}")
    assert len({s for (s,) in own}) == 4
    bad = api.client.post("/api/v1/runs", json={"noise": {"search_poses": "same"}}, headers=api.operator)
    assert bad.status_code == 422 and "search_poses" in bad.text
