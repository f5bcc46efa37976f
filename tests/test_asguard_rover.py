"""The MuJoCo AsGuard-like rover (sim_fallback.asguard): model facts and the simulated trial.

Six short MuJoCo trials in all (3 s each where the claim allows; ~0.1 s of
wall time apiece), shared through module fixtures.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from robot_kinds.asguard_gait import DISTANCE_OMEGA_MAX, LEG_LENGTH_M, LEGS_PER_WHEEL, MODES, PRONK, TROT, WHEELS, Gait, omega_max_for_froude
from robot_kinds.asguard_imu import SETTLE_SECONDS
from sim_fallback.asguard import RoverSettings, RoverSimulation, RoverTrial, StepSchedule, rover_model, simulate_trial
from sim_fallback.asguard.model import TOTAL_MASS_KG, wheel_actuator, wheel_joint
from sim_fallback.asguard.rover import VARIATIONS

SHORT_TRIAL_S = 3.0
STAGGERED = (0.25, 0.5, 0.75)  # every wheel a quarter step after the last
# Found by a random search at the kind's largest omega_max (30 rad/s): it
# tips over within half a second.  Chaotic, so pinned to this MuJoCo build.
FALLING_GAIT = Gait((0.74, 0.58, 0.43, 0.88, 0.41, 0.92, 0.07), 30.0)


def slow_gait(phases: tuple[float, float, float]) -> Gait:
    return Gait((*MODES["c"], *phases), omega_max_for_froude(0.08))


@pytest.fixture(scope="module")
def slow_trials() -> dict[str, RoverTrial]:
    gaits = {"pronk": PRONK, "trot": TROT, "staggered": STAGGERED}
    return {name: simulate_trial(slow_gait(phases), SHORT_TRIAL_S, record=True) for name, phases in gaits.items()}


def com_amplitude_mm(trial: RoverTrial) -> float:
    """Half the peak-to-peak COM height once settled (seed Fig. 3.8's amplitude)."""
    heights = [z for t, z in trial.com_heights if t >= SETTLE_SECONDS]
    return 1000.0 * (max(heights) - min(heights)) / 2


def test_compiled_model_weighs_the_seeds_9_6_kg():
    assert sum(rover_model().body_mass) == pytest.approx(TOTAL_MASS_KG, abs=1e-9)
    assert TOTAL_MASS_KG == 9.6


def test_every_leg_reaches_the_kinds_leg_length_and_wheels_start_in_double_stance():
    model = rover_model()
    for wheel in WHEELS:
        body = model.body(f"wheel_{wheel}").id
        feet = [model.geom(f"{wheel}_foot{k}") for k in range(LEGS_PER_WHEEL)]
        for foot in feet:
            assert model.geom_bodyid[foot.id] == body
            # hub to foot centre + foot radius: the h of seed eq. 2.8
            assert np.linalg.norm(foot.pos) + foot.size[0] == pytest.approx(LEG_LENGTH_M, abs=1e-9)
        lowest_two = sorted(foot.pos[2] for foot in feet)[:2]
        assert lowest_two[0] == pytest.approx(lowest_two[1], abs=1e-9)  # angle 0: two feet down (seed 2.1.6)
        assert list(model.jnt_axis[model.joint(wheel_joint(wheel)).id]) == [0, 1, 0]


def test_com_swing_orders_pronk_above_trot_above_the_staggered_gait(slow_trials):
    amplitudes = {name: com_amplitude_mm(trial) for name, trial in slow_trials.items()}
    assert amplitudes["pronk"] > amplitudes["trot"] > amplitudes["staggered"]  # seed Fig. 3.8: ~15 > ~3.5 > < 1.5 mm
    deviations = {name: trial.com_deviation_mm for name, trial in slow_trials.items()}
    assert deviations["pronk"] > deviations["trot"] > deviations["staggered"]
    assert not any(trial.fallen for trial in slow_trials.values())


def test_board_estimate_follows_the_imu_point_for_a_pronk(slow_trials):
    pronk = slow_trials["pronk"]
    # The pronk's bounce sits at the contact frequency, where the filter's gain correction is exact.
    assert pronk.imu_deviation_mm == pytest.approx(pronk.imu_point_deviation_mm, rel=0.2)


def test_telemetry_streams_at_the_telemetry_rate(slow_trials):
    telemetry = slow_trials["trot"].telemetry
    settings = RoverSettings()
    assert len(telemetry) == round(SHORT_TRIAL_S * settings.telemetry_rate_hz)
    step = round(settings.imu_rate_hz / settings.telemetry_rate_hz)
    assert [index for index, _, _ in telemetry] == list(range(0, len(telemetry) * step, step))
    accelerations = [a for _, a, _ in telemetry]
    assert all(math.isfinite(a) for a in accelerations) and max(map(abs, accelerations)) > 0.1
    assert max(abs(roll) for _, _, roll in telemetry) < 0.3  # the rear body's passive roll stays small on flat ground


def test_all_ones_gait_at_two_revolutions_per_second_drives_forward_several_metres():
    trial = simulate_trial(Gait((1.0,) * 7, DISTANCE_OMEGA_MAX), SHORT_TRIAL_S)
    # No-slip bound: 2 rev/s * 5 steps * kappa ~ 2.2 m/s; the robot hops and slips some.
    assert 3.0 < trial.distance_m < 7.0
    assert not trial.fallen and trial.seconds == pytest.approx(SHORT_TRIAL_S)


def test_stepwise_advance_and_an_abort_match_simulate_trial_bit_for_bit(slow_trials):
    simulation = RoverSimulation(slow_gait(PRONK), seed=0, seconds=SHORT_TRIAL_S, record=True)
    streamed = []
    for chunk in (0.0137, 0.5, 0.25, 0.7363):  # fractions of a step carry over
        streamed += simulation.advance(chunk)
    aborted = simulation.result()  # what a board reports if told to stop now
    assert aborted.seconds == pytest.approx(1.5) and not simulation.finished
    while not simulation.finished:
        streamed += simulation.advance(0.2)
    assert simulation.advance(1.0) == []  # nothing after the end
    whole = slow_trials["pronk"]
    assert simulation.result() == whole  # same gait and seed: identical, to the last bit
    assert streamed == whole.telemetry
    assert whole.com_heights[: len(aborted.com_heights)] == aborted.com_heights


def test_the_seed_moves_only_the_imu_noise(slow_trials):
    other_seed = RoverSimulation(slow_gait(PRONK), seed=1, seconds=SHORT_TRIAL_S).advance(0.2)
    same_seed = slow_trials["pronk"].telemetry[: len(other_seed)]
    assert [roll for _, _, roll in other_seed] == [roll for _, _, roll in same_seed]  # the physics is untouched
    assert [a for _, a, _ in other_seed] != [a for _, a, _ in same_seed]


def test_lab_variation_makes_each_trial_of_a_gait_its_own_and_the_seed_alone_decides_it():
    gait = Gait((1.0,) * 7, DISTANCE_OMEGA_MAX)
    lab = RoverSettings.for_variation("lab")
    varied = [simulate_trial(gait, SHORT_TRIAL_S, settings=lab, seed=seed).distance_m for seed in range(4)]
    assert len(set(varied)) == 4  # start heading, friction, motor gains and encoder zeros differ per trial
    assert simulate_trial(gait, SHORT_TRIAL_S, settings=lab, seed=2).distance_m == varied[2]
    plain = simulate_trial(gait, SHORT_TRIAL_S)
    assert RoverSettings.for_variation("none") == RoverSettings()
    assert simulate_trial(gait, SHORT_TRIAL_S, seed=3).distance_m == plain.distance_m  # without it the seed moves only the IMU
    assert all(0.5 * plain.distance_m < d < 1.5 * plain.distance_m for d in varied)  # a lab's spread, not another robot
    assert rover_model().geom_friction[0, 0] == 0.3  # the cached model every other trial uses is untouched


def test_a_gap_in_motor_gains_weakens_every_wheel_servo_by_its_mean_and_a_mean_of_one_changes_nothing():
    """bench/sim_informed.py's "real" rover: its servos are not the model's."""
    gait = Gait((1.0,) * 7, DISTANCE_OMEGA_MAX)
    lab = VARIATIONS["lab"]
    assert dataclasses.replace(lab, motor_gain_mean=1.0) == lab  # the lab preset is unchanged by the new field
    still = dataclasses.replace(lab, motor_gain_sd=0.0, heading_sd_deg=0.0, start_angle_sd_rad=0.0, friction_range=(0.3, 0.3))
    weaker = dataclasses.replace(still, motor_gain_mean=0.8)
    model, gapped = (RoverSimulation(gait, seed=4, seconds=SHORT_TRIAL_S, settings=RoverSettings(variation=v))._model for v in (still, weaker))
    wheels = [model.actuator(wheel_actuator(w)).id for w in WHEELS]
    assert gapped.actuator_gainprm[wheels, 0] == pytest.approx(0.8 * model.actuator_gainprm[wheels, 0])
    assert gapped.actuator_biasprm[wheels, 1:3] == pytest.approx(0.8 * model.actuator_biasprm[wheels, 1:3])
    assert simulate_trial(gait, SHORT_TRIAL_S, settings=RoverSettings(variation=weaker), seed=4).distance_m != \
        simulate_trial(gait, SHORT_TRIAL_S, settings=RoverSettings(variation=still), seed=4).distance_m


def test_a_gait_that_tips_the_robot_over_reports_fallen_and_stops_early():
    trial = simulate_trial(FALLING_GAIT, SHORT_TRIAL_S)
    assert trial.fallen
    assert trial.seconds < SHORT_TRIAL_S


def test_schedule_needs_whole_steps_per_imu_sample_and_telemetry_frame():
    schedule = StepSchedule.from_settings(RoverSettings(timestep=0.001))
    assert (schedule.steps_per_imu_sample, schedule.imu_samples_per_telemetry, schedule.steps_per_record) == (2, 2, 10)
    with pytest.raises(ValueError, match="IMU period"):
        StepSchedule.from_settings(RoverSettings(imu_rate_hz=300.0))
    with pytest.raises(ValueError, match="telemetry"):
        StepSchedule.from_settings(RoverSettings(telemetry_rate_hz=200.0))
