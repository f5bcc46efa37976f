"""Generational bit-string GA of the seed (rcx-tactile-wall-following-ga-lwr.txt, section 6).

Pure code: numpy and the standard library only, no I/O.  :class:`BitStringGA`
is an :class:`~evolution.optimizer.Optimizer`: its generation is one
batch of ``population_size``; it breeds the next one once every member of
the current one has been told.

Randomness is derived from (run seed, generation), never from hidden state,
so a restarted server that reloads the state breeds exactly the same
generation g+1 as the server that died.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any, Sequence

import numpy as np
from annotated_types import Interval

from evolution.fields import Count, Number, check_bounds, restore
from evolution.direction import Direction
from evolution.genomes import BitStrings, GenomeSpace
from evolution.optimizer import BatchOut, Candidate, Evaluation, Optimizer, StopReason

OPERATOR_RANDOM = "random-init"
OPERATOR_CROSSOVER = "two-point-crossover+mutation"
OPERATOR_COPY = "copy+mutation"
OPERATOR_ELITE = "elite"


@dataclass(frozen=True)
class GAConfig:
    """Bit-string GA settings (run config key ``ga``); the defaults are the seed's (section 6).

    This dataclass is the only definition: the API validates run configs
    against it directly, so a limit written here is the API's limit too.
    """

    # Read by pydantic at the API edge (the field docstrings become the OpenAPI descriptions).
    __pydantic_config__ = {"use_attribute_docstrings": True, "extra": "forbid"}

    population_size: Annotated[Count, Interval(ge=2, le=10_000)] = 10
    """individuals per generation"""
    generations: Annotated[Count, Interval(ge=1, le=100_000)] = 20
    """the run stops after this many generations"""
    crossover_probability: Annotated[Number, Interval(ge=0.0, le=1.0)] = 0.7
    """chance that a pair of parents is recombined by two-point crossover"""
    mutation_probability: Annotated[Number, Interval(ge=0.0, le=1.0)] = 0.01
    """chance that a bit flips, per bit"""
    scaling_multiplier: Annotated[Number, Interval(gt=1.0, le=10.0)] = 2.0
    """Goldberg's linear scaling: copies of the best individual expected in the mating pool (the average one expects 1)"""
    elitism: Annotated[Count, Interval(ge=0, le=9_999)] = 0
    """best individuals copied unchanged into the next generation; off in the seed"""

    def __post_init__(self) -> None:
        check_bounds(self)
        if not self.elitism < self.population_size:
            raise ValueError("elitism must be in [0, population_size)")


@dataclass(frozen=True)
class Offspring:
    """A bred genome and how it was made (indices into the parent generation)."""

    genome: str
    operator: str
    parent_a: int | None = None
    parent_b: int | None = None


def generation_rng(seed: int, generation: int) -> np.random.Generator:
    # SeedSequence mixes both words: generations get independent streams.
    return np.random.default_rng(np.random.SeedSequence([seed & 0xFFFFFFFF, generation]))


def linear_scaling(fitness: Sequence[float], multiplier: float = 2.0) -> np.ndarray:
    """Goldberg's linear fitness scaling, written so negative fitness is handled.

    Classical scaling f' = a*f + b keeps the mean (f'_avg = f_avg) and maps the
    best to multiplier * f_avg.  That breaks for negative fitness (the rotation
    count goes negative when a robot backs up): a negative mean makes every
    scaled value negative.  We therefore scale deviations from the mean, which
    is the same mapping expressed on a unit mean and is invariant to shifting
    all fitness values:

        f' = 1 + (multiplier - 1) * (f - f_avg) / (f_max - f_avg)

    so the average individual expects one copy and the best ``multiplier``
    copies.  Where that would make the worst individual negative, the slope is
    reduced so the worst maps to exactly 0 (Goldberg's fallback):

        f' = (f - f_min) / (f_avg - f_min)

    A population of equal fitness gets uniform selection.  The result always
    has mean 1, so selection probabilities are f' / N.
    """
    f = np.asarray(fitness, dtype=float)
    if f.ndim != 1 or f.size == 0:
        raise ValueError("fitness must be a non-empty 1-D sequence")
    if not np.all(np.isfinite(f)):
        raise ValueError("fitness values must be finite")
    f_avg, f_max, f_min = f.mean(), f.max(), f.min()
    if f_max - f_avg <= 1e-12 * max(1.0, abs(f_max)):
        return np.ones_like(f)
    scaled = 1.0 + (multiplier - 1.0) * (f - f_avg) / (f_max - f_avg)
    if scaled.min() < 0.0:
        scaled = (f - f_min) / (f_avg - f_min)
    return scaled


def selection_probabilities(fitness: Sequence[float], multiplier: float = 2.0) -> np.ndarray:
    scaled = linear_scaling(fitness, multiplier)
    return scaled / scaled.sum()


def roulette_select(rng: np.random.Generator, probabilities: np.ndarray, count: int) -> np.ndarray:
    """Fitness-proportionate selection: ``count`` independent spins of the wheel."""
    return rng.choice(len(probabilities), size=count, replace=True, p=probabilities)


def two_point_crossover(rng: np.random.Generator, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Swap the segment between two distinct cut points; bits keep their positions."""
    n = a.size
    lo, hi = sorted(rng.choice(np.arange(1, n), size=2, replace=False))
    child_a, child_b = a.copy(), b.copy()
    child_a[lo:hi], child_b[lo:hi] = b[lo:hi], a[lo:hi]
    return child_a, child_b


def bit_flip_mutation(rng: np.random.Generator, bits: np.ndarray, rate: float) -> np.ndarray:
    flips = rng.random(bits.size) < rate
    return np.where(flips, 1 - bits, bits).astype(np.uint8)


def to_bits(genome: str) -> np.ndarray:
    return np.frombuffer(genome.encode("ascii"), dtype=np.uint8) - ord("0")


def to_genome(bits: np.ndarray) -> str:
    return (bits.astype(np.uint8) + ord("0")).tobytes().decode("ascii")


def breed(config: GAConfig, seed: int, generation: int, parents: np.ndarray, scores: np.ndarray) -> list[Offspring]:
    """Breed generation ``generation + 1`` from the evaluated parents of ``generation``.

    ``scores`` is larger-is-better (the fitness turned by the run's
    direction); linear scaling is shift-invariant, so a minimised fitness
    works as its negation.
    """
    rng = generation_rng(seed, generation + 1)
    children: list[Offspring] = []
    for idx in np.argsort(-scores, kind="stable")[: config.elitism]:
        children.append(Offspring(to_genome(parents[idx]), OPERATOR_ELITE, int(idx)))

    probabilities = selection_probabilities(scores, config.scaling_multiplier)
    while len(children) < config.population_size:
        ia, ib = (int(i) for i in roulette_select(rng, probabilities, 2))
        if rng.random() < config.crossover_probability:
            ca, cb = two_point_crossover(rng, parents[ia], parents[ib])
            operator = OPERATOR_CROSSOVER
        else:
            ca, cb = parents[ia].copy(), parents[ib].copy()
            operator = OPERATOR_COPY
        for child, first, second in ((ca, ia, ib), (cb, ib, ia)):
            if len(children) == config.population_size:
                break
            mutated = bit_flip_mutation(rng, child, config.mutation_probability)
            if operator == OPERATOR_COPY:
                children.append(Offspring(to_genome(mutated), operator, first))
            else:
                children.append(Offspring(to_genome(mutated), operator, first, second))
    return children


class BitStringGA(Optimizer):
    """Generational GA over fixed-length bit strings: one generation is one batch.

    State between generations is just the evaluated parents of the last
    generation told; given-up individuals are left out of breeding.
    """

    name = "bitstring-ga"
    settings_field = "ga"
    settings_type = GAConfig
    spaces = (BitStrings,)

    def __init__(self, settings: GAConfig, space: GenomeSpace, direction: Direction, seed: int) -> None:
        super().__init__(settings, space, direction, seed)
        if space.length < 2:
            raise ValueError("genome_bits must be at least 2 for two-point crossover")
        self._generation = 0
        self._out = BatchOut()
        self._parents: list[tuple[int, str, float]] = []  # (number, genome, fitness) of the last generation told
        self._stop: StopReason | None = None

    @property
    def config(self) -> GAConfig:
        return self.settings

    @property
    def generation(self) -> int:
        return self._generation

    @classmethod
    def generation_limit_of(cls, settings) -> int:
        return settings.generations

    def ask(self, n: int) -> list[Candidate]:
        if self._stop is not None or self._out:
            return []
        if self._generation == 0:
            rng = generation_rng(self.seed, 0)
            bits = rng.integers(0, 2, size=(self.settings.population_size, self.space.length), dtype=np.uint8)
            bred = [Offspring(to_genome(row), OPERATOR_RANDOM) for row in bits]
        else:
            numbers = [p[0] for p in self._parents]
            parents = np.stack([to_bits(p[1]) for p in self._parents])
            bred = breed(self.settings, self.seed, self._generation - 1, parents, self.direction.scores([p[2] for p in self._parents]))
        candidates = []
        for index, child in enumerate(bred):
            parent_numbers = tuple(numbers[p] for p in (child.parent_a, child.parent_b) if p is not None) if self._generation else ()
            candidates.append(Candidate(self._next_number, child.genome, child.operator, self._generation, index, parent_numbers))
            self._next_number += 1
        self._out.open(candidates)
        return candidates

    def tell(self, results: Sequence[Evaluation]) -> None:
        generation = self._out.tell(results)
        if generation is None:
            return
        # The whole generation is in: its evaluated members become the parents (in index order, as bred).
        self._parents = [(number, genome, fitness) for number, genome, fitness in generation if fitness is not None]
        told_generation = self._generation
        self._generation += 1
        if not self._parents:
            self._stop = StopReason(f"generation {told_generation} has no evaluated individual: every trial failed", failed=True)
        elif self._generation >= self.settings.generations:
            self._stop = StopReason(f"generation limit {self.settings.generations} reached")

    def stop(self) -> StopReason | None:
        return self._stop

    def state_dict(self) -> dict[str, Any]:
        return {
            **self._common_state(),
            "genome_bits": self.space.length,
            "generation": self._generation,
            **self._out.state(),
            "parents": [list(p) for p in self._parents],
            "stop": None if self._stop is None else {"message": self._stop.message, "failed": self._stop.failed},
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any], space: GenomeSpace) -> "BitStringGA":
        ga = cls(restore(GAConfig, state["settings"]), space, Direction(state["direction"]), state["seed"])
        if space.length != state["genome_bits"]:
            raise ValueError(f"state is for {state['genome_bits']}-bit genomes, the space has {space.length}")
        ga._generation = state["generation"]
        ga._next_number = state["next_number"]
        ga._out = BatchOut.from_state(state)
        ga._parents = [(int(n), g, float(f)) for n, g, f in state["parents"]]
        ga._stop = StopReason(**state["stop"]) if state["stop"] else None
        return ga
