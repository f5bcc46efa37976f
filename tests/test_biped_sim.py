"""The MuJoCo five-link biped (sim_fallback.biped): model facts, the robot's limits and energy, and whole trials.

Real MuJoCo throughout.  The physics tests hang the robot in the air with
gravity off, so that nothing but the actuators does work; the trial tests
run a handful of short trials (~0.1 s of wall time apiece).
"""

from __future__ import annotations

import math
import threading

import mujoco
import numpy as np
import pytest

from robot_kinds import biped as kinds
from robot_kinds.biped import ACTUATORS, ENERGY_BUDGET_J, TIME_STEP_S, TORQUE_LIMIT_NM, TORQUE_RATE_LIMIT_NM_S, BipedController
from evolution.fsm import Fsm, State, linear_fsm
from evolution.genomes import GenomeError
from sim_fallback.biped import BipedBody, TrialInterrupted, biped_model, simulate_trial
from sim_fallback.biped import model as biped
from sim_fallback.biped.trial import BALANCE_START_ANGLES, WALK_START_ANGLES

WALK_SPACE = kinds.WALK.genome_space({})
BALANCE_SPACE = kinds.BALANCE.genome_space({})
UPRIGHT = (0.0, 0.0, 0.0, 0.0, 0.0)
MAX_CHANGE = TORQUE_RATE_LIMIT_NM_S * TIME_STEP_S


def holding_genome(angles, kp: float = kinds.KP_REFERENCE, kd: float = kinds.KD_REFERENCE) -> dict:
    """One state that holds a posture with the seed's centre gains, no transitions."""
    return WALK_SPACE.to_json(Fsm((State(kinds.reference_state(angles, kp, kd)),)))


ZERO_TORQUE_GENOME = holding_genome(UPRIGHT, kp=0.0, kd=0.0)


@pytest.fixture
def floating() -> BipedBody:
    """The biped at rest, upright, half a metre above the floor with gravity off."""
    body = BipedBody(biped_model(gravity=False))
    body.place(UPRIGHT, clearance_m=0.5)
    return body


def kinetic_energy(body: BipedBody) -> float:
    out = np.zeros(body.model.nv)
    mujoco.mj_mulM(body.model, body.data, out, body.data.qvel)
    return 0.5 * float(body.data.qvel @ out)


def torques(**named: float) -> list[float]:
    return [named.get(name, 0.0) for name in ACTUATORS]


def foot_x_from_hip(body: BipedBody, leg: int) -> float:
    mujoco.mj_forward(body.model, body.data)
    return float(body.data.geom_xpos[body.model.geom(biped.foot_geom(leg)).id][0] - body.hip[0])


# ---- the model ------------------------------------------------------------------------------


def test_model_weighs_50_kg_with_the_hip_0_795_m_above_the_soles():
    model = biped_model()
    assert sum(model.body_mass) == pytest.approx(biped.TOTAL_MASS_KG, abs=1e-9)
    assert biped.STANDING_HIP_HEIGHT_M == pytest.approx((0.245 + 0.285) * 1.5)
    body = BipedBody()
    body.place(UPRIGHT)
    for leg in biped.LEGS:
        foot = body.data.geom_xpos[model.geom(biped.foot_geom(leg)).id]
        assert foot[2] == pytest.approx(biped.FOOT_RADIUS_M, abs=1e-12)  # the sphere rests on the floor
    assert body.hip[1] == pytest.approx(biped.STANDING_HIP_HEIGHT_M, abs=1e-12)
    assert [model.actuator(i).name for i in range(model.nu)] == list(ACTUATORS)


def test_positive_hip_angle_puts_the_foot_forward_and_positive_hip_torque_swings_it_there(floating):
    floating.place((0.3, 0.3, 0.0, 0.0, 0.0), clearance_m=0.5)  # leg 1 straight, 0.3 rad forward
    assert foot_x_from_hip(floating, 1) == pytest.approx((biped.SHANK_LENGTH_M - biped.FOOT_RADIUS_M + biped.THIGH_LENGTH_M) * math.sin(0.3))
    floating.place(UPRIGHT, clearance_m=0.5)
    for _ in range(20):
        floating.control_step(torques(hip_1=MAX_CHANGE))
    angles, *_ = floating.link_state()
    assert angles[1] > 0.05  # thigh 1 swings forward
    assert angles[4] < 0.0  # and the torso, reacting, tips forward


def test_a_bent_knee_is_negative_and_the_knee_cannot_hyperextend(floating):
    floating.data.qpos[floating.at.knee[0]] = -0.5
    mujoco.mj_forward(floating.model, floating.data)
    angles, *_ = floating.link_state()
    assert angles[0] - angles[1] == pytest.approx(-0.5)  # knee = shank - thigh
    assert foot_x_from_hip(floating, 1) < -0.1  # the foot goes back
    for _ in range(100):
        floating.control_step(torques(knee_1=30.0))  # straighten it, and keep pushing
    assert floating.data.qpos[floating.at.knee[0]] < 0.02  # a soft limit: 30 Nm presses it under a degree past 0


def test_positive_torso_angle_leans_back(floating):
    floating.place((0.0, 0.0, 0.0, 0.0, 0.3), clearance_m=0.5)
    angles, *_ = floating.link_state()
    assert angles == pytest.approx([0.0, 0.0, 0.0, 0.0, 0.3])  # absolute angles: the legs still hang straight down
    assert floating.data.qpos[floating.at.hip[0]] == pytest.approx(-0.3)  # hip = thigh - torso
    assert floating.link_point("torso", 0.4)[0] - floating.hip[0] == pytest.approx(-0.4 * math.sin(0.3))


# ---- limits and energy ----------------------------------------------------------------------


@pytest.mark.parametrize("integrator, tolerance", [("RK4", 1e-7), ("implicitfast", 1e-2)])
def test_energy_is_exactly_the_held_torques_work_and_equals_the_kinetic_energy_gained(integrator, tolerance):
    body = BipedBody(mujoco.MjModel.from_xml_string(biped.biped_mjcf(gravity=False, integrator=integrator)))
    body.place((-0.3, 0.0, 0.0, -0.3, 0.0), clearance_m=0.5)  # knees bent: off their limits
    start = float(body.data.qpos[body.at.hip[0]])
    for _ in range(40):
        body.control_step(torques(hip_1=MAX_CHANGE))  # reached in the first step, then constant
        assert body.data.nefc == 0  # no joint limit, no contact: the hip motor alone does work
    turned = float(body.data.qpos[body.at.hip[0]]) - start
    assert turned > 0.5
    assert body.energy_j == pytest.approx(MAX_CHANGE * turned, rel=1e-12)
    # Kinetic energy: what the trial's integrator (implicitfast, first order) conserves to 0.5 % here; RK4 to 1e-9.
    assert kinetic_energy(body) == pytest.approx(body.energy_j, rel=tolerance)


def test_a_step_request_reaches_full_torque_after_14_steps(floating):
    delivered = [floating.control_step(torques(knee_2=-1000.0))[ACTUATORS.index("knee_2")] for _ in range(16)]
    steps_to_full = math.ceil(TORQUE_LIMIT_NM / MAX_CHANGE)
    assert steps_to_full == 14
    assert delivered[: steps_to_full - 1] == pytest.approx([-MAX_CHANGE * (n + 1) for n in range(steps_to_full - 1)])
    assert delivered[steps_to_full - 1 :] == [-TORQUE_LIMIT_NM] * 3


def test_torque_and_rate_limits_hold_on_every_step_of_a_violent_fsm():
    rng = np.random.default_rng(5)
    stiff = Fsm(tuple(State(tuple(-800.0 if k % 4 == 0 else x for k, x in enumerate(s.variables)), s.transitions) for s in linear_fsm(WALK_SPACE, WALK_SPACE.reference_states, rng).states))
    controller, body = BipedController(stiff), BipedBody()
    body.place(WALK_START_ANGLES)
    previous = [0.0] * len(ACTUATORS)
    saturated = 0
    for _ in range(300):
        angles, rates, _, _ = body.link_state()
        delivered = body.control_step(controller.step(angles, rates).requested)
        for now, before in zip(delivered, previous):
            assert abs(now) <= TORQUE_LIMIT_NM
            assert abs(now - before) <= MAX_CHANGE + 1e-9
        saturated += any(abs(t) == TORQUE_LIMIT_NM for t in delivered)
        previous = delivered
    assert saturated > 0  # the limit was really exercised


def test_an_impulse_changes_the_robots_momentum_by_exactly_that_impulse(floating):
    floating.apply_impulse("thigh_2", 0.18, (-12.0, 3.0))
    mujoco.mj_forward(floating.model, floating.data)
    mujoco.mj_subtreeVel(floating.model, floating.data)
    momentum = biped.TOTAL_MASS_KG * floating.data.subtree_linvel[floating.model.body(biped.TORSO_BODY).id]
    assert momentum[[0, 2]] == pytest.approx([-12.0, 3.0], abs=1e-9)


# ---- whole trials ---------------------------------------------------------------------------


def test_a_standing_fsm_stands_the_whole_walk_trial_and_goes_nowhere():
    result = simulate_trial(kinds.WALK_KIND, holding_genome(WALK_START_ANGLES), 6.0)
    assert result.raw["end"] == "time" and not result.raw["fallen"]
    assert result.raw["duration_s"] == pytest.approx(6.0)
    assert abs(result.fitness) < 0.01
    assert result.raw["states_visited"] == [1] and result.raw["transitions_taken"] == 0


def test_an_fsm_with_no_torques_falls_and_ends_the_trial_early():
    result = simulate_trial(kinds.WALK_KIND, ZERO_TORQUE_GENOME, 6.0)
    assert result.raw["end"] == "fall" and result.raw["fallen"]
    assert result.raw["duration_s"] < 1.0
    assert result.raw["energy_j"] == 0.0
    assert result.fitness == result.raw["distance_m"]


def test_a_trial_ends_when_500_j_are_used():
    result = simulate_trial(kinds.WALK_KIND, holding_genome(kinds.WALK_REFERENCE_ANGLES[0], kp=-800.0, kd=0.0), 6.0)
    assert result.raw["end"] == "energy"
    assert ENERGY_BUDGET_J <= result.raw["energy_j"] < ENERGY_BUDGET_J + 20.0
    assert result.raw["duration_s"] < 6.0


def test_the_replay_is_50_hz_with_1_based_states():
    genome = WALK_SPACE.to_json(linear_fsm(WALK_SPACE, WALK_SPACE.reference_states, np.random.default_rng(2)))
    result = simulate_trial(kinds.WALK_KIND, genome, 1.0, record=True)
    replay = result.replay
    assert replay["t"][:3] == [0.0, 0.02, 0.04]
    assert set(replay["angles"]) == set(kinds.LINKS)
    n = len(replay["t"])
    assert all(len(series) == n for series in (*replay["angles"].values(), replay["state"], replay["hip_x"], replay["hip_z"]))
    assert min(replay["state"]) == 1 and set(replay["state"]) <= set(result.raw["states_visited"])
    assert simulate_trial(kinds.WALK_KIND, genome, 1.0).replay is None


def test_balance_pushes_come_at_0_8_1_4_and_2_0_s_and_holding_beats_no_torque():
    holding = simulate_trial(kinds.BALANCE_KIND, holding_genome(kinds.BALANCE_DESIRED_ANGLES), 3.6, record=True)
    assert [p["t_s"] for p in holding.raw["pushes"]] == list(kinds.BALANCE_PERTURBATION_TIMES_S)
    assert [p["link"] for p in holding.replay["pushes"]] == list(kinds.BALANCE_PUSH_LINKS)
    # Each push shows in the record as a sudden change of some link's rate (the record is 50 Hz).
    t = np.array(holding.replay["t"])
    rates = np.array([np.diff(holding.replay["angles"][link]) / np.diff(t) for link in kinds.LINKS])
    for push_time in kinds.BALANCE_PERTURBATION_TIMES_S:
        i = int(np.searchsorted(t, push_time - 1e-9))
        assert t[i] == pytest.approx(push_time)
        assert np.max(np.abs(rates[:, i] - rates[:, i - 2])) > 0.5  # rad/s, just after vs. just before
        assert np.max(np.abs(rates[:, i - 2] - rates[:, i - 4])) < 0.2  # while before it, nothing happened
    limp = simulate_trial(kinds.BALANCE_KIND, ZERO_TORQUE_GENOME, 3.6)
    assert limp.raw["fallen"] and limp.raw["pushes"] == []
    assert limp.fitness < holding.fitness
    # A fall counts the time left at the fixed large deviation.
    assert limp.raw["integrated_deviation_rad_s"] > math.pi / 2 * (3.6 - 0.6) - 1e-9
    assert holding.fitness == pytest.approx(1.0 / (kinds.BALANCE_DEVIATION_FLOOR + holding.raw["integrated_deviation_rad_s"]))


def test_push_scale_multiplies_the_balance_pushes_and_zero_leaves_them_out():
    genome = holding_genome(kinds.BALANCE_DESIRED_ANGLES)
    nominal = simulate_trial(kinds.BALANCE_KIND, genome, 3.6)
    harder = simulate_trial(kinds.BALANCE_KIND, genome, 3.6, push_scale=1.5)
    none = simulate_trial(kinds.BALANCE_KIND, genome, 3.6, push_scale=0.0)
    assert [p["impulse_ns"] for p in harder.raw["pushes"]] == [[1.5 * x, 1.5 * z] for x, z in kinds.BALANCE_PUSH_IMPULSES_NS]
    assert [p["impulse_ns"] for p in none.raw["pushes"]] == [[0.0, 0.0]] * 3
    assert nominal.raw["integrated_deviation_rad_s"] < harder.raw["integrated_deviation_rad_s"]  # harder pushes, a larger deviation
    assert simulate_trial(kinds.BALANCE_KIND, genome, 3.6, push_scale=1.0).raw == nominal.raw
    for bad in (-0.1, math.nan, math.inf):
        with pytest.raises(ValueError, match="push_scale"):
            simulate_trial(kinds.BALANCE_KIND, genome, 3.6, push_scale=bad)


def test_energy_weight_prices_the_actuators_joules_as_deviation_and_changes_nothing_else():
    """biped-balance's kind_options.energy_weight (issue 30): 1 / (floor + deviation + weight x joules); 0 is the seed's fitness."""
    from robot_clients.backend import TrialSpec
    from robot_clients.backends import create_backend

    genome = holding_genome(kinds.BALANCE_DESIRED_ANGLES)
    plain = simulate_trial(kinds.BALANCE_KIND, genome, 3.6)
    priced = simulate_trial(kinds.BALANCE_KIND, genome, 3.6, energy_weight=5e-4)
    assert priced.raw == plain.raw and plain.raw["energy_j"] > 10  # the same trial, only scored otherwise
    expected = 1.0 / (kinds.BALANCE_DEVIATION_FLOOR + plain.raw["integrated_deviation_rad_s"] + 5e-4 * plain.raw["energy_j"])
    assert priced.fitness == pytest.approx(expected) and priced.fitness < plain.fitness
    assert simulate_trial(kinds.BALANCE_KIND, genome, 3.6, energy_weight=0.0).fitness == plain.fitness
    assert kinds.BALANCE.parse_options(None) == {} and kinds.BALANCE.parse_options({"energy_weight": 1e-3}) == {"energy_weight": 1e-3}
    for bad in (-1e-4, 0.02, math.nan, True, "5e-4"):
        with pytest.raises(ValueError, match="energy_weight"):
            kinds.BALANCE.parse_options({"energy_weight": bad})
    with pytest.raises(ValueError, match="unknown kind_options"):
        kinds.BALANCE.parse_options({"energy": 1e-3})
    with pytest.raises(ValueError, match="takes no kind_options"):
        simulate_trial(kinds.WALK_KIND, genome, 3.6, energy_weight=1e-3)  # walking is scored by distance on a budget
    # The simulated robot scores a run's trial as its kind_options say.
    backend = create_backend("sim-biped", {})
    spec = TrialSpec(1, 1, kinds.BALANCE_KIND, genome, 3.6, 0, kind_options={"energy_weight": 5e-4})
    assert backend.run_trial(spec, lambda *_: None, threading.Event()).fitness == priced.fitness


def test_balance_starts_with_both_feet_on_the_floor():
    body = BipedBody()
    body.place(BALANCE_START_ANGLES)
    heights = [body.data.geom_xpos[body.model.geom(biped.foot_geom(leg)).id][2] - biped.FOOT_RADIUS_M for leg in biped.LEGS]
    assert min(heights) == pytest.approx(0.0, abs=1e-12) and max(heights) < 0.001


def test_a_bad_genome_raises_genome_error():
    with pytest.raises(GenomeError):
        simulate_trial(kinds.WALK_KIND, {"states": []}, 1.0)
    bad = holding_genome(UPRIGHT)
    bad["states"][0]["variables"][0] = 5.0  # K_p must be <= 0
    with pytest.raises(GenomeError):
        simulate_trial(kinds.BALANCE_KIND, bad, 1.0)


def test_abort_stops_a_trial_promptly_and_progress_reports_simulated_seconds():
    abort = threading.Event()
    seen: list[float] = []

    def progress(seconds: float) -> None:
        seen.append(seconds)
        if seconds >= 1.0:
            abort.set()

    with pytest.raises(TrialInterrupted):
        simulate_trial(kinds.WALK_KIND, holding_genome(WALK_START_ANGLES), 6.0, progress=progress, abort=abort)
    assert seen == pytest.approx([0.5, 1.0])
    finished: list[float] = []
    simulate_trial(kinds.WALK_KIND, holding_genome(WALK_START_ANGLES), 2.0, progress=finished.append)
    assert finished == pytest.approx([0.5, 1.0, 1.5, 2.0])


def test_same_inputs_give_bit_identical_results():
    genome = WALK_SPACE.to_json(linear_fsm(WALK_SPACE, WALK_SPACE.reference_states, np.random.default_rng(7)))
    first = simulate_trial(kinds.WALK_KIND, genome, 2.0, seed=3, record=True)
    second = simulate_trial(kinds.WALK_KIND, genome, 2.0, seed=3, record=True)
    assert first == second
    assert repr(first.raw) == repr(second.raw)


def test_a_start_jitter_moves_the_start_pose_by_seed_and_none_leaves_it_alone():
    genome = holding_genome(WALK_START_ANGLES)
    nominal = simulate_trial(kinds.WALK_KIND, genome, 1.0, seed=3, record=True)
    assert simulate_trial(kinds.WALK_KIND, genome, 1.0, seed=4, record=True).replay == nominal.replay  # no jitter: the seed changes nothing
    first = simulate_trial(kinds.WALK_KIND, genome, 1.0, seed=3, record=True, start_jitter_rad=0.03)
    again = simulate_trial(kinds.WALK_KIND, genome, 1.0, seed=3, record=True, start_jitter_rad=0.03)
    other = simulate_trial(kinds.WALK_KIND, genome, 1.0, seed=4, record=True, start_jitter_rad=0.03)
    assert first.replay == again.replay and first.replay != other.replay
    start = [first.replay["angles"][link][0] for link in kinds.LINKS]
    assert start != [nominal.replay["angles"][link][0] for link in kinds.LINKS]
    assert all(abs(a - b) <= 0.03 + 1e-6 for a, b in zip(start, WALK_START_ANGLES))
    with pytest.raises(ValueError, match="start_jitter_rad"):
        simulate_trial(kinds.WALK_KIND, genome, 1.0, start_jitter_rad=0.5)
