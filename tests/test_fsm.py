"""The FSM genome of the biped seed (section 3): its JSON form, its interpreter and its operators."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fsm_cases import toy_fsm_space
from robot_kinds import biped
from server.service.individual_views import fsm_view
from evolution.fsm import (
    STRUCTURAL_MUTATIONS,
    Fsm,
    FsmInterpreter,
    State,
    Transition,
    add_prioritized_state,
    add_transition,
    crossover,
    delete_state,
    delete_transition,
    insert_state,
    linear_fsm,
    mutate_parameters,
    mutate_structure,
    random_fsm,
    reachable_states,
    without_state,
)
from evolution.genomes import GenomeError

SPACE = toy_fsm_space()


def chain(n: int) -> Fsm:
    """A linear FSM of n states: state i has variables (i/10, i^2/4) and one transition y < 0.5 -> i+1 (the last -> 1)."""
    return Fsm(tuple(State((i / 10, i * i / 4), (Transition(1, "<", 0.5, (i + 1) % n),)) for i in range(n)))


def assert_valid(fsm: Fsm) -> None:
    genome = SPACE.to_json(fsm)
    assert SPACE.validate(json.loads(json.dumps(genome))) == genome
    for state in fsm.states:
        assert all(0 <= t.target < len(fsm.states) for t in state.transitions)


def test_json_round_trip_numbers_states_from_one():
    genome = SPACE.to_json(chain(3))
    assert [s["transitions"][0]["target"] for s in genome["states"]] == [2, 3, 1]
    assert genome["states"][0]["transitions"][0] == {"variable": "y", "op": "<", "constant": 0.5, "target": 2}
    assert SPACE.parse(genome) == chain(3)
    assert SPACE.from_key(SPACE.key(genome)) == genome


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda g: g["states"][0]["transitions"][0].update(target=4), "genome.states[0].transitions[0].target"),
        (lambda g: g["states"][1]["transitions"][0].update(target=0), "genome.states[1].transitions[0].target"),
        (lambda g: g.update(states=[]), "genome.states"),
        (lambda g: g["states"][2]["variables"].__setitem__(1, math.nan), "genome.states[2].variables[1]"),
        (lambda g: g["states"][2]["variables"].__setitem__(0, 1.5), "genome.states[2].variables[0]"),
        (lambda g: g["states"][0]["variables"].pop(), "genome.states[0].variables"),
        (lambda g: g["states"][0]["transitions"][0].update(op="<="), "genome.states[0].transitions[0].op"),
        (lambda g: g["states"][0]["transitions"][0].update(variable="z9"), "genome.states[0].transitions[0].variable"),
        (lambda g: g["states"][0]["transitions"][0].update(constant=math.inf), "genome.states[0].transitions[0].constant"),
        (lambda g: g["states"][0]["transitions"][0].update(target=True), "genome.states[0].transitions[0].target"),
        (lambda g: g["states"][0].update(colour="red"), "genome.states[0]"),
        (lambda g: g.update(states=[g["states"][0]] * 9), "genome.states"),
    ],
)
def test_a_malformed_fsm_is_refused_naming_the_field(mutate, field):
    genome = SPACE.to_json(chain(3))
    mutate(genome)
    with pytest.raises(GenomeError) as error:
        SPACE.validate(genome)
    assert error.value.field == field


def test_the_interpreter_follows_the_first_condition_that_holds_and_stays_when_none_does():
    fsm = Fsm(
        (
            State((0.0, 0.0), (Transition(0, ">", 0.5, 1), Transition(0, ">", 0.0, 2))),
            State((0.0, 0.0), ()),
            State((0.0, 0.0), ()),
        )
    )
    for x, expected in ((-0.1, 0), (0.2, 2), (0.9, 1)):  # both hold at 0.9: the higher priority wins
        interpreter = FsmInterpreter(fsm)
        assert interpreter.step([x, 0.0]) == expected
    interpreter = FsmInterpreter(fsm)
    interpreter.step([0.9, 0.0])
    assert interpreter.step([0.9, 0.0]) == 1 and interpreter.transitions_taken == 1  # state 2 has no conditions: it stays


def test_crossover_of_unequal_fsms_swaps_one_state_and_repairs_targets_to_state_one():
    small, large = chain(2), chain(6)
    seen_repair = False
    for seed in range(40):
        a, b = crossover(small, large, np.random.default_rng(seed))
        assert len(a.states) == 2 and len(b.states) == 6
        assert sum(s not in small.states for s in a.states) <= 1 and sum(s not in large.states for s in b.states) <= 1
        for state in a.states:
            original = next(s for s in (*small.states, *large.states) if s.variables == state.variables)
            for t, t0 in zip(state.transitions, original.transitions):
                assert t.target == (t0.target if t0.target < 2 else 0)
                seen_repair |= t0.target >= 2
        assert_valid(a)
        assert_valid(b)
    assert seen_repair


def test_insert_state_averages_its_neighbours_and_sits_between_them():
    fsm = insert_state(chain(3), SPACE, np.random.default_rng(0))
    assert_valid(fsm)
    assert len(fsm.states) == 4
    new = next(i for i, s in enumerate(fsm.states) if s.variables not in [o.variables for o in chain(3).states])
    before, after = fsm.states[new - 1], fsm.states[(new + 1) % 4]
    assert fsm.states[new].variables == tuple((x + y) / 2 for x, y in zip(before.variables, after.variables))
    assert before.transitions[0].target == new and fsm.states[new].transitions[0].target == (new + 1) % 4
    # the cycle is intact: following the transitions visits every state once
    state, seen = 0, []
    for _ in range(4):
        seen.append(state)
        state = fsm.states[state].transitions[0].target
    assert sorted(seen) == [0, 1, 2, 3] and state == 0


def test_delete_state_leads_transitions_on_to_the_following_state():
    for seed in range(10):
        fsm = delete_state(chain(4), SPACE, np.random.default_rng(seed))
        assert_valid(fsm)
        assert len(fsm.states) == 3
        state, seen = 0, set()
        for _ in range(3):
            seen.add(state)
            state = fsm.states[state].transitions[0].target
        assert seen == {0, 1, 2}  # still one cycle through every state
    assert delete_state(chain(1), SPACE, np.random.default_rng(0)) == chain(1)


def test_without_state_drops_the_transitions_into_it_so_the_fsm_stays_where_it_would_have_jumped_from():
    # 1 -(y<0.5)-> 2, 1 -(x>0.1)-> 3; 2 -> 3; 3 -> 1
    fsm = Fsm(
        (
            State((0.0, 0.0), (Transition(1, "<", 0.5, 1), Transition(0, ">", 0.1, 2))),
            State((0.1, 0.1), (Transition(1, "<", 0.5, 2),)),
            State((0.2, 0.2), (Transition(1, "<", 0.5, 0),)),
        )
    )
    ablated = without_state(fsm, 1)
    assert_valid(ablated)
    assert ablated.states == (
        State((0.0, 0.0), (Transition(0, ">", 0.1, 1),)),  # the jump to the removed state is gone, the other renumbered
        State((0.2, 0.2), (Transition(1, "<", 0.5, 0),)),
    )
    assert without_state(fsm, 2).states[1].transitions == ()  # state 2 led only to the removed state 3: it now stays
    for k in (-1, 3):
        with pytest.raises(ValueError, match="cannot be removed"):
            without_state(fsm, k)
    with pytest.raises(ValueError, match="cannot be removed"):
        without_state(chain(1), 0)


def test_reachable_states_follow_transitions_from_state_one():
    assert reachable_states(chain(4)) == [0, 1, 2, 3]
    # 1 -> 3, 3 -> 3; state 2 leads to 4, but nothing leads to 2: both are dead code
    fsm = Fsm(
        (
            State((0.0, 0.0), (Transition(1, "<", 0.5, 2),)),
            State((0.1, 0.1), (Transition(1, "<", 0.5, 3),)),
            State((0.2, 0.2), (Transition(1, "<", 0.5, 2),)),
            State((0.3, 0.3)),
        )
    )
    assert reachable_states(fsm) == [0, 2]
    assert reachable_states(Fsm((State((0.0, 0.0)),))) == [0]


def test_add_prioritized_state_puts_a_top_priority_jump_to_a_mutated_copy():
    base = chain(3)
    fsm = add_prioritized_state(base, SPACE, np.random.default_rng(1), creep=0.05)
    assert_valid(fsm)
    assert len(fsm.states) == 4
    source = next(i for i in range(3) if fsm.states[i] != base.states[i])
    assert fsm.states[source].transitions[0].target == 3 and fsm.states[source].transitions[1:] == base.states[source].transitions
    assert fsm.states[3].transitions == base.states[source].transitions
    assert fsm.states[3].variables != base.states[source].variables
    assert all(abs(x - y) < 1.0 for x, y in zip(fsm.states[3].variables, base.states[source].variables))


def test_add_and_delete_transition_work_at_the_lowest_priority():
    base = chain(3)
    added = add_transition(base, SPACE, np.random.default_rng(2))
    assert_valid(added)
    k = next(i for i in range(3) if added.states[i] != base.states[i])
    assert added.states[k].transitions[0] == base.states[k].transitions[0] and len(added.states[k].transitions) == 2
    removed = delete_transition(added, SPACE, np.random.default_rng(2))  # same draw: the same state
    assert removed == base


def test_structural_mutations_respect_the_space_limits():
    space = toy_fsm_space(max_states=3, max_transitions=1)
    full = chain(3)
    rng = np.random.default_rng(0)
    assert insert_state(full, space, rng) == full
    assert add_prioritized_state(full, space, rng, 0.1) == full
    assert add_transition(full, space, rng) == full


def test_every_mutation_keeps_random_fsms_valid():
    rng = np.random.default_rng(7)
    applied = set()
    population = [random_fsm(SPACE, rng) for _ in range(10)] + [linear_fsm(SPACE, SPACE.reference_states, rng)]
    for _ in range(300):
        i, j = rng.integers(len(population), size=2)
        a, b = crossover(population[i], population[j], rng)
        a, names = mutate_structure(a, SPACE, 0.3, 0.1, rng)
        applied |= set(names)
        a = mutate_parameters(a, SPACE, 0.2, 0.1, rng)
        assert_valid(a)
        assert_valid(b)
        population[int(rng.integers(len(population)))] = a
    assert applied == set(STRUCTURAL_MUTATIONS)


def test_parametric_mutation_moves_values_within_their_ranges_only_at_its_rate():
    base = chain(4)
    assert mutate_parameters(base, SPACE, 0.0, 0.1, np.random.default_rng(0)) == base
    moved = mutate_parameters(base, SPACE, 1.0, 0.5, np.random.default_rng(0))
    assert_valid(moved)
    assert all(m.variables != s.variables for m, s in zip(moved.states, base.states))


def test_linear_fsms_follow_the_reference_states():
    fsm = linear_fsm(SPACE, SPACE.reference_states, np.random.default_rng(3))
    assert [s.transitions[0].target for s in fsm.states] == [1, 0]
    assert all(t.variable == 1 and t.op == "<" for s in fsm.states for t in s.transitions)
    for state, reference in zip(fsm.states, SPACE.reference_states):
        assert abs(state.variables[0] - reference[0]) <= 0.2 and abs(state.variables[1] - reference[1]) <= 1.0


def test_the_fsm_view_and_the_decoded_table_set_unreachable_states_apart():
    reference = list(biped.reference_state(biped.BALANCE_DESIRED_ANGLES))
    stays = {"variables": reference, "transitions": []}
    # state 1 -> 3 when z6 > 0.5; state 2 (jumping to 3) is never entered: no transition leads to it
    genome = {
        "states": [
            {"variables": reference, "transitions": [{"variable": "z6", "op": ">", "constant": 0.5, "target": 3}]},
            {"variables": reference, "transitions": [{"variable": "z6", "op": "<", "constant": 0.1, "target": 3}]},
            stays,
        ]
    }
    view = fsm_view(biped.BALANCE.genome_space({}), genome)
    assert [s.reachable for s in view.states] == [True, False, True] and view.reachable_states == 2
    rows = biped.BALANCE.decode(genome, {})
    assert [(row["state"], row["reachable"]) for row in rows] == [(1, "yes"), (3, "yes"), (2, "no")]  # the reachable first
    table = biped.BALANCE.format_table(genome, {}).splitlines()
    assert "reachable from state 1" in table[0] and table[-1].split()[:2] == ["2", "no"]



def test_the_biped_s_fsm_says_what_its_numbers_are_and_in_which_unit():
    """Issue 28: "z6 < 0.120" and "Kp / Kd mean -230 / -17.7" named no variable, sign convention or unit."""
    reference = list(biped.reference_state(biped.BALANCE_DESIRED_ANGLES))
    conditions = [{"variable": "z3", "op": ">", "constant": -0.25, "target": 2}, {"variable": "z6", "op": "<", "constant": 0.12, "target": 2}]
    genome = {"states": [{"variables": reference, "transitions": conditions}, {"variables": reference, "transitions": []}]}
    space, legend = biped.BALANCE.genome_space({}), biped.BALANCE.fsm_legend({})
    # Every condition and state variable of the space is named, with its unit.
    assert set(legend.conditions) == {c.name for c in space.conditions} and all(unit == "rad" for _, unit in legend.conditions.values())
    assert set(legend.variable_units) == {v.name for v in space.variables}
    view = fsm_view(space, genome, legend)
    z3, z6 = view.states[0].transitions
    assert (z3.variable, z3.unit, z3.variable_meaning) == ("z3", "rad", "thigh_2's angle minus the state's phi_ref_thigh_2 (phi_3 - phi_ref_3)")
    assert (z6.variable, z6.unit, z6.variable_meaning) == ("z6", "rad", "the total posture deviation, sqrt(z1^2 + ... + z5^2)")
    units = view.variable_units
    assert (units["Kp_shank_1"], units["phi_ref_thigh_1"], units["Kd_torso"], units["tau0_shank_2"]) == ("Nm/rad", "rad", "Nm s/rad", "Nm")
    assert view.condition_legend == (
        "z1–z5: each link's angle minus the state's reference (shank 1, thigh 1, thigh 2, shank 2, torso), z6: the total posture deviation, all in rad"
    )
    # Without a kind's legend the view names nothing rather than guessing.
    bare = fsm_view(space, genome)
    assert (bare.states[0].transitions[0].unit, bare.states[0].transitions[0].variable_meaning, bare.variable_units, bare.condition_legend) == ("", "", {}, "")
    # The decoded table: the conditions in rad, the gains' units and sign convention in their column's label.
    rows = biped.BALANCE.decode(genome, {})
    assert rows[0]["transitions"] == "z3 > -0.250 rad -> 2; z6 < 0.120 rad -> 2"
    assert rows[0]["gains"] == f"{biped.KP_REFERENCE:.0f} / {biped.KD_REFERENCE:.1f}"
    labels = dict(biped.BipedKind.display_columns)
    assert list(labels) == ["state", "reachable", "angles", "gains", "transitions"]
    assert labels["gains"] == "Kp / Kd mean (Nm/rad, Nm s/rad; negative restores)" and labels["angles"] == "phi_ref (rad)"
    assert labels["transitions"] == "transitions by priority (z1-z5: link angle - phi_ref, z6: total deviation)"
    header = biped.BALANCE.format_table(genome, {}).splitlines()[0]
    assert "Kp / Kd mean (Nm/rad, Nm s/rad; negative restores)" in header
    # The kind's details say the same to an API client (GET /api/v1/kinds/biped-walk).
    details = biped.WALK.details({})
    assert details["condition_meanings"]["z6"] == {"meaning": "the total posture deviation, sqrt(z1^2 + ... + z5^2)", "unit": "rad"}
    assert list(details["condition_meanings"]) == details["condition_variables"] and details["condition_legend"] == view.condition_legend
    assert details["state_variable_units"] == {"Kp": "Nm/rad", "phi_ref": "rad", "Kd": "Nm s/rad", "tau0": "Nm"}
    json.dumps(details)  # JSON values
    # Kinds with no FSM name nothing.
    from robot_kinds import get_kind

    assert get_kind("rcx-wallfollower").fsm_legend({}) is None


def test_the_cli_prints_the_best_fsm_s_conditions_with_units_and_marks_unreachable_states():
    from evohil.report import format_fsm_structure

    genome = {
        "states": [
            {"variables": [0.0] * 20, "transitions": [{"variable": "z6", "op": ">", "constant": 0.5, "target": 3}]},
            {"variables": [0.0] * 20, "transitions": [{"variable": "z2", "op": "<", "constant": -0.25, "target": 1}]},
            {"variables": [0.0] * 20, "transitions": []},
        ]
    }
    text = format_fsm_structure(genome, biped.BALANCE.fsm_legend({}), [0, 2]).splitlines()
    assert text[0] == "best FSM: 3 states, 2 transitions (starts in state 1; 1 of them unreachable from state 1)"
    assert text[1:4] == ["  state 1: if z6 > 0.5 rad -> 3", "  state 2 (unreachable): if z2 < -0.25 rad -> 1", "  state 3: no transitions (stays)"]
    assert text[4] == f"  ({biped.CONDITION_LEGEND})"
    assert format_fsm_structure(genome).splitlines()[1] == "  state 1: if z6 > 0.5 -> 3"  # a kind that names nothing: as before
