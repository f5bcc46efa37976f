"""Drift calibration in a real run: two simulated robots that differ and sag, reference trials pinned to each."""

from __future__ import annotations

from sqlalchemy import select

from server.schemas import parse_run_config
from server.service import estimates
from server.service import run_rows, runs
from server.service.local_robot import measure_round_robin
from server.service.robots import register_robot
from server.store.db import Database
from server.store.migrate import upgrade
from server.store.models import Individual, Trial
from server.store.states import IndividualPurpose, TrialState
from sim_fallback.maze import HAND_DESIGNED_GENOME
from sim_fallback.maze.drift import DriftingRobot


def drifting_run(tmp_path, calibrate_every: int | None, budget: int = 72):
    url = f"sqlite:///{tmp_path}/drift.db"
    upgrade(url)
    db = Database(url)
    noise = {"report": "estimate", "estimate": "mean"}
    if calibrate_every:
        noise.update(reference_genome=HAND_DESIGNED_GENOME, calibrate_every=calibrate_every)
    config = {"seed": 11, "ga": {"population_size": 6, "generations": 1000}, "max_real_trials": budget, "noise": noise}
    with db.write() as s:
        run_id = runs.create_run(s, parse_run_config(config), default_max_attempts=3).id
        fast = register_robot(s, "fast", "rcx-wallfollower")[0].id
        slow = register_robot(s, "slow", "rcx-wallfollower")[0].id
    robots = {fast: DriftingRobot(wheel_speed=1.2), slow: DriftingRobot(wheel_speed=0.8, battery_sag=0.3, battery_trials=40)}
    measure_round_robin(db, [(rid, lambda g, seed, secs, r=robot: r.measure(g, seed, secs)) for rid, robot in robots.items()])
    return db, run_id, fast, slow


def test_each_robot_measures_its_own_reference_trials_within_the_budget(tmp_path):
    db, run_id, fast, slow = drifting_run(tmp_path, calibrate_every=5)
    with db.read() as s:
        rows = s.execute(
            select(Trial.id, Trial.robot_id, Trial.pinned_robot_id, Individual.purpose, Individual.genome)
            .join(Individual, Individual.id == Trial.individual_id)
            .where(Trial.run_id == run_id, Trial.state == TrialState.DONE)
            .order_by(Trial.finished_at, Trial.id)
        ).all()
        run = run_rows.get_run(s, run_id)
        measured = estimates.real_measurements(s, run)
    references = [r for r in rows if r.purpose == IndividualPurpose.REFERENCE]
    assert len(rows) <= 72 and run.state.value == "completed"
    assert references and all(r.robot_id == r.pinned_robot_id and r.genome == HAND_DESIGNED_GENOME for r in references)
    for robot in (fast, slow):
        own = [r for r in rows if r.robot_id == robot]
        gaps, since = [], 0
        for r in own:
            if r.purpose == IndividualPurpose.REFERENCE:
                gaps.append(since)
                since = 0
            else:
                since += 1
        # The first reference follows the robot's first trial; then one every 5 of its trials.
        assert gaps[0] <= 1 and all(gap <= 5 for gap in gaps[1:]), gaps
    # Reference trials calibrate; they are no candidate's measurement.
    searched = {r.genome for r in rows if r.purpose != IndividualPurpose.REFERENCE}
    assert set(measured) == searched
    db.dispose()


def test_calibration_takes_each_robots_speed_out_of_its_trials(tmp_path):
    db, run_id, fast, slow = drifting_run(tmp_path, calibrate_every=5)
    with db.read() as s:
        run = run_rows.get_run(s, run_id)
        calibrated = {trial_id: value for trial_id, _genome, value in estimates.trial_values(s, run)}
        raw = dict(s.execute(select(Trial.id, Trial.robot_id)).all())
        fitness = dict(s.execute(select(Trial.id, Trial.fitness)).all())
    scale = {robot: [calibrated[t] / fitness[t] for t in calibrated if raw[t] == robot and fitness[t] > 50] for robot in (fast, slow)}
    # The fast robot's counts come down, the slow and sagging one's go up, toward one scale
    # (single reference trials vary by start pose too, so a trial's own factor wobbles around that).
    assert scale[fast] and scale[slow]
    fast_mean, slow_mean = (sum(v) / len(v) for v in (scale[fast], scale[slow]))
    assert fast_mean < 1.0 < slow_mean and max(scale[fast]) < min(scale[slow])
    assert 1.3 < slow_mean / fast_mean < 2.2  # 1.2 / 0.8 = 1.5, more as the slow battery sags
    db.dispose()


def test_without_calibration_no_reference_trial_is_queued_and_values_are_raw(tmp_path):
    db, run_id, _fast, _slow = drifting_run(tmp_path, calibrate_every=None)
    with db.read() as s:
        run = run_rows.get_run(s, run_id)
        assert s.scalar(select(Individual.id).where(Individual.run_id == run_id, Individual.purpose == IndividualPurpose.REFERENCE)) is None
        values = {t: v for t, _g, v in estimates.trial_values(s, run)}
        assert values == dict(s.execute(select(Trial.id, Trial.fitness).where(Trial.state == TrialState.DONE)).all())
    db.dispose()


def test_a_malformed_reference_genome_is_refused_at_creation(api):
    for reference in ("0101", "x" * 64, 7):
        response = api.client.post(
            "/api/v1/runs", json={"noise": {"reference_genome": reference, "calibrate_every": 5}}, headers=api.operator
        )
        assert response.status_code == 422, response.text
        assert "reference_genome" in response.text
    assert api.sql("select count(*) from runs") == [(0,)]


def test_the_sim_maze_backend_drifts_as_told_and_says_so_in_its_raw_result():
    import threading

    from robot_clients.backend import TrialSpec
    from robot_clients.backends import create_backend

    # Each trial from the pose its seed draws: the counts below differ by the drift alone.
    nominal = create_backend("sim-maze", {"placement": "seeded"})
    slow = create_backend("sim-maze", {"wheel_speed": "0.8", "battery_sag": "0.5", "battery_trials": "2", "placement": "seeded"})
    spec = TrialSpec(trial_id=1, lease_id=1, robot_kind="rcx-wallfollower", genome=HAND_DESIGNED_GENOME, trial_seconds=50.0, trial_seed=7_000_003)
    counts = [slow.run_trial(spec, lambda *_: None, threading.Event()) for _ in range(3)]
    reference = nominal.run_trial(spec, lambda *_: None, threading.Event())
    assert [c.raw["motor_scale"] for c in counts] == [0.8, 0.8 * 0.75, 0.8]  # the battery is swapped after 2 trials
    assert reference.raw["motor_scale"] == 1.0
    assert counts[1].fitness < counts[0].fitness < reference.fitness and counts[2].fitness == counts[0].fitness
    try:
        create_backend("sim-maze", {"wheel_speed": "5"})
    except Exception as exc:  # the backend's own option error, naming the option
        assert "wheel_speed" in str(exc)
    else:
        raise AssertionError("a wheel speed of 5 was accepted")
