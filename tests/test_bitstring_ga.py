"""The seed's GA operators, measured against theory."""

from __future__ import annotations

import json

import numpy as np
import pytest

from evolution.bitstring_ga import (
    OPERATOR_COPY,
    OPERATOR_CROSSOVER,
    OPERATOR_ELITE,
    BitStringGA,
    GAConfig,
    bit_flip_mutation,
    linear_scaling,
    roulette_select,
    selection_probabilities,
    to_bits,
    to_genome,
    two_point_crossover,
)
from evolution.direction import Direction
from evolution.genomes import BitStrings
from evolution.optimizer import Evaluation


def test_seed_defaults():
    cfg = GAConfig()
    assert (cfg.population_size, cfg.generations, cfg.crossover_probability, cfg.mutation_probability, cfg.elitism) == (10, 20, 0.7, 0.01, 0)


def test_linear_scaling_keeps_the_mean_and_gives_the_best_multiplier_copies():
    f = np.array([230.0, 240.0, 250.0, 260.0, 300.0])
    scaled = linear_scaling(f, 2.0)
    assert scaled.mean() == pytest.approx(1.0)
    assert scaled.max() == pytest.approx(2.0)
    assert np.all(np.diff(scaled) > 0)  # order preserved


def test_linear_scaling_handles_negative_fitness_and_is_shift_invariant():
    f = np.array([-300.0, -120.0, -80.0, -10.0, 5.0])
    scaled = linear_scaling(f, 2.0)
    assert np.all(scaled >= 0)
    assert scaled.mean() == pytest.approx(1.0)
    assert scaled.argmax() == 4 and scaled.argmin() == 0
    assert np.allclose(linear_scaling(f + 1000.0, 2.0), scaled)


def test_linear_scaling_falls_back_to_zero_for_the_worst_when_it_would_go_negative():
    f = np.array([0.0, 100.0, 100.0, 100.0, 101.0])  # one very poor outlier
    scaled = linear_scaling(f, 2.0)
    assert scaled.min() == pytest.approx(0.0)
    assert scaled.mean() == pytest.approx(1.0)


def test_equal_fitness_selects_uniformly():
    assert np.allclose(selection_probabilities([-7.0] * 5), 0.2)


def test_nan_fitness_is_refused():
    with pytest.raises(ValueError, match="finite"):
        linear_scaling([1.0, float("nan")])


@pytest.mark.parametrize("fitness", [[10, 20, 30, 40, 200], [-50, -20, 0, 15, 16], [0, 0, 1, 500, 510]])
def test_roulette_selection_frequencies_match_the_scaled_probabilities(fitness):
    probabilities = selection_probabilities(fitness, 2.0)
    rng = np.random.default_rng(42)
    draws = 200_000
    counts = np.bincount(roulette_select(rng, probabilities, draws), minlength=len(fitness))
    expected = probabilities * draws
    sigma = np.sqrt(draws * probabilities * (1 - probabilities))
    # Each count is binomial; 5 sigma keeps a fixed-seed test meaningful and stable.
    assert np.all(np.abs(counts - expected) <= 5 * sigma + 1e-9)
    # and the scaling theory itself: the best expects 2 copies out of N
    assert probabilities.max() * len(fitness) == pytest.approx(2.0) or probabilities.min() == pytest.approx(0.0)


def test_two_point_crossover_keeps_bits_in_their_positions():
    rng = np.random.default_rng(3)
    for _ in range(500):
        a = rng.integers(0, 2, 64, dtype=np.uint8)
        b = rng.integers(0, 2, 64, dtype=np.uint8)
        ca, cb = two_point_crossover(rng, a, b)
        from_b = ca != a  # positions where child a differs from parent a ...
        assert np.array_equal(ca[from_b], b[from_b])  # ... come from parent b at the same position
        assert np.array_equal(ca + cb, a + b)  # every bit went to exactly one child
        swapped = np.flatnonzero(a != b)
        taken = np.flatnonzero((ca == b) & (a != b))
        if taken.size:  # the bits taken from b form one contiguous segment of swapped positions
            segment = swapped[(swapped >= taken[0]) & (swapped <= taken[-1])]
            assert np.array_equal(segment, taken)


def test_mutation_rate_is_the_configured_per_bit_rate():
    rng = np.random.default_rng(7)
    bits = np.zeros(1_000_000, dtype=np.uint8)
    flipped = int(bit_flip_mutation(rng, bits, 0.01).sum())
    sigma = np.sqrt(1_000_000 * 0.01 * 0.99)
    assert abs(flipped - 10_000) < 5 * sigma


def test_genome_bit_conversions_round_trip():
    genome = "0110" * 16
    assert to_genome(to_bits(genome)) == genome


def _ga(seed: int, direction: Direction = Direction.MAXIMIZE, **settings) -> BitStringGA:
    return BitStringGA(GAConfig(**settings), BitStrings(64), direction, seed)


def _tell_all(ga: BitStringGA, candidates, fitness) -> None:
    ga.tell([Evaluation(c.number, f) for c, f in zip(candidates, fitness)])


def test_same_seed_breeds_the_same_generations():
    ga1, ga2 = _ga(11), _ga(11)
    pop1, pop2 = ga1.ask(10), ga2.ask(10)
    assert pop1 == pop2
    _tell_all(ga1, pop1, range(10))
    _tell_all(ga2, pop2, range(10))
    assert ga1.ask(10) == ga2.ask(10)
    assert [c.genome for c in pop1] != [c.genome for c in _ga(12).ask(10)]


def test_a_generation_is_one_batch_bred_only_after_all_of_it_is_told():
    ga = _ga(3, population_size=4)
    first = ga.ask(1)
    assert len(first) == 4 and {c.generation for c in first} == {0} and [c.index for c in first] == [0, 1, 2, 3]
    ga.tell([Evaluation(first[0].number, 5.0)])
    assert ga.ask(4) == []  # three still untold
    ga.tell([Evaluation(c.number, 1.0) for c in first[1:]])
    second = ga.ask(4)
    assert [c.generation for c in second] == [1] * 4 and second[0].number == 4


def test_state_dict_restores_an_identical_optimizer_mid_generation():
    ga = _ga(5, population_size=6, elitism=1)
    pop = ga.ask(6)
    ga.tell([Evaluation(c.number, float(c.index)) for c in pop[:3]])
    again = BitStringGA.from_state_dict(json.loads(json.dumps(ga.state_dict())), BitStrings(64))
    for optimizer in (ga, again):
        optimizer.tell([Evaluation(c.number, float(c.index)) for c in pop[3:]])
    assert again.ask(6) == ga.ask(6)


def test_offspring_record_their_parents_by_candidate_number_and_operator():
    ga = _ga(1, population_size=10, elitism=1)
    pop = ga.ask(10)
    _tell_all(ga, pop, [float(i) for i in range(10)])
    children = ga.ask(10)
    assert len(children) == 10
    assert children[0].operator == OPERATOR_ELITE and children[0].genome == pop[9].genome and children[0].parents == (pop[9].number,)
    for child in children[1:]:
        assert child.operator in (OPERATOR_CROSSOVER, OPERATOR_COPY)
        assert all(0 <= p < 10 for p in child.parents)
        assert (len(child.parents) == 1) == (child.operator == OPERATOR_COPY)


def test_minimising_elite_is_the_smallest_fitness():
    ga = _ga(1, Direction.MINIMIZE, population_size=10, elitism=1)
    pop = ga.ask(10)
    _tell_all(ga, pop, [float(i) for i in range(10)])
    assert ga.ask(10)[0].genome == pop[0].genome


def test_given_up_individuals_are_left_out_of_breeding_and_a_generation_of_them_fails_the_run():
    ga = _ga(2, population_size=4)
    pop = ga.ask(4)
    ga.tell([Evaluation(pop[0].number, None), *[Evaluation(c.number, 1.0) for c in pop[1:]]])
    assert all(pop[0].number not in c.parents for c in ga.ask(4))
    ga2 = _ga(2, population_size=4)
    pop = ga2.ask(4)
    ga2.tell([Evaluation(c.number, None) for c in pop])
    assert ga2.stop() is not None and ga2.stop().failed and ga2.ask(4) == []


def test_the_generation_limit_stops_the_ga():
    ga = _ga(4, population_size=2, generations=2)
    for _ in range(2):
        assert ga.stop() is None
        _tell_all(ga, ga.ask(2), [1.0, 2.0])
    assert str(ga.stop()) == "generation limit 2 reached" and not ga.stop().failed


def test_bad_settings_are_refused():
    with pytest.raises(ValueError):
        GAConfig(population_size=1)
    with pytest.raises(ValueError):
        GAConfig(mutation_probability=1.5)
    with pytest.raises(ValueError):
        GAConfig(elitism=10)
