"""The measures bench/biped.py's balance figures rest on: how an FSM uses its added states, and the reactive two-state start."""

from __future__ import annotations

import numpy as np

from bench.biped import ReactiveStartSteadyState, added_state_use, reactive_two_state
from evolution.direction import Direction
from evolution.optimizer import Evaluation
from evolution.steady_state import SteadyStateConfig
from robot_kinds import biped
from sim_fallback.biped.trial import simulate_trial


def replay(states_by_time: list[tuple[float, int]]) -> dict:
    """A 50 Hz replay's time and state columns: each (from_s, state) holds until the next."""
    t = [round(0.02 * k, 6) for k in range(round(biped.BALANCE_SECONDS / 0.02))]
    state = [next(s for start, s in reversed(states_by_time) if tt >= start) for tt in t]
    return {"t": t, "state": state}


def test_an_fsm_that_never_leaves_state_1_uses_no_added_state():
    use = added_state_use(replay([(0.0, 1)]))
    assert use["pattern"] == "unused" and use["first_entered_s"] is None and use["scored_time_in_added_states"] == 0.0


def test_a_state_that_takes_over_during_the_lift_is_told_apart_from_one_the_pushes_call_for():
    takeover = added_state_use(replay([(0.0, 1), (0.04, 2)]))
    assert takeover["pattern"] == "before the pushes only"
    assert takeover["first_entered_s"] == 0.04 and takeover["entries_after_the_first_push"] == 0 and takeover["scored_time_in_added_states"] == 1.0
    # entered at the start, handed back, then entered again by the first push (0.8 s) and the third (2.0 s)
    reacting = added_state_use(replay([(0.0, 1), (0.02, 2), (0.5, 1), (0.82, 2), (1.1, 1), (2.02, 2), (2.4, 1)]))
    assert reacting["pattern"] == "reacts to pushes"
    assert reacting["entries_from_state_1"] == 3 and reacting["entries_after_the_first_push"] == 2
    assert 0.0 < reacting["scored_time_in_added_states"] < 0.5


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
