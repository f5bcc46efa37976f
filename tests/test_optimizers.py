"""The optimizer seam's rules, for every optimizer, and CMA-ES against bare pycma."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from evolution.bitstring_ga import BitStringGA, GAConfig
from evolution.cmaes import CMAES, CMAESConfig
from evolution.gp_bo import GaussianProcessBO, GPBOConfig
from evolution.direction import Direction
from evolution.genomes import BitStrings, GenomeError, RealVectors
from evolution.optimizer import Evaluation
from evolution.registry import OPTIMIZERS, UnknownOptimizerError, optimizer_class
from evolution.steady_state import SteadyStateConfig, SteadyStateFsm
from sim_fallback.functions import sphere
from fsm_cases import fsm_score, toy_fsm_space


def ones(genome) -> float:
    return float(genome.count("1"))


def shifted_sphere(genome) -> float:
    return sphere(np.asarray(genome) * 4.0 - 2.0)  # optimum inside the [0, 1] box, at 0.5


# name -> (make an optimizer with a seed, fitness of a genome)
CASES = {
    "bitstring-ga": (lambda seed: BitStringGA(GAConfig(population_size=6, generations=5), BitStrings(16), Direction.MAXIMIZE, seed), ones),
    "cmaes": (lambda seed: CMAES(CMAESConfig(popsize=6), RealVectors(4), Direction.MINIMIZE, seed), shifted_sphere),
    "gp-bo": (lambda seed: GaussianProcessBO(GPBOConfig(max_evaluations=40, random_candidates=256, local_candidates=64), RealVectors(4), Direction.MINIMIZE, seed), shifted_sphere),
    "steady-state": (lambda seed: SteadyStateFsm(SteadyStateConfig(population_size=6, max_evaluations=60), toy_fsm_space(), Direction.MAXIMIZE, seed), fsm_score),
}
BATCH_OPTIMIZERS = ("bitstring-ga", "cmaes")  # a whole generation per ask; the steady-state one breeds per result


def test_every_registered_optimizer_is_checked_here():
    assert set(CASES) == set(OPTIMIZERS)


def evaluate(candidates, fitness) -> list[Evaluation]:
    return [Evaluation(c.number, fitness(c.genome)) for c in candidates]


@pytest.mark.parametrize("name", CASES)
def test_same_seed_and_same_tells_give_the_same_asks(name):
    make, fitness = CASES[name]
    a, b = make(3), make(3)
    for _ in range(3):
        batch_a, batch_b = a.ask(2), b.ask(2)
        assert batch_a == batch_b and batch_a
        a.tell(evaluate(batch_a, fitness))
        b.tell(evaluate(batch_b, fitness))
    assert [c.genome for c in make(4).ask(2)] != [c.genome for c in make(3).ask(2)]


@pytest.mark.parametrize("name", CASES)
def test_a_state_dict_mid_batch_restores_an_optimizer_with_the_same_future(name):
    make, fitness = CASES[name]
    live = make(5)
    for _ in range(2):
        live.tell(evaluate(live.ask(6), fitness))
    batch = live.ask(6)
    live.tell(evaluate(batch[:2], fitness))  # part of a batch told, as when a server dies mid-batch
    state = json.loads(json.dumps(live.state_dict()))  # plain JSON, as stored
    restored = OPTIMIZERS[name].from_state_dict(state, live.space)
    assert restored.state_dict() == live.state_dict()
    for optimizer in (live, restored):
        optimizer.tell(evaluate(batch[2:], fitness))
    assert restored.ask(6) == live.ask(6)


@pytest.mark.parametrize("name", BATCH_OPTIMIZERS)
def test_a_batch_is_asked_only_when_the_last_one_is_told(name):
    make, fitness = CASES[name]
    optimizer = make(1)
    batch = optimizer.ask(1)
    assert len(batch) == 6 and optimizer.ask(6) == []
    assert [c.number for c in batch] == list(range(6)) and len({(c.generation, c.index) for c in batch}) == 6
    optimizer.tell(evaluate(batch[:5], fitness))
    assert optimizer.ask(6) == []
    optimizer.tell(evaluate(batch[5:], fitness))
    assert [c.number for c in optimizer.ask(6)] == list(range(6, 12))


@pytest.mark.parametrize("name", CASES)
def test_telling_an_unknown_or_told_candidate_is_refused_and_changes_nothing(name):
    make, fitness = CASES[name]
    optimizer = make(2)
    batch = optimizer.ask(6)
    optimizer.tell(evaluate(batch[:1], fitness))
    before = optimizer.state_dict()
    for bad in ([Evaluation(batch[0].number, 1.0)], [Evaluation(99, 1.0)], [Evaluation(batch[1].number, float("nan"))],
                [Evaluation(batch[1].number, 1.0), Evaluation(batch[1].number, 2.0)]):
        with pytest.raises(ValueError):
            optimizer.tell(bad)
        assert optimizer.state_dict() == before


@pytest.mark.parametrize("name", CASES)
def test_a_batch_of_given_up_candidates_stops_the_optimizer_as_failed(name):
    make, _ = CASES[name]
    optimizer = make(2)
    optimizer.tell([Evaluation(c.number, None) for c in optimizer.ask(6)])
    assert optimizer.stop() is not None and optimizer.stop().failed
    assert optimizer.ask(6) == []


def test_an_optimizer_refuses_a_genome_space_it_cannot_search():
    with pytest.raises(ValueError, match="searches bits genomes, not real-vector"):
        BitStringGA(GAConfig(), RealVectors(3), Direction.MAXIMIZE, 0)
    with pytest.raises(ValueError, match="searches real-vector genomes, not bits"):
        CMAES(CMAESConfig(), BitStrings(8), Direction.MINIMIZE, 0)
    with pytest.raises(UnknownOptimizerError, match="known: bitstring-ga, cmaes, gp-bo"):
        optimizer_class("simulated-annealing")


# ---- CMA-ES specifics --------------------------------------------------------------------


def _bare_pycma(seed: int, dimension: int, popsize: int, x0: list[float]):
    """pycma's own ask/tell loop with the same options and the same source of normal deviates as our wrapper."""
    import cma

    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xC3A, 1]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return cma.CMAEvolutionStrategy(
            x0, 0.5, {"bounds": [[0.0] * dimension, [1.0] * dimension], "tolfun": 5e-3, "tolx": 5e-3, "maxiter": 500,
                      "randn": lambda *shape: rng.standard_normal(shape), "verbose": -9, "popsize": popsize},
        )


def test_cmaes_asks_exactly_what_bare_pycma_asks_and_stops_when_it_stops():
    ours = CMAES(CMAESConfig(popsize=8), RealVectors(5), Direction.MINIMIZE, 7)
    bare = _bare_pycma(7, 5, 8, ours.x0)
    while not bare.stop():
        expected = [list(np.clip(x, 0.0, 1.0)) for x in bare.ask()]
        batch = ours.ask(8)
        assert [c.genome for c in batch] == expected
        values = [shifted_sphere(c.genome) for c in batch]
        bare.tell([np.asarray(g) for g in expected], values)
        ours.tell([Evaluation(c.number, v) for c, v in zip(batch, values)])
    assert ours.stop() is not None and not ours.stop().failed and ours.generation == bare.countiter


def test_cmaes_maximising_is_minimising_the_negation():
    up = CMAES(CMAESConfig(popsize=6), RealVectors(3), Direction.MAXIMIZE, 1)
    down = CMAES(CMAESConfig(popsize=6), RealVectors(3), Direction.MINIMIZE, 1)
    for _ in range(5):
        a, b = up.ask(6), down.ask(6)
        assert a == b
        up.tell([Evaluation(c.number, -shifted_sphere(c.genome)) for c in a])
        down.tell([Evaluation(c.number, shifted_sphere(c.genome)) for c in b])


def test_cmaes_tells_pycma_the_batch_median_for_a_given_up_candidate():
    gave_up = CMAES(CMAESConfig(popsize=6), RealVectors(3), Direction.MINIMIZE, 1)
    by_hand = CMAES(CMAESConfig(popsize=6), RealVectors(3), Direction.MINIMIZE, 1)
    batch, same = gave_up.ask(6), by_hand.ask(6)
    values = [shifted_sphere(c.genome) for c in batch]
    gave_up.tell([Evaluation(c.number, None if i == 2 else v) for i, (c, v) in enumerate(zip(batch, values))])
    median = float(np.median([v for i, v in enumerate(values) if i != 2]))
    by_hand.tell([Evaluation(c.number, median if i == 2 else v) for i, (c, v) in enumerate(zip(same, values))])
    assert gave_up.ask(6) == by_hand.ask(6)
    assert gave_up.state_dict()["told_batches"][0][2] is None  # the log keeps "given up", not the stand-in


def test_cmaes_settings_and_x0_are_checked():
    with pytest.raises(ValueError, match="sigma0"):
        CMAESConfig(sigma0=0)
    with pytest.raises(GenomeError, match=r"cmaes.x0\[1\]"):
        CMAES(CMAESConfig(x0=[0.5, 2.0, 0.5]), RealVectors(3), Direction.MINIMIZE, 0)
    with pytest.raises(ValueError, match="inside the kind's genome box"):
        CMAES(CMAESConfig(bounds=(-1.0, 1.0)), RealVectors(3), Direction.MINIMIZE, 0)


def test_cmaes_replay_that_does_not_reproduce_the_last_ask_fails_loudly():
    optimizer = CMAES(CMAESConfig(popsize=6), RealVectors(3), Direction.MINIMIZE, 1)
    batch = optimizer.ask(6)
    optimizer.tell(evaluate(batch, shifted_sphere))
    optimizer.ask(6)
    state = optimizer.state_dict()
    state["told_batches"][0][0] += 1.0  # as if pycma had sampled differently on replay
    with pytest.raises(RuntimeError, match="did not reproduce the last batch"):
        CMAES.from_state_dict(state, RealVectors(3))


def test_cmaes_candidates_stay_inside_the_genome_box():
    optimizer = CMAES(CMAESConfig(popsize=12, sigma0=2.0, x0=[0.0, 1.0]), RealVectors(2), Direction.MINIMIZE, 3)
    space = RealVectors(2)
    for _ in range(10):
        batch = optimizer.ask(12)
        for c in batch:
            space.validate(c.genome)
        optimizer.tell(evaluate(batch, shifted_sphere))
