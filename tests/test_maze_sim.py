"""The simulated tactile RCX robot (sim_fallback.maze) against the seed's
numbers and against its own physics (see sim_fallback/maze/robot.py)."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from robot_kinds.rcx_wallfollower import (
    MotorCommand,
    MotorDirection,
    SensorState,
    StateAction,
    controller_table,
)
from sim_fallback.maze import (
    ALL_FORWARD_GENOME,
    ALL_REVERSE_GENOME,
    HAND_DESIGNED_GENOME,
    MazeTrialResult,
    MazeWorld,
    perceive,
    run_controller,
    simulate_trial,
    trial_conditions,
)
from sim_fallback.maze.robot import outline_in_world

F, R = MotorDirection.FORWARD, MotorDirection.REVERSE
BOX_HALF = 50.0  # the test box has walls at x = +-50 and y = +-50


@pytest.fixture(scope="module")
def box() -> MazeWorld:
    """A 1 m square room: straight walls to place the robot against."""
    h = BOX_HALF
    return MazeWorld("box", [(h, -h), (h, h), (-h, h), (-h, -h)])


def fixed_action_table(left: MotorDirection, right: MotorDirection) -> dict[SensorState, StateAction]:
    """Every state, S1 included, runs the same command (not a genome: S1 is
    always forward there)."""
    row = (MotorCommand(left, 0), MotorCommand(right, 0))
    return {state: StateAction(state, *row) for state in SensorState}


def random_genome(rng: random.Random) -> str:
    return "".join(rng.choice("01") for _ in range(64))


def test_straight_driving_in_the_open_field_counts_about_1000_in_50_s(open_field):
    # seed 5.2: ~1000 rotations for 50 s straight, obstacle-free driving.
    exact = run_controller(open_field, controller_table(ALL_FORWARD_GENOME), (0.0, 0.0, 0.3), 50.0)
    assert exact.rotation_count == 1000
    assert exact.collisions == 0
    for seed in range(5):  # per-trial motor gains (+-2 %) may shave a little off
        result = simulate_trial(ALL_FORWARD_GENOME, seed, world=open_field)
        assert 970 <= result.rotation_count <= 1030
        assert result.state_ticks["S1"] == 5000


def test_reversing_decrements_the_rotation_count(open_field):
    result = run_controller(open_field, fixed_action_table(R, R), (0.0, 0.0, 0.0), 50.0)
    assert -1001 <= result.rotation_count <= -990


def test_all_reverse_genome_facing_a_wall_ends_with_a_negative_count(box):
    # Front bumper pressed at the start; reversing in every contact state backs
    # off until the antennas come free, then S1 creeps forward again.
    start = (BOX_HALF - 8.0, 0.0, 0.0)  # 5 mm gap: the bumper is pressed
    result = run_controller(box, controller_table(ALL_REVERSE_GENOME), start, 50.0)
    assert result.rotation_count < -5
    assert result.end_pose[0] < start[0]


def test_start_pose_inside_a_wall_is_refused(box):
    with pytest.raises(ValueError):
        run_controller(box, controller_table(HAND_DESIGNED_GENOME), (BOX_HALF - 7.0, 0.0, 0.0), 1.0)


def test_spinning_on_the_spot_barely_moves_the_count(open_field):
    trace: list = []
    result = run_controller(open_field, fixed_action_table(F, R), (0.0, 0.0, 0.0), 20.0, trace=trace)
    turned = abs(result.end_pose[2])
    assert turned > 6 * math.pi  # more than three full turns at 75 deg/s
    assert abs(result.rotation_count) <= 1  # the tail wheel only slides sideways
    assert math.hypot(result.end_pose[0], result.end_pose[1]) < 1e-6


def test_same_seed_and_genome_give_the_identical_result(maze):
    genome = random_genome(random.Random(3))
    for g in (HAND_DESIGNED_GENOME, genome):
        assert simulate_trial(g, 17, world=maze).as_dict() == simulate_trial(g, 17, world=maze).as_dict()


def test_different_seeds_start_from_different_poses_in_free_corridor(maze):
    poses = {simulate_trial(HAND_DESIGNED_GENOME, seed, duration_s=0.1).start_pose for seed in range(10)}
    assert len(poses) == 10
    for pose in poses:
        xs, ys = zip(*outline_in_world(pose))
        assert float(np.min(maze.exact_sdf(np.array(xs), np.array(ys)))) >= 1.0


def test_start_pose_changes_the_fitness_of_the_same_genome(maze):
    counts = {simulate_trial(HAND_DESIGNED_GENOME, seed, world=maze).rotation_count for seed in range(6)}
    assert len(counts) > 1


def test_body_never_penetrates_walls_or_cans_along_trajectories(maze):
    # The outline is sampled every 0.75 cm against a conservative grid; between
    # two samples a convex wall corner may reach in by at most ~0.2 cm.
    rng = random.Random(5)
    genomes = [HAND_DESIGNED_GENOME, ALL_FORWARD_GENOME] + [random_genome(rng) for _ in range(4)]
    worst = math.inf
    poses = 0
    for i, genome in enumerate(genomes):
        start, gains = trial_conditions(maze, 100 + i)
        trace: list = []
        run_controller(maze, controller_table(genome), start, 20.0, gains, trace=trace)
        for _, x, y, th, _ in trace[::3]:
            xs, ys = zip(*outline_in_world((x, y, th), step_cm=0.25))
            worst = min(worst, float(np.min(maze.exact_sdf(np.array(xs), np.array(ys)))))
            poses += 1
    assert poses > 1000
    assert worst >= -0.2


def test_blocked_robot_stalls_without_turning_the_tail_wheel(box):
    # Pushing both motors forward into a wall: the front bumper is pressed and
    # the all-forward genome keeps pushing, so the robot freezes for good.
    # The Python loop notices the fixed point and skips the rest of the trial.
    result = run_controller(box, controller_table(ALL_FORWARD_GENOME), (BOX_HALF - 9.0, 0.0, 0.0), 50.0, engine="python")
    assert 1 <= result.rotation_count <= 2  # the last 1.0-1.5 cm to the wall, then nothing
    assert result.fixed_point_at_s is not None and result.fixed_point_at_s < 1.0
    assert result.collisions == 1
    assert result.state_ticks["S2"] > 4900
    compiled = run_controller(box, controller_table(ALL_FORWARD_GENOME), (BOX_HALF - 9.0, 0.0, 0.0), 50.0, engine="compiled")
    assert (compiled.rotation_count, compiled.collisions, compiled.state_ticks, compiled.stalled_seconds) == (
        result.rotation_count,
        result.collisions,
        result.state_ticks,
        result.stalled_seconds,
    )


@pytest.mark.parametrize(
    "pose, expected, why",
    [
        ((BOX_HALF - 7.6, 0.0, 0.0), SensorState.FRONT_BUMPER, "head-on, touching: centre bumper presses both"),
        ((BOX_HALF - 8.9, 0.0, math.radians(-15)), SensorState.LEFT_BUMPER, "turned right: front-left corner touches"),
        ((BOX_HALF - 8.9, 0.0, math.radians(15)), SensorState.RIGHT_BUMPER, "turned left: front-right corner touches"),
        ((BOX_HALF - 15.0, 0.0, 0.0), SensorState.BOTH_ANTENNAS_OUTWARD, "wall 7.5 cm ahead: both pushed back"),
        ((BOX_HALF - 18.5, 0.0, math.radians(-10)), SensorState.LEFT_ANTENNA_OUTWARD, "wall ahead, nearer left"),
        ((BOX_HALF - 18.5, 0.0, math.radians(10)), SensorState.RIGHT_ANTENNA_OUTWARD, "wall ahead, nearer right"),
        ((0.0, BOX_HALF - 8.0, 0.0), SensorState.LEFT_ANTENNA_INWARD, "wall alongside on the left, 2 cm off"),
        ((0.0, -BOX_HALF + 8.0, 0.0), SensorState.RIGHT_ANTENNA_INWARD, "wall alongside on the right, 2 cm off"),
        ((0.0, 0.0, 1.0), SensorState.NO_CONTACT, "middle of the room"),
    ],
)
def test_touch_sensors_classify_hand_placed_poses(box, pose, expected, why):
    assert perceive(box, pose) == expected, why


def test_progress_reports_about_once_per_simulated_second(maze):
    calls: list[tuple[float, int]] = []
    result = simulate_trial(HAND_DESIGNED_GENOME, 2, world=maze, progress=lambda t, n: calls.append((t, n)))
    times = [t for t, _ in calls]
    assert 45 <= len(calls) <= 55
    assert times == sorted(times) and times[-1] == pytest.approx(50.0)
    assert calls[-1][1] == result.rotation_count


def test_hand_designed_wall_follower_beats_driving_blindly_forward(maze):
    seeds = range(8)
    hand = [simulate_trial(HAND_DESIGNED_GENOME, s, world=maze).rotation_count for s in seeds]
    forward = [simulate_trial(ALL_FORWARD_GENOME, s, world=maze).rotation_count for s in seeds]
    assert np.mean(hand) > 3 * np.mean(forward)
    assert np.mean(hand) < 1000  # the maze always costs some turning


def test_result_is_json_able_and_reports_the_fitness(maze):
    import json

    result = simulate_trial(HAND_DESIGNED_GENOME, 1, world=maze)
    assert isinstance(result, MazeTrialResult)
    data = json.loads(json.dumps(result.as_dict()))
    assert data["rotation_count"] == result.rotation_count
    assert sum(data["state_ticks"].values()) == 5000
    assert data["distance_m"] == pytest.approx(result.rotation_count * 0.0059)


def test_speed_ups_give_exactly_what_plain_tick_by_tick_stepping_gives(maze):
    rng = random.Random(11)
    for i, genome in enumerate([HAND_DESIGNED_GENOME, ALL_REVERSE_GENOME] + [random_genome(rng) for _ in range(4)]):
        start, gains = trial_conditions(maze, 200 + i)
        table = controller_table(genome)
        fast = run_controller(maze, table, start, 50.0, gains, engine="python")
        plain = run_controller(maze, table, start, 50.0, gains, engine="python", shortcuts=False)
        assert (fast.rotation_count, fast.collisions, fast.state_ticks) == (
            plain.rotation_count,
            plain.collisions,
            plain.state_ticks,
        )


def test_mean_rotation_count_is_the_mean_over_the_given_start_poses():
    from sim_fallback.maze import mean_rotation_count

    seeds = [3, 4, 5]
    counts = [simulate_trial(HAND_DESIGNED_GENOME, seed=s).rotation_count for s in seeds]
    assert mean_rotation_count(HAND_DESIGNED_GENOME, seeds) == sum(counts) / 3
    with pytest.raises(ValueError, match="at least one"):
        mean_rotation_count(HAND_DESIGNED_GENOME, [])


# -- the compiled plain stepper (_plainstep.c) ---------------------------------


def test_the_compiled_stepper_is_built():
    # setup.py marks it optional so an install without a compiler still works;
    # here, where gcc exists, a silent fall-back to Python would hide a broken build.
    from sim_fallback.maze import sim

    assert sim._plainstep is not None


def _full(result: MazeTrialResult) -> tuple:
    return (
        result.end_pose,
        result.rotation_count,
        result.path_m,
        result.collisions,
        result.stalled_seconds,
        result.state_ticks,
    )


def test_compiled_stepping_gives_the_very_doubles_of_the_python_plain_loop(maze, box):
    rng = random.Random(12)
    genomes = [HAND_DESIGNED_GENOME, ALL_REVERSE_GENOME, ALL_FORWARD_GENOME] + [random_genome(rng) for _ in range(9)]
    for i, genome in enumerate(genomes):
        start, gains = trial_conditions(maze, 300 + i)
        table = controller_table(genome)
        compiled = run_controller(maze, table, start, 50.0, gains, engine="compiled")
        plain = run_controller(maze, table, start, 50.0, gains, engine="python", shortcuts=False)
        assert _full(compiled) == _full(plain), genome
    # A spin against the walls of a box, with float on one side.
    table = fixed_action_table(F, MotorDirection.FLOAT)
    compiled = run_controller(box, table, (40.0, 0.0, 0.3), 20.0, (1.01, 0.99), engine="compiled")
    plain = run_controller(box, table, (40.0, 0.0, 0.3), 20.0, (1.01, 0.99), engine="python", shortcuts=False)
    assert compiled.collisions > 0
    assert _full(compiled) == _full(plain)


def test_compiled_stepping_reports_progress_as_the_python_plain_loop_does(maze):
    start, gains = trial_conditions(maze, 7)
    table = controller_table(HAND_DESIGNED_GENOME)
    calls: dict[str, list] = {"compiled": [], "python": []}
    for engine, sink in calls.items():
        run_controller(maze, table, start, 50.0, gains, progress=lambda t, n, sink=sink: sink.append((t, n)), engine=engine, shortcuts=False)
    assert len(calls["compiled"]) == 50
    assert calls["compiled"] == calls["python"]


def test_the_default_engine_is_the_compiled_one_unless_a_trace_is_asked_for(maze):
    start, gains = trial_conditions(maze, 8)
    table = controller_table(HAND_DESIGNED_GENOME)
    default = run_controller(maze, table, start, 50.0, gains)
    assert default.cycle_skipped_s == 0.0 and default.fixed_point_at_s is None  # no Python shortcut ran
    trace: list = []
    traced = run_controller(maze, table, start, 50.0, gains, trace=trace)
    assert trace and traced.rotation_count == default.rotation_count
    with pytest.raises(ValueError, match="keeps no trace"):
        run_controller(maze, table, start, 1.0, gains, trace=[], engine="compiled")
    with pytest.raises(ValueError, match="engine must be"):
        run_controller(maze, table, start, 1.0, gains, engine="numba")


def test_the_compiled_stepper_refuses_wrong_tables_and_never_reads_outside_the_grid(maze):
    from array import array

    from sim_fallback.maze import sim

    cells, points, ints, reals = sim._step_tables(maze, controller_table(HAND_DESIGNED_GENOME), (1.0, 1.0))
    state = sim._initial_state((0.0, 0.0, 0.0))
    assert len(state) == sim._plainstep.STATE_LEN
    with pytest.raises(ValueError, match="sizes"):
        sim._plainstep.run(cells, points, ints[:-1], reals, state, 10)
    with pytest.raises(ValueError, match="wrong size"):
        sim._plainstep.run(cells[:-8], points, ints, reals, state, 10)
    # Values used as indexes are checked, not trusted (found by review: each
    # of these crashed the interpreter before).
    n_off = sim._plainstep.N_GROUPS + 1
    bad_tables = {
        "offsets": (n_off - 2, ints[n_off - 1] + 1),  # an inner offset past its successor
        "sensor state": (n_off + 40, 50),  # classify[0] = 50
        "drive code": (n_off, 7),  # rows[0] left drive = 7
    }
    for what, (index, value) in bad_tables.items():
        wrong = array("i", ints)
        wrong[index] = value
        with pytest.raises(ValueError, match=what):
            sim._plainstep.run(cells, points, wrong, reals, state, 10)
    for index, value in ((12, 5e7), (10, 5e7), (8, -1.0), (12, math.nan)):
        wrong_state = array("d", state)
        wrong_state[index] = value
        with pytest.raises(ValueError, match="state"):
            sim._plainstep.run(cells, points, ints, reals, wrong_state, 10)
    wrong_reals = array("d", reals)
    wrong_reals[4] = math.nan
    with pytest.raises(ValueError, match="threshold"):
        sim._plainstep.run(cells, points, ints, wrong_reals, state, 10)
    # A pose far outside the maze, or not a number: Python would wrap a
    # negative index around, the C loop must stop and say so.
    for x in (-1e4, 1e300, math.nan):
        state[0], state[1] = x, 0.0
        before = bytes(state)
        with pytest.raises(IndexError, match="outside the world's grid"):
            sim._plainstep.run(cells, points, ints, reals, state, 10)
        assert bytes(state) == before


def test_a_world_whose_grid_is_replaced_gets_fresh_compiled_tables(box):
    import copy

    from sim_fallback.maze import sim

    world = copy.copy(box)
    table = fixed_action_table(F, F)
    free = run_controller(world, table, (0.0, 0.0, 0.0), 10.0, engine="compiled")
    world.cells = [-1.0 if abs(i % world.grid_w - world.grid_w // 2) < 4 else v for i, v in enumerate(box.cells)]
    assert sim._world_tables(world)[0] != sim._world_tables(box)[0]
    walled = run_controller(world, table, (-20.0, 0.0, 0.0), 10.0, engine="compiled")
    python = run_controller(world, table, (-20.0, 0.0, 0.0), 10.0, engine="python", shortcuts=False)
    assert walled.collisions == 1 and walled.rotation_count < free.rotation_count
    assert _full(walled) == _full(python)


@pytest.mark.parametrize("seed", [0, 3, 11])
def test_a_trial_s_path_is_sampled_every_quarter_second_and_changes_nothing(seed):
    """The page's maze replay: the pose every 0.25 s, the same from the C loop and the Python one, and the trial unchanged."""
    from sim_fallback.maze import simulate_trial

    genome = "".join(random.Random(seed).choice("01") for _ in range(64))
    plain = simulate_trial(genome, seed=seed)
    compiled, python = [], []
    with_path = simulate_trial(genome, seed=seed, path=compiled, progress=lambda s, c: None)
    assert (with_path.rotation_count, with_path.end_pose, with_path.collisions) == (plain.rotation_count, plain.end_pose, plain.collisions)
    simulate_trial(genome, seed=seed, path=python, engine="python")
    assert [p[0] for p in compiled] == [p[0] for p in python] == [i * 0.25 for i in range(201)]
    assert compiled[0][1:] == pytest.approx(plain.start_pose) and compiled[-1][1:] == pytest.approx(plain.end_pose)
    assert np.allclose(np.array(compiled), np.array(python), atol=1e-6)
    # The body centre moves at most ~26 cm/s (the motors' top speed), so samples are never far apart.
    assert max(math.dist(a[1:3], b[1:3]) for a, b in zip(compiled, compiled[1:])) < 8.0


def test_a_long_trial_s_replay_is_thinned_to_stay_far_inside_the_server_s_raw_limit():
    import json
    import threading

    from robot_clients.backend import TrialSpec
    from robot_clients.backends import create_backend
    from robot_clients.backends.sim_maze import REPLAY_MAX_POSES

    backend = create_backend("sim-maze", {})
    backend.connect()
    outcome = backend.run_trial(TrialSpec(1, 1, "rcx-wallfollower", "0" * 64, 600.0, 7), lambda s, p: None, threading.Event())
    replay = outcome.raw["replay"]
    assert len(replay["t"]) == REPLAY_MAX_POSES and replay["t"][0] == 0.0 and replay["t"][-1] == 600.0
    assert len(json.dumps(outcome.raw)) < 32_768  # half the server's 64 KiB: a 600 s trial was refused at 67 KB before
    off = create_backend("sim-maze", {"record": "false"})
    off.connect()
    assert "replay" not in off.run_trial(TrialSpec(2, 2, "rcx-wallfollower", "0" * 64, 50.0, 7), lambda s, p: None, threading.Event()).raw
