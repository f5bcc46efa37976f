"""Steady-state tournament evolution of FSMs (biped seed, section 3.2): no generation barrier."""

from __future__ import annotations

import json

import pytest

from fsm_cases import fsm_score, toy_fsm_space
from evolution.direction import Direction
from evolution.genomes import RealVectors
from evolution.optimizer import Evaluation
from evolution.steady_state import SteadyStateConfig, SteadyStateFsm

SPACE = toy_fsm_space()


def make(seed: int = 0, direction: Direction = Direction.MAXIMIZE, **settings) -> SteadyStateFsm:
    return SteadyStateFsm(SteadyStateConfig(**{"population_size": 6, "max_evaluations": 200, **settings}), SPACE, direction, seed)


def tell_scores(optimizer, candidates, score=fsm_score):
    optimizer.tell([Evaluation(c.number, score(c.genome)) for c in candidates])


def test_the_whole_initial_population_is_asked_at_once_then_at_most_n():
    optimizer = make()
    initial = optimizer.ask(1)
    assert len(initial) == 6 and {c.batch for c in initial} == {c.number for c in initial}  # each candidate its own batch
    assert all(c.operator == "linear-init" and c.generation == 0 for c in initial)
    assert optimizer.ask(3) == []  # nothing evaluated yet to breed from
    tell_scores(optimizer, initial[:2])
    assert optimizer.ask(0) == []  # every robot busy: breed nothing
    one = optimizer.ask(1)
    assert len(one) == 1 and one[0].generation == 1 and set(one[0].parents) <= {initial[0].number, initial[1].number}
    sibling = optimizer.ask(1)  # the pair's second offspring, bred with the first
    assert sibling[0].parents == one[0].parents and sibling[0].number == one[0].number + 1
    assert len(optimizer.ask(3)) == 3


def test_two_offspring_replace_the_two_worst_members():
    optimizer = make()
    initial = optimizer.ask(6)
    fitness = {c.number: float(i) for i, c in enumerate(initial)}  # members 0 and 1 are the two worst
    optimizer.tell([Evaluation(n, f) for n, f in fitness.items()])
    pair = optimizer.ask(2)
    optimizer.tell([Evaluation(pair[0].number, -5.0), Evaluation(pair[1].number, 0.5)])  # both worse than everyone
    numbers = {number for number, _genome, _f in optimizer.population}
    assert numbers == {initial[k].number for k in (2, 3, 4, 5)} | {pair[0].number, pair[1].number}
    # the next offspring replaces the worst, which is now an offspring of the last pair
    nxt = optimizer.ask(1)
    optimizer.tell([Evaluation(nxt[0].number, 3.5)])
    assert pair[0].number not in {n for n, _g, _f in optimizer.population}


def test_minimising_replaces_the_largest():
    optimizer = make(direction=Direction.MINIMIZE)
    initial = optimizer.ask(6)
    optimizer.tell([Evaluation(c.number, float(i)) for i, c in enumerate(initial)])
    pair = optimizer.ask(2)
    tell_scores(optimizer, pair, score=lambda g: 0.0)
    assert {n for n, _g, _f in optimizer.population} == {initial[k].number for k in range(4)} | {c.number for c in pair}


def test_a_given_up_offspring_enters_nothing_and_removes_no_one():
    optimizer = make()
    initial = optimizer.ask(6)
    tell_scores(optimizer, initial)
    before = optimizer.population
    child = optimizer.ask(1)
    optimizer.tell([Evaluation(child[0].number, None)])
    assert optimizer.population == before


def test_evolution_improves_the_best_and_changes_structure():
    optimizer = make(seed=3, population_size=10, max_evaluations=600, structural_mutation_probability=0.2)
    best_initial = None
    operators = []
    while optimizer.stop() is None:
        batch = optimizer.ask(2)
        operators += [c.operator for c in batch]
        tell_scores(optimizer, batch)
        if best_initial is None:
            best_initial = max(f for _n, _g, f in optimizer.population)
    best = max(f for _n, _g, f in optimizer.population)
    assert best > best_initial + 1.0  # more states with a near 1 than any linear 2-state start could have
    assert any("insert-state" in op or "add-prioritized-state" in op for op in operators)
    assert max(len(g["states"]) for _n, g, _f in optimizer.population) > 2
    assert "600 evaluations" in optimizer.stop().message and not optimizer.stop().failed


def test_it_stops_asking_at_max_evaluations_and_waits_for_the_last_tells():
    optimizer = make(population_size=4, max_evaluations=7)
    tell_scores(optimizer, optimizer.ask(4))
    last = optimizer.ask(10)
    assert len(last) == 3 and optimizer.ask(10) == [] and optimizer.stop() is None
    tell_scores(optimizer, last)
    assert optimizer.stop() is not None


def test_the_state_restores_with_a_bred_offspring_waiting():
    live = make(seed=9)
    tell_scores(live, live.ask(6))
    first = live.ask(1)  # its sibling is bred and waits
    state = json.loads(json.dumps(live.state_dict()))
    restored = SteadyStateFsm.from_state_dict(state, SPACE)
    assert restored.state_dict() == live.state_dict()
    for optimizer in (live, restored):
        tell_scores(optimizer, first)
    assert restored.ask(3) == live.ask(3)


def test_random_initial_fsms_and_settings_are_checked():
    optimizer = make(initial_population="random", random_max_states=3)
    initial = optimizer.ask(6)
    assert all(c.operator == "random-init" and 1 <= len(c.genome["states"]) <= 3 for c in initial)
    with pytest.raises(ValueError, match="max_evaluations"):
        SteadyStateConfig(population_size=10, max_evaluations=5)
    with pytest.raises(ValueError, match="creep"):
        SteadyStateConfig(creep=0.0)
    with pytest.raises(ValueError, match="searches fsm genomes"):
        SteadyStateFsm(SteadyStateConfig(), RealVectors(3), Direction.MAXIMIZE, 0)
    with pytest.raises(ValueError, match="variables"):
        make(reference_states=[[0.0]])


@pytest.mark.parametrize("evaluations, population, generations", [(1500, 40, 38), (30, 6, 5), (31, 6, 6), (6, 6, 1)])
def test_the_generation_limit_counts_the_initial_population_as_generation_1_of_it(evaluations, population, generations):
    """RunView.generation_label ends at "generation N of N": generations 0..N-1 exist, the last one's offspring maybe partial."""
    from evolution.steady_state import SteadyStateConfig, SteadyStateFsm

    settings = SteadyStateConfig(population_size=population, max_evaluations=evaluations)
    assert SteadyStateFsm.generation_limit_of(settings) == generations
    last_offspring = evaluations - population - 1
    assert (1 + last_offspring // population if last_offspring >= 0 else 0) == generations - 1
