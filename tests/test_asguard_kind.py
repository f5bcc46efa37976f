"""The asguard-gait kind: seed eq. 2.8 / Table 2.2, the controller of Fig. 2.2, the experiments, the IMU chain."""

from __future__ import annotations

import math

import pytest

from robot_kinds import get_kind
from robot_kinds import asguard_gait as ag
from robot_kinds.asguard_imu import VerticalDeviationFilter, chain_gain, contact_frequency_hz, mean_absolute_deviation_mm
from evolution.direction import Direction
from evolution.genomes import GenomeError

# Seed Table 2.2: Fr, nu, omega_max,c, omega_max,n, as printed.
TABLE_2_2 = [
    (0.08, 0.346, 2.175, 2.900),
    (0.24, 0.600, 3.767, 5.023),
    (0.40, 0.774, 4.863, 6.484),
    (0.56, 0.916, 5.754, 7.672),
    (0.80, 1.095, 6.878, 9.170),
    (1.20, 1.341, 8.423, 11.231),
    (1.60, 1.548, 9.727, 12.969),
    (2.00, 1.731, 10.875, 14.499),
]


@pytest.mark.parametrize("froude, nu, omega_c, omega_n", TABLE_2_2)
def test_eq_2_8_reproduces_table_2_2(froude, nu, omega_c, omega_n):
    assert round(ag.revolution_frequency(froude), 3) == nu
    assert ag.omega_max_for_froude(froude, "c") == pytest.approx(omega_c, abs=1e-3)
    assert ag.omega_max_for_froude(froude, "n") == pytest.approx(omega_n, abs=1e-3)


def test_mode_n_averages_three_quarters_of_omega_max_as_the_seed_scales_it():
    assert ag.mean_speed_fraction(ag.MODES["n"]) == pytest.approx(0.75, abs=1e-9)
    assert ag.mean_speed_fraction(ag.MODES["c"]) == pytest.approx(1.0)


def test_the_controller_profile_passes_its_breakpoints_and_interpolates_linearly_with_the_wrap():
    profile = ag.GaitProfile(omega_1=0.2, omega_2=0.8, phi_1=0.25, phi_2=0.75)
    assert profile.speed_fraction(0.25) == pytest.approx(0.2)
    assert profile.speed_fraction(0.75) == pytest.approx(0.8)
    assert profile.speed_fraction(0.5) == pytest.approx(0.5)  # halfway between the points
    # The wrap: from phi_2 = 0.75 round to phi_1 + 1 = 1.25, 0.8 falls back to 0.2.
    assert profile.speed_fraction(1.0) == pytest.approx(0.5)
    assert profile.speed_fraction(0.0) == pytest.approx(0.5)
    assert profile.speed_fraction(0.875) == pytest.approx(0.65)
    # The same curve one segment later: the controller is defined per fifth of a revolution.
    assert profile.speed_fraction(1.5) == pytest.approx(profile.speed_fraction(0.5))


def test_breakpoints_in_either_order_give_the_same_curve():
    a = ag.GaitProfile(omega_1=0.2, omega_2=0.8, phi_1=0.25, phi_2=0.75)
    b = ag.GaitProfile(omega_1=0.8, omega_2=0.2, phi_1=0.75, phi_2=0.25)
    assert all(a.speed_fraction(x / 40) == pytest.approx(b.speed_fraction(x / 40)) for x in range(40))


def test_a_zero_speed_is_floored_so_a_wheel_never_stops_for_good():
    profile = ag.GaitProfile(omega_1=0.0, omega_2=0.0, phi_1=0.1, phi_2=0.6)
    assert profile.speed_fraction(0.3) == ag.OMEGA_FLOOR_FRACTION


def test_wheel_speed_is_scaled_by_omega_max_per_leg_segment():
    gait = ag.Gait((0.5, 1.0, 0.0, 0.5, 0.0, 0.0, 0.0), omega_max=10.0)
    assert gait.wheel_speed(0.0) == pytest.approx(5.0)
    assert gait.wheel_speed(ag.SEGMENT_RAD / 2) == pytest.approx(10.0)  # mode_n is fastest at pi/5
    assert gait.wheel_speed(ag.SEGMENT_RAD * 3.5) == pytest.approx(10.0)


def test_reference_angles_keep_the_relative_phases_as_time_shifts():
    """Every wheel follows the same autonomous ODE, so a phase offset at t=0 stays a constant time lag (seed 2.2.2)."""
    gait = ag.Gait((0.5, 1.0, 0.0, 0.5, 0.5, 0.25, 0.75), omega_max=6.0)
    angles = ag.ReferenceAngles(gait)
    assert angles.angles["fl"] == 0.0 and angles.angles["fr"] == pytest.approx(0.5 * ag.SEGMENT_RAD)
    dt = 0.002
    history = []
    for _ in range(3000):
        angles.step(dt)
        history.append(dict(angles.angles))
    # When the front-left wheel passes an angle, front-right passed it a fixed time earlier.
    def crossing(wheel, angle):
        return next(i for i, h in enumerate(history) if h[wheel] >= angle)
    lags = [crossing("fl", k * ag.SEGMENT_RAD + 0.6 * ag.SEGMENT_RAD) - crossing("fr", k * ag.SEGMENT_RAD + 0.6 * ag.SEGMENT_RAD) for k in (2, 5, 8)]
    assert max(lags) - min(lags) <= 1  # steps of 2 ms


def test_the_distance_experiment_evolves_seven_parameters_and_maximises():
    kind = get_kind("asguard-gait")
    options = kind.parse_options({})
    assert options == {"experiment": "distance", "omega_max": pytest.approx(4 * math.pi), "trial_variation": "none"}
    assert kind.genome_space(options).dimension == 7
    assert kind.direction(options) is Direction.MAXIMIZE
    assert kind.fitness_name(options) == "distance_m"
    assert kind.trial_seconds_default == 10.0


def test_the_vertical_experiment_evolves_three_phases_with_table_2_1_fixed_and_minimises():
    kind = ag.KIND
    options = kind.parse_options({"experiment": "vertical", "mode": "n", "froude": 0.56})
    assert kind.genome_space(options).dimension == 3
    assert kind.direction(options) is Direction.MINIMIZE
    gait = kind.gait([0.5, 0.25, 0.75], options)
    assert gait.params == (0.5, 1.0, 0.0, 0.5, 0.5, 0.25, 0.75)
    assert gait.omega_max == pytest.approx(7.672, abs=1e-3)
    rows = kind.decode([0.5, 0.25, 0.75], options)
    assert [r["parameter"] for r in rows] == list(ag.GAIT_PARAMETERS)
    assert "phase_fr" in kind.format_table([0.5, 0.25, 0.75], options)


@pytest.mark.parametrize(
    "raw, message",
    [
        ({"experiment": "sprint"}, "experiment"),
        ({"experiment": "vertical", "mode": "x"}, "mode"),
        ({"experiment": "vertical", "froude": float("nan")}, "froude"),
        ({"experiment": "vertical", "froude": 40}, "froude"),
        ({"experiment": "distance", "mode": "c"}, "unknown kind_options"),
        ({"experiment": "distance", "omega_max": True}, "omega_max"),
        ({"trial_variation": "field"}, "trial_variation must be one of"),
        ({"experiment": "vertical", "trial_variation": 1}, "trial_variation"),
    ],
)
def test_bad_kind_options_are_refused_naming_the_option(raw, message):
    with pytest.raises(ValueError, match=message):
        ag.KIND.parse_options(raw)


def test_a_malformed_gait_genome_is_refused_naming_the_coordinate():
    options = ag.KIND.parse_options({})
    with pytest.raises(GenomeError, match=r"genome\[2\]"):
        ag.KIND.validate_genome([0.1, 0.2, float("nan"), 0.1, 0.1, 0.1, 0.1], options)
    with pytest.raises(GenomeError, match="7 coordinates"):
        ag.KIND.validate_genome([0.1] * 3, options)
    with pytest.raises(GenomeError):
        ag.validate_gait_params([0.1] * 6 + [1.5])


def test_the_imu_chain_recovers_a_sinusoidal_bounce_within_a_few_percent_despite_bias():
    f, amplitude, rate = 4.0, 0.01, 500.0
    chain = VerticalDeviationFilter(rate, contact_hz=f)
    for n in range(int(10 * rate)):
        t = n / rate
        chain.add(-amplitude * (2 * math.pi * f) ** 2 * math.sin(2 * math.pi * f * t) + 0.1)
    truth = 1000 * amplitude * 2 / math.pi  # mean |sin| = 2/pi
    assert chain.deviation_mm() == pytest.approx(truth, rel=0.05)
    assert chain_gain(f, 0.4 * f) == pytest.approx(0.80, abs=0.01)


def test_the_imu_chain_memory_is_fixed_however_long_the_trial():
    chain = VerticalDeviationFilter(200.0, contact_hz=3.0)
    for n in range(200 * 60):  # a minute
        chain.add(math.sin(n / 10))
    assert len(chain.buffer) <= 2048


def test_contact_frequency_of_a_uniform_gait_is_five_contacts_per_revolution():
    gait = ag.Gait((1.0, 1.0, 0.0, 0.5, 0, 0, 0), omega_max=2 * math.pi)  # one revolution per second
    assert contact_frequency_hz(gait) == pytest.approx(5.0)


def test_eq_2_5_in_mm_equals_the_seeds_sum_over_1000_samples_in_metres():
    heights = [0.1 + 0.002 * math.sin(i / 7) for i in range(1000)]
    mean = sum(heights) / 1000
    assert mean_absolute_deviation_mm(heights) == pytest.approx(sum(abs(mean - z) for z in heights))
