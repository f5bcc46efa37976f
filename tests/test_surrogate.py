"""The LWR fitness model of seed section 3 (eqs. 1-4), against hand arithmetic and naive references."""

from __future__ import annotations

import math

import numpy as np
import pytest

import evolution.surrogate as surrogate_module
from evolution.surrogate import (
    HammingDistance,
    LWRSurrogate,
    ScaledEuclideanDistance,
    kendall_tau,
)
from evolution.direction import Direction
from evolution.sampling import acquisition_order

# K(d) = 1/(1+d^2): K(0)=1, K(1)=1/2, K(2)=1/5, K(3)=1/10, K(4)=1/17.
HAND_GENOMES = ["0000", "0001", "0011"]
HAND_FITNESS = [1.0, 2.0, 4.0]


@pytest.fixture
def hand_model() -> LWRSurrogate:
    return LWRSurrogate.from_samples(HammingDistance(4), HAND_GENOMES, HAND_FITNESS)


def random_genomes(rng: np.random.Generator, count: int, bits: int) -> list[str]:
    return ["".join(row) for row in rng.choice(["0", "1"], size=(count, bits))]


def naive_hamming(a: str, b: str) -> int:
    return sum(x != y for x, y in zip(a, b))


def naive_lwr(genomes: list[str], fitness: np.ndarray, queries: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """The module docstring's formulas, written out with no tricks (float64, explicit loops)."""
    k = 1.0 / (1.0 + np.array([[naive_hamming(a, b) for b in genomes] for a in genomes], dtype=float) ** 2)
    np.fill_diagonal(k, 0.0)  # leave sample j out by index only
    residual = fitness - (k @ fitness) / k.sum(axis=1)
    kq = 1.0 / (1.0 + np.array([[naive_hamming(q, g) for g in genomes] for q in queries], dtype=float) ** 2)
    mean = (kq @ fitness) / kq.sum(axis=1)
    error = np.sqrt((kq @ residual**2) / kq.sum(axis=1))
    return mean, error


def test_prediction_and_error_match_hand_computed_values(hand_model):
    # Pairwise distances: d(0000,0001)=1, d(0000,0011)=2, d(0001,0011)=1.
    # Leave-one-out predictions and residuals r_j = f_j - f^_{-j}(x_j):
    #   j=0: (K(1)*2 + K(2)*4) / (K(1)+K(2)) = (1 + 0.8) / 0.7 = 18/7   r0 = 1 - 18/7 = -11/7
    #   j=1: (K(1)*1 + K(1)*4) / (K(1)+K(1)) = 2.5 / 1           = 5/2    r1 = 2 - 5/2  = -1/2
    #   j=2: (K(2)*1 + K(1)*2) / (K(2)+K(1)) = 1.2 / 0.7         = 12/7   r2 = 4 - 12/7 = 16/7
    assert hand_model.loo_residuals() == pytest.approx([-11 / 7, -1 / 2, 16 / 7], rel=1e-12)
    # Query 0111: distances 3, 2, 1 -> weights 1/10, 1/5, 1/2, total 0.8.
    #   f^  = (0.1*1 + 0.2*2 + 0.5*4) / 0.8 = 2.5 / 0.8 = 3.125
    #   e^2 = (0.1*(11/7)^2 + 0.2*(1/2)^2 + 0.5*(16/7)^2) / 0.8
    #       = (121/490 + 1/20 + 128/49) / 0.8 = 2.9091837 / 0.8 = 3.6364796,  e = 1.9069556
    prediction = hand_model.predict(["0111"])
    assert prediction.mean[0] == pytest.approx(3.125, rel=1e-6)
    assert prediction.error[0] == pytest.approx(math.sqrt((121 / 490 + 1 / 20 + 128 / 49) / 0.8), rel=1e-6)
    assert prediction.nearest_distance[0] == 1
    assert prediction.acquisition[0] == pytest.approx(3.125 + 1.9069556, rel=1e-6)


def test_a_query_equal_to_a_stored_genome_has_distance_zero_and_is_pulled_towards_its_measurement(hand_model):
    # Query 0011 (measured 4): weights K(2), K(1), K(0) = 0.2, 0.5, 1 -> f^ = (0.2 + 1 + 4) / 1.7 = 3.0588,
    # much closer to 4 than the leave-one-out guess 12/7 = 1.714 made without it.
    prediction = hand_model.predict(["0011"])
    assert prediction.nearest_distance[0] == 0
    assert prediction.mean[0] == pytest.approx(5.2 / 1.7, rel=1e-6)
    assert abs(prediction.mean[0] - 4.0) < abs(12 / 7 - 4.0)


def test_repeat_measurements_of_one_genome_stay_in_each_others_leave_one_out():
    model = LWRSurrogate.from_samples(HammingDistance(4), ["1010", "1010"], [1.0, 3.0])
    # Each repeat is predicted by the other (d=0, K=1): r = 1-3 = -2 and 3-1 = +2.
    assert model.loo_residuals() == pytest.approx([-2.0, 2.0])
    prediction = model.predict(["1010"])
    assert (prediction.mean[0], prediction.error[0], prediction.nearest_distance[0]) == pytest.approx((2.0, 2.0, 0.0))


def test_a_single_sample_has_no_residual_so_the_error_is_infinite():
    model = LWRSurrogate.from_samples(HammingDistance(4), ["1010"], [5.0])
    assert np.isnan(model.loo_residuals()).all()
    prediction = model.predict(["1010", "0101"])
    assert prediction.mean == pytest.approx([5.0, 5.0])
    assert np.isposinf(prediction.error).all()


def test_an_empty_model_refuses_to_predict():
    with pytest.raises(ValueError, match="no real samples"):
        LWRSurrogate(HammingDistance(4)).predict(["0000"])


@pytest.mark.parametrize("bits", [1, 5, 63, 64, 65, 128, 200, 300])
def test_bit_packed_hamming_equals_the_naive_per_character_count(bits):
    rng = np.random.default_rng(bits)
    a, b = random_genomes(rng, 7, bits), random_genomes(rng, 9, bits)
    distance = HammingDistance(bits)
    packed = distance.pairwise(distance.encode(a), distance.encode(b))
    assert packed.tolist() == [[naive_hamming(x, y) for y in b] for x in a]


def test_predictions_match_the_naive_float64_formulas_across_several_blocks(monkeypatch):
    # Small blocks force the chunked float32 path through many query and sample blocks.
    monkeypatch.setattr(surrogate_module, "_BLOCK_ELEMENTS", 64)
    monkeypatch.setattr(surrogate_module, "_SAMPLES_PER_BLOCK", 16)
    monkeypatch.setattr(surrogate_module, "_FOLD_BLOCK_ELEMENTS", 50)
    rng = np.random.default_rng(7)
    genomes, queries = random_genomes(rng, 60, 70), random_genomes(rng, 25, 70)
    fitness = rng.normal(250.0, 20.0, 60)
    prediction = LWRSurrogate.from_samples(HammingDistance(70), genomes, fitness).predict(queries)
    mean, error = naive_lwr(genomes, fitness, queries)
    np.testing.assert_allclose(prediction.mean, mean, rtol=1e-6)
    np.testing.assert_allclose(prediction.error, error, rtol=1e-4)
    assert prediction.nearest_distance.tolist() == [min(naive_hamming(q, g) for g in genomes) for q in queries]


def test_adding_real_samples_in_batches_is_bit_identical_to_from_samples_on_all_of_them():
    rng = np.random.default_rng(3)
    genomes, fitness, queries = random_genomes(rng, 95, 64), rng.normal(0.0, 50.0, 95), random_genomes(rng, 30, 64)
    incremental = LWRSurrogate(HammingDistance(64))
    for start, stop in [(0, 1), (1, 11), (11, 21), (21, 80), (80, 95)]:
        incremental.add_real_samples(genomes[start:stop], fitness[start:stop])
    rebuilt = LWRSurrogate.from_samples(HammingDistance(64), genomes, fitness)
    assert np.array_equal(incremental.loo_residuals(), rebuilt.loo_residuals())
    a, b = incremental.predict(queries), rebuilt.predict(queries)
    assert np.array_equal(a.mean, b.mean) and np.array_equal(a.error, b.error)
    assert incremental.real_samples()[0] == genomes


def test_scaled_euclidean_divides_each_coordinate_by_its_scale():
    origin, point = [[0.0, 0.0]], [[3.0, 4.0]]

    def distance(scales):
        metric = ScaledEuclideanDistance(scales)
        return metric.pairwise(metric.encode(origin), metric.encode(point))[0, 0]

    assert distance([1.0, 1.0]) == pytest.approx(5.0)
    assert distance([3.0, 1.0]) == pytest.approx(math.sqrt(1.0 + 16.0))  # x now 1 unit away
    assert distance([1.0, 8.0]) == pytest.approx(math.sqrt(9.0 + 0.25))  # y now half a unit away
    assert distance([2.0, 2.0]) == pytest.approx(5.0 / 2.0)


def test_the_model_works_unchanged_on_real_vectors_with_a_euclidean_distance():
    # 1-D samples at 0 and 2 (scale 1), fitness 0 and 10; query at 1: both at d=1, K=1/2 -> f^ = 5.
    # LOO: each predicted by the other, r = -10 and +10 -> e^2 = (0.5*100 + 0.5*100) / 1 = 100, e = 10.
    model = LWRSurrogate.from_samples(ScaledEuclideanDistance([1.0]), [[0.0], [2.0]], [0.0, 10.0])
    prediction = model.predict([[1.0], [2.0]])
    assert prediction.mean[0] == pytest.approx(5.0) and prediction.error[0] == pytest.approx(10.0)
    assert prediction.nearest_distance.tolist() == [1.0, 0.0]
    batched = LWRSurrogate(ScaledEuclideanDistance([1.0]))
    batched.add_real_samples([[0.0]], [0.0])
    batched.add_real_samples([[2.0]], [10.0])
    assert np.array_equal(batched.predict([[1.0], [2.0]]).mean, prediction.mean)


def _predicted(prediction) -> dict[int, tuple[float, float]]:
    return {i: (float(m), float(e)) for i, (m, e) in enumerate(zip(prediction.mean, prediction.error))}


def test_acquisition_order_puts_the_largest_expected_fitness_plus_error_first_when_maximising(hand_model):
    prediction = hand_model.predict(["0000", "0011", "0111", "1111"])
    expected = np.argsort(-(np.asarray(prediction.mean) + np.asarray(prediction.error)), kind="stable")
    assert acquisition_order(_predicted(prediction), range(4), Direction.MAXIMIZE) == expected.tolist()


def test_acquisition_order_puts_the_smallest_expected_fitness_minus_error_first_when_minimising(hand_model):
    prediction = hand_model.predict(["0000", "0011", "0111", "1111"])
    expected = np.argsort(np.asarray(prediction.mean) - np.asarray(prediction.error), kind="stable")
    assert acquisition_order(_predicted(prediction), range(4), Direction.MINIMIZE) == expected.tolist()


@pytest.mark.parametrize("direction", list(Direction))
def test_with_one_sample_all_queries_tie_at_infinite_error_and_keep_their_order(direction):
    model = LWRSurrogate.from_samples(HammingDistance(2), ["00"], [1.0])
    assert acquisition_order(_predicted(model.predict(["01", "00", "11"])), range(3), direction) == [0, 1, 2]


def test_predictions_cannot_be_fed_back_as_real_samples(hand_model):
    queries = ["0111", "1111"]
    prediction = hand_model.predict(queries)
    for genomes, fake in ((queries, prediction), (queries, prediction.mean), (queries[:1], prediction.mean[:1]), (queries, prediction.acquisition)):
        with pytest.raises(TypeError, match="real trials"):
            hand_model.add_real_samples(genomes, fake)
    assert len(hand_model) == 3


def test_rank_statistics_on_known_cases():
    assert kendall_tau([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert kendall_tau([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # a = 1,2,2,3 vs b = 1,2,3,4: of 6 pairs 5 concordant, 0 discordant, 1 tied in a only.
    #   tau_b = (5 - 0) / sqrt((6 - 1) * (6 - 0)) = 5 / sqrt(30) = 0.91287
    assert kendall_tau([1, 2, 2, 3], [1, 2, 3, 4]) == pytest.approx(5 / math.sqrt(30))


@pytest.mark.parametrize("a, b", [([], []), ([1.0], [2.0]), ([3.0, 3.0, 3.0], [1.0, 2.0, 3.0])])
def test_rank_statistics_are_nan_without_rank_information(a, b):
    assert math.isnan(kendall_tau(a, b))


@pytest.mark.parametrize(
    "genomes, fitness, message",
    [
        (["0000", "000"], [1.0, 2.0], "genome 1 has 3 characters, expected 4"),
        (["0000", "0120"], [1.0, 2.0], "genome 1 contains characters other than '0' and '1'"),
        (["00 0"], [1.0], "other than '0' and '1'"),
        (["00é0"], [1.0], "only '0' and '1'"),
        ([1010], [1.0], "expected a string"),
        ("0000", [1.0], "not a single genome string"),
        (["0000"], [float("nan")], "finite"),
        (["0000"], [float("inf")], "finite"),
        (["0000", "1111"], [1.0], "2 genomes but 1 fitness"),
        (["0000"], [[1.0]], "1-D"),
    ],
)
def test_bad_samples_are_refused_with_a_clear_error_and_change_nothing(hand_model, genomes, fitness, message):
    with pytest.raises(ValueError, match=message):
        hand_model.add_real_samples(genomes, fitness)
    assert len(hand_model) == 3


def test_bad_queries_and_bad_distances_are_refused(hand_model):
    with pytest.raises(ValueError, match="expected 4"):
        hand_model.predict(["00000"])
    with pytest.raises(ValueError, match="positive"):
        ScaledEuclideanDistance([1.0, 0.0])
    with pytest.raises(ValueError, match="vector of 2 numbers"):
        ScaledEuclideanDistance([1.0, 1.0]).encode([[1.0, 2.0, 3.0]])
    with pytest.raises(ValueError, match="NaN or infinite"):
        ScaledEuclideanDistance([1.0, 1.0]).encode([[1.0, float("nan")]])
    with pytest.raises(ValueError, match="same length"):
        kendall_tau([1, 2], [1, 2, 3])
