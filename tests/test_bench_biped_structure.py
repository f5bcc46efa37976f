"""The measures bench/biped.py's balance figures rest on: how an FSM uses its added states, and the reactive two-state start."""

from __future__ import annotations

import numpy as np
import pytest

from bench.biped import ReactiveStartSteadyState, added_state_use, reactive_two_state
from evolution.direction import Direction
from evolution.optimizer import Evaluation
from evolution.steady_state import SteadyStateConfig
from robot_kinds import biped
from sim_fallback.biped.trial import simulate_trial


def use(states_by_time: list[tuple[float, int]]) -> dict:
    """added_state_use of a full-length trial whose state changes are these: each (from_s, state) holds until the next."""
    return added_state_use({"state_changes": [[start, state] for start, state in states_by_time]}, biped.BALANCE_SECONDS)


def test_an_fsm_that_never_leaves_state_1_uses_no_added_state():
    unused = use([(0.0, 1)])
    assert unused["pattern"] == "unused" and unused["first_entered_s"] is None and unused["scored_time_in_added_states"] == 0.0


def test_a_state_that_takes_over_during_the_lift_is_told_apart_from_one_the_pushes_call_for():
    takeover = use([(0.0, 1), (0.04, 2)])
    assert takeover["pattern"] == "before the pushes only"
    assert takeover["first_entered_s"] == 0.04 and takeover["entries_after_the_first_push"] == 0 and takeover["scored_time_in_added_states"] == 1.0
    # entered at the start, handed back, then entered again by the first push (0.8 s) and the third (2.0 s)
    reacting = use([(0.0, 1), (0.02, 2), (0.5, 1), (0.82, 2), (1.1, 1), (2.02, 2), (2.4, 1)])
    assert reacting["pattern"] == "reacts to pushes"
    assert reacting["entries_from_state_1"] == 3 and reacting["entries_after_the_first_push"] == 2
    assert 0.0 < reacting["scored_time_in_added_states"] < 0.5


def test_an_fsm_switching_states_every_control_step_chatters_whatever_50_hz_shows():
    """Switching 1 -> 2 -> 1 each 5 ms step blends two states' gains; sampled every 20 ms it would look like state 1 alone."""
    every_step = [(round(0.005 * k, 6), 1 + k % 2) for k in range(720)]
    chattering = use(every_step)
    assert chattering["pattern"] == "chatters" and chattering["entries_from_state_1"] == 360 and chattering["mean_visit_s"] == 0.005
    assert 0.45 < chattering["scored_time_in_added_states"] < 0.55
    # visits of exactly four steps (20 ms) are no chatter, though 0.005 summed four times is not 0.02 in floats
    four_steps = use([(round(0.005 * k, 6), 1 + (k // 4) % 2) for k in range(0, 720, 4)])
    assert four_steps["pattern"] == "reacts to pushes" and four_steps["mean_visit_s"] == 0.02


def test_the_trial_records_every_state_change_of_a_chattering_fsm():
    """The replay's state_changes hold what its 50 Hz state column cannot: z6 > 0 holds in both states, so they swap every step."""
    space = biped.BALANCE.genome_space({})
    stance = list(biped.reference_state(biped.BALANCE_DESIRED_ANGLES))
    genome = {"states": [{"variables": stance, "transitions": [{"variable": "z6", "op": ">", "constant": 0.0, "target": 2}]},
                         {"variables": stance, "transitions": [{"variable": "z6", "op": ">", "constant": 0.0, "target": 1}]}]}
    space.parse(genome)
    result = simulate_trial(biped.BALANCE_KIND, genome, biped.BALANCE_SECONDS, record=True, record_state_changes=True)
    changes = result.replay["state_changes"]
    assert changes[:3] == [[0.0, 1], [0.0, 2], [0.005, 1]] and len(changes) == result.raw["transitions_taken"] + 1
    assert set(result.replay["state"]) == {1}  # every 4th step is in state 1: the aliasing the exact changes avoid
    assert added_state_use(result.replay, result.raw["duration_s"])["pattern"] == "chatters"
    # A daemon posts the replay with its result (64 KB at most), so the changes are left out unless asked for.
    assert "state_changes" not in simulate_trial(biped.BALANCE_KIND, genome, biped.BALANCE_SECONDS, record=True).replay
    with pytest.raises(ValueError, match="record=True"):
        simulate_trial(biped.BALANCE_KIND, genome, biped.BALANCE_SECONDS, record_state_changes=True)


def test_the_reactive_two_state_start_balances_exactly_as_its_one_state():
    """Its two states hold the same values, so whichever is active the torques are the same: only evolution moves them apart."""
    space = biped.BALANCE.genome_space({})
    one = space.parse({"states": [{"variables": list(biped.reference_state(biped.BALANCE_DESIRED_ANGLES)), "transitions": []}]})
    two = reactive_two_state(one, np.random.default_rng(3))
    assert [len(s.transitions) for s in two.states] == [1, 1] and two.states[0].variables == two.states[1].variables
    alone = simulate_trial(biped.BALANCE_KIND, space.to_json(one), biped.BALANCE_SECONDS)
    paired = simulate_trial(biped.BALANCE_KIND, space.to_json(two), biped.BALANCE_SECONDS)
    assert paired.fitness == alone.fitness and paired.raw["integrated_deviation_rad_s"] == alone.raw["integrated_deviation_rad_s"]
    assert paired.raw["states_visited"] == [1, 2] and alone.raw["states_visited"] == [1]


def test_the_ga_started_from_reactive_fsms_breeds_from_them():
    space = biped.BALANCE.genome_space({})
    settings = SteadyStateConfig(population_size=4, max_evaluations=10, structural_mutation_probability=0.0, crossover_probability=0.0)
    optimizer = ReactiveStartSteadyState(settings, space, Direction.MAXIMIZE, 5)
    asked, pending = [], optimizer.ask(1)
    while pending:
        candidate = pending.pop(0)
        asked.append(candidate)
        optimizer.tell([Evaluation(candidate.number, float(candidate.number))])
        pending = pending or optimizer.ask(1)
    assert len(asked) == 10
    assert all(len(c.genome["states"]) == 2 for c in asked)  # no structural mutation, so every offspring keeps both states
    assert all(c.parents for c in asked[4:]) and {p for c in asked[4:] for p in c.parents} <= {c.number for c in asked}
