"""The noise-aware core (evolution/noise.py): estimates, the reported order, the halving schedule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evolution.direction import Direction
from evolution.genomes import BitStrings
from evolution.noise import NOISE_PRESETS, NoiseSettings, estimate_genomes, halving_schedule, remeasure_order, reported_order, trial_noise, trial_noise_and_dof
from evolution.surrogate import HammingDistance

SHRUNK = NoiseSettings(estimate="shrunk", shrink_weight=2.0)


def test_pooled_mean_count_and_standard_error_use_the_runs_within_genome_noise():
    measurements = {"a": [10.0, 14.0], "b": [0.0, 4.0, 8.0], "c": [7.0]}
    # Within-genome squares: a: 2^2+2^2 = 8, b: 16+0+16 = 32; 1 + 2 = 3 degrees of freedom.
    sigma = math.sqrt(40.0 / 3)
    assert trial_noise(measurements) == pytest.approx(sigma)
    found = estimate_genomes(measurements, NoiseSettings(estimate="mean"))
    assert (found["a"].trials, found["a"].mean, found["a"].estimate) == (2, 12.0, 12.0)
    assert found["b"].stderr == pytest.approx(sigma / math.sqrt(3))
    assert found["c"].stderr == pytest.approx(sigma)
    assert [found[k].first_seen for k in "abc"] == [0, 1, 2]
    assert trial_noise_and_dof(measurements) == (pytest.approx(sigma), 3) and found["a"].noise_dof == 3


def test_without_enough_repeats_the_noise_is_the_spread_of_all_trials():
    measurements = {"a": [0.0], "b": [10.0], "c": [20.0, 20.0]}  # one degree of freedom only
    assert trial_noise(measurements) == pytest.approx(float(np.std([0, 10, 20, 20], ddof=1)))
    assert trial_noise_and_dof(measurements)[1] == 3  # the four trials' spread: n - 1
    assert trial_noise({"a": [3.0]}) == math.inf and trial_noise_and_dof({"a": [3.0]}) == (math.inf, 0)


def test_the_shrunk_estimate_is_sum_plus_w_times_the_run_mean_over_n_plus_w():
    measurements = {"lucky": [800.0], "steady": [650.0, 690.0, 670.0, 660.0], "poor": [0.0, 20.0]}
    mu = (800 + 650 + 690 + 670 + 660 + 0 + 20) / 7
    found = estimate_genomes(measurements, SHRUNK)
    assert found["lucky"].estimate == pytest.approx((800 + 2 * mu) / 3)
    assert found["steady"].estimate == pytest.approx((2670 + 2 * mu) / 6)
    # One lucky trial is not reported over a genome that is good every time.
    assert reported_order(found, Direction.MAXIMIZE)[0].key == "steady"
    assert reported_order(estimate_genomes(measurements, NoiseSettings(estimate="mean")), Direction.MAXIMIZE)[0].key == "lucky"


def test_minimising_reports_the_smallest_estimate():
    found = estimate_genomes({"a": [5.0, 5.0], "b": [1.0, 1.5], "c": [9.0]}, SHRUNK)
    assert reported_order(found, Direction.MINIMIZE)[0].key == "b"


def test_ties_go_to_more_trials_then_to_the_genome_measured_first():
    found = estimate_genomes({"x": [5.0], "y": [5.0, 5.0], "z": [5.0, 5.0]}, NoiseSettings(estimate="mean"))
    assert [e.key for e in reported_order(found, Direction.MAXIMIZE)] == ["y", "z", "x"]


def test_lucb_re_measures_the_leader_and_the_challenger_whose_one_trial_leaves_it_most_room():
    # "steady" leads on 4 trials; "known" is next on 6 alike; "lucky" is third on one trial, whose spread leaves it the most room.
    measurements = {"steady": [600.0, 700.0, 650.0, 750.0], "known": [650.0] * 6, "lucky": [700.0], "poor": [0.0, 400.0]}
    found = estimate_genomes(measurements, SHRUNK)
    assert [e.key for e in reported_order(found, Direction.MAXIMIZE)] == ["steady", "known", "lucky", "poor"]
    assert [e.key for e in remeasure_order(found, Direction.MAXIMIZE, 2, "best")] == ["steady", "known"]
    assert [e.key for e in remeasure_order(found, Direction.MAXIMIZE, 2, "lucb")] == ["steady", "lucky"]
    # Minimising, the optimistic bound is the estimate less a standard error.
    low = estimate_genomes({"a": [1.0, 1.4, 1.2], "b": [1.3, 1.5, 1.1, 1.3], "c": [1.4]}, SHRUNK)
    assert [e.key for e in remeasure_order(low, Direction.MINIMIZE, 2, "best")] == ["a", "b"]
    assert [e.key for e in remeasure_order(low, Direction.MINIMIZE, 2, "lucb")] == ["a", "c"]
    assert remeasure_order(found, Direction.MAXIMIZE, 1, "lucb") == remeasure_order(found, Direction.MAXIMIZE, 1, "best")


def test_the_lwr_estimate_borrows_from_close_neighbours():
    space = BitStrings(8)
    distance = HammingDistance(8)
    measurements = {"00000000": [100.0], "00000001": [0.0], "00000011": [0.0], "11111111": [50.0]}
    found = estimate_genomes(measurements, NoiseSettings(estimate="lwr"), space, distance)
    # Its own trial has weight 1, the neighbours 1/2 and 1/5: pulled well below its single 100.
    assert 0 < found["00000000"].estimate < 60
    assert found["00000000"].mean == 100.0 and found["00000000"].trials == 1
    with pytest.raises(ValueError, match="genome space"):
        estimate_genomes(measurements, NoiseSettings(estimate="lwr"))


def test_no_trial_no_estimate_and_a_non_finite_trial_is_refused():
    assert estimate_genomes({}, SHRUNK) == {}
    assert estimate_genomes({"a": []}, SHRUNK) == {}
    with pytest.raises(ValueError, match="finite"):
        estimate_genomes({"a": [float("nan")]}, SHRUNK)


@pytest.mark.parametrize("candidates, budget", [(8, 60), (8, 10), (8, 7), (2, 5), (3, 100), (64, 600), (8, 17), (5, 5), (16, 1000)])
def test_the_halving_schedule_halves_the_field_and_never_plans_more_than_the_budget(candidates, budget):
    schedule = halving_schedule(candidates, budget)
    planned = sum(r.survivors * r.trials_each for r in schedule)
    assert 0 < planned <= budget
    assert schedule[0].survivors == min(candidates, budget)
    for earlier, later in zip(schedule, schedule[1:]):
        assert 2 <= later.survivors <= math.ceil(earlier.survivors / 2)  # halved, or cut further when the trials run short
    assert all(r.trials_each >= 1 for r in schedule)


def test_a_generous_budget_is_spent_whole_and_a_round_never_gets_fewer_trials_each_than_the_one_before():
    schedule = halving_schedule(8, 60)
    assert [(r.survivors, r.trials_each) for r in schedule] == [(8, 2), (4, 5), (2, 12)]
    assert sum(r.survivors * r.trials_each for r in schedule) == 60


def test_degenerate_races():
    assert halving_schedule(0, 10) == [] and halving_schedule(5, 0) == []
    assert [(r.survivors, r.trials_each) for r in halving_schedule(1, 9)] == [(1, 9)]


def test_settings_are_checked_and_the_presets_say_what_they_do():
    for bad in ({"estimate": "median"}, {"shrink_weight": -1}, {"race_fraction": 1.0}, {"race_candidates": 1}, {"remeasure_per_generation": 101}):
        with pytest.raises(ValueError):
            NoiseSettings(**bad)
    assert NOISE_PRESETS["off"].is_off and not NOISE_PRESETS["estimate"].is_off
    assert NOISE_PRESETS["race"].races and NOISE_PRESETS["race"].select_on == "trial"


# ---- drift calibration ---------------------------------------------------------------------


def _drifting_fleet(reference_every: int = 5, trials_per_robot: int = 60):
    """Robot 0 runs 20 % fast; robot 1 runs 20 % slow and loses another 0.5 % a trial. Genome values 300..600."""
    from evolution.noise import RobotTrial

    rng = np.random.default_rng(3)
    speed = {0: lambda t: 1.2, 1: lambda t: 0.8 * (1 - 0.005 * t)}
    trials, truth = [], []
    for t in range(trials_per_robot):
        for robot in (0, 1):
            if t % reference_every == 0:
                trials.append(RobotTrial(robot, t, 700 * speed[robot](t) * rng.normal(1, 0.03), True))
                truth.append(None)
            else:
                value = float(rng.uniform(300, 600))
                trials.append(RobotTrial(robot, t, value * speed[robot](t), False))
                truth.append(value)
    return trials, truth


def test_ratio_calibration_puts_every_robot_on_the_fleets_scale():
    from evolution.noise import calibrate

    trials, truth = _drifting_fleet()
    calibrated = calibrate(trials, "ratio", bandwidth=5.0)
    raw_ratio = [t.fitness / v for t, v in zip(trials, truth) if v is not None]
    calibrated_ratio = [c / v for c, v in zip(calibrated, truth) if v is not None]
    # Raw, the same genome counts 1.2x on one robot and 0.5-0.8x on the other; calibrated, every trial has one scale.
    assert max(raw_ratio) / min(raw_ratio) > 2.0
    assert max(calibrated_ratio) / min(calibrated_ratio) < 1.2  # what is left: 3 % noise per reference trial, lag at the ends
    assert np.std(calibrated_ratio) < 0.1 * np.std(raw_ratio)


def test_a_stuck_reference_trial_does_not_throw_the_calibration():
    from evolution.noise import RobotTrial, calibrate

    trials, truth = _drifting_fleet()
    stuck = next(i for i, t in enumerate(trials) if t.reference and t.robot == 0 and t.sequence == 30)
    trials[stuck] = RobotTrial(0, 30, 14.0, True)  # the hand-designed controller wedged from this start pose
    calibrated = calibrate(trials, "ratio", bandwidth=5.0)
    ratio = [c / v for c, v in zip(calibrated, truth) if v is not None]
    assert max(ratio) / min(ratio) < 1.2


def test_offset_calibration_and_robots_without_reference_trials():
    from evolution.noise import RobotTrial, calibrate

    trials = [RobotTrial(0, 0, 100.0, True), RobotTrial(1, 0, 60.0, True), RobotTrial(0, 1, 50.0, False), RobotTrial(1, 1, 10.0, False), RobotTrial(2, 0, 33.0, False)]
    # The fleet's level is the median of 100 and 60 = 80: robot 0 is +20, robot 1 is -20, robot 2 unknown.
    assert calibrate(trials, "offset", 5.0)[2:] == [30.0, 30.0, 33.0]
    assert calibrate(trials, "ratio", 5.0)[2:] == [40.0, pytest.approx(40 / 3), 33.0]
    assert calibrate([RobotTrial(0, 0, 5.0, False)], "ratio", 5.0) == [5.0]
    with pytest.raises(ValueError, match="both reference_genome and calibrate_every"):
        NoiseSettings(calibrate_every=5)


def test_the_outcome_estimate_shrinks_a_genomes_chance_of_working_and_models_what_working_trials_give():
    """issue 26: a good genome whose one trial wedged is not sunk by it; a genome that wedges every time is."""
    space = BitStrings(8)
    keys = ["11110000", "11110001", "00001111", "00001110"]
    measurements = {keys[0]: [800.0, 0.0], keys[1]: [780.0], keys[2]: [0.0, 0.0, 0.0], keys[3]: [300.0]}
    settings = NoiseSettings(estimate="outcome", outcome_prior_trials=4.0)
    found = estimate_genomes(measurements, settings, space, HammingDistance(8), failed_at_most=2.0)
    rate = 3 / 7  # trials that worked, of all
    p_good = (1 + 4 * rate) / (2 + 4)
    p_wedger = (0 + 4 * rate) / (3 + 4)
    assert p_wedger < p_good
    lwr = estimate_genomes({k: [x for x in v if x > 2.0] for k, v in measurements.items() if any(x > 2.0 for x in v)},
                           NoiseSettings(estimate="lwr"), space, HammingDistance(8))
    assert found[keys[0]].estimate == pytest.approx(p_good * lwr[keys[0]].estimate)  # failed trials give 0 here
    assert found[keys[0]].estimate > found[keys[2]].estimate and found[keys[0]].mean == 400.0
    with pytest.raises(ValueError, match="failed-trial threshold"):
        estimate_genomes(measurements, settings, space, HammingDistance(8))
