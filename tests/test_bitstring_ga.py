"""The seed's GA operators, measured against theory."""

from __future__ import annotations

import numpy as np
import pytest

from server.evolution.bitstring_ga import (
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


def test_same_seed_breeds_the_same_generations():
    ga1, ga2 = BitStringGA(GAConfig(), 64, seed=11), BitStringGA(GAConfig(), 64, seed=11)
    pop = [o.genome for o in ga1.initial_population()]
    assert pop == [o.genome for o in ga2.initial_population()]
    fitness = list(range(10))
    assert ga1.next_generation(0, pop, fitness) == ga2.next_generation(0, pop, fitness)
    assert pop != [o.genome for o in BitStringGA(GAConfig(), 64, seed=12).initial_population()]


def test_state_dict_restores_an_identical_optimizer():
    ga = BitStringGA(GAConfig(population_size=6, elitism=1), 64, seed=5)
    again = BitStringGA.from_state_dict(ga.state_dict())
    pop = [o.genome for o in ga.initial_population()]
    assert again.next_generation(3, pop, [1, 2, 3, 4, 5, 6]) == ga.next_generation(3, pop, [1, 2, 3, 4, 5, 6])


def test_offspring_record_their_parents_and_operator():
    ga = BitStringGA(GAConfig(population_size=10, elitism=1), 64, seed=1)
    pop = [o.genome for o in ga.initial_population()]
    children = ga.next_generation(0, pop, [float(i) for i in range(10)])
    assert len(children) == 10
    assert children[0].operator == OPERATOR_ELITE and children[0].genome == pop[9]
    for child in children[1:]:
        assert child.operator in (OPERATOR_CROSSOVER, OPERATOR_COPY)
        assert 0 <= child.parent_a < 10
        assert (child.parent_b is None) == (child.operator == OPERATOR_COPY)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError):
        GAConfig(population_size=1)
    with pytest.raises(ValueError):
        GAConfig(mutation_probability=1.5)
    with pytest.raises(ValueError):
        GAConfig(elitism=10)
