"""Generational bit-string GA of the seed (rcx-tactile-wall-following-ga-lwr.txt, section 6).

Pure code: numpy and the standard library only, no I/O.  The GA is an
ask/tell object in the style of pycma: it proposes a generation and takes the
fitness values back; it knows nothing about robots or databases.

Randomness is derived from (run seed, generation), never from hidden state,
so a restarted server that re-reads generation g from the database breeds
exactly the same generation g+1 as the server that died.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np

OPERATOR_RANDOM = "random-init"
OPERATOR_CROSSOVER = "two-point-crossover+mutation"
OPERATOR_COPY = "copy+mutation"
OPERATOR_ELITE = "elite"


@dataclass(frozen=True)
class GAConfig:
    """Defaults are the seed's settings (section 6)."""

    population_size: int = 10
    generations: int = 20
    crossover_probability: float = 0.7
    mutation_probability: float = 0.01  # per bit
    # Goldberg's linear-scaling multiplier: the best individual expects this
    # many copies in the mating pool, the average individual one.
    scaling_multiplier: float = 2.0
    elitism: int = 0  # best individuals copied unchanged; off as in the seed

    def __post_init__(self) -> None:
        if self.population_size < 2:
            raise ValueError("population_size must be at least 2")
        if self.generations < 1:
            raise ValueError("generations must be at least 1")
        if not 0.0 <= self.crossover_probability <= 1.0:
            raise ValueError("crossover_probability must be in [0, 1]")
        if not 0.0 <= self.mutation_probability <= 1.0:
            raise ValueError("mutation_probability must be in [0, 1]")
        if self.scaling_multiplier <= 1.0:
            raise ValueError("scaling_multiplier must be greater than 1")
        if not 0 <= self.elitism < self.population_size:
            raise ValueError("elitism must be in [0, population_size)")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Offspring:
    """A proposed individual and how it was made (indices into the parent generation)."""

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


class BitStringGA:
    """Ask/tell generational GA over fixed-length bit strings."""

    def __init__(self, config: GAConfig, genome_bits: int, seed: int) -> None:
        if genome_bits < 2:
            raise ValueError("genome_bits must be at least 2 for two-point crossover")
        self.config = config
        self.genome_bits = genome_bits
        self.seed = seed

    def state_dict(self) -> dict:
        """All the state there is: the rest lives in the stored population."""
        return {"optimizer": "bitstring-ga", "config": self.config.to_dict(), "genome_bits": self.genome_bits, "seed": self.seed}

    @classmethod
    def from_state_dict(cls, state: dict) -> "BitStringGA":
        return cls(GAConfig(**state["config"]), state["genome_bits"], state["seed"])

    def initial_population(self) -> list[Offspring]:
        rng = generation_rng(self.seed, 0)
        bits = rng.integers(0, 2, size=(self.config.population_size, self.genome_bits), dtype=np.uint8)
        return [Offspring(to_genome(row), OPERATOR_RANDOM) for row in bits]

    def next_generation(self, generation: int, genomes: Sequence[str], fitness: Sequence[float]) -> list[Offspring]:
        """Breed generation ``generation + 1`` from generation ``generation``.

        ``genomes`` and ``fitness`` are the evaluated parents; an individual
        whose trial was given up is simply left out by the caller.
        """
        if len(genomes) != len(fitness) or not genomes:
            raise ValueError("need one fitness value per genome, and at least one genome")
        cfg = self.config
        rng = generation_rng(self.seed, generation + 1)
        parents = np.stack([to_bits(g) for g in genomes])
        if parents.shape[1] != self.genome_bits:
            raise ValueError(f"genomes must have {self.genome_bits} bits")
        f = np.asarray(fitness, dtype=float)

        children: list[Offspring] = []
        for idx in np.argsort(-f, kind="stable")[: cfg.elitism]:
            children.append(Offspring(genomes[idx], OPERATOR_ELITE, int(idx)))

        probabilities = selection_probabilities(f, cfg.scaling_multiplier)
        while len(children) < cfg.population_size:
            ia, ib = (int(i) for i in roulette_select(rng, probabilities, 2))
            if rng.random() < cfg.crossover_probability:
                ca, cb = two_point_crossover(rng, parents[ia], parents[ib])
                operator = OPERATOR_CROSSOVER
            else:
                ca, cb = parents[ia].copy(), parents[ib].copy()
                operator = OPERATOR_COPY
            for child, first, second in ((ca, ia, ib), (cb, ib, ia)):
                if len(children) == cfg.population_size:
                    break
                mutated = bit_flip_mutation(rng, child, cfg.mutation_probability)
                if operator == OPERATOR_COPY:
                    children.append(Offspring(to_genome(mutated), operator, first))
                else:
                    children.append(Offspring(to_genome(mutated), operator, first, second))
        return children
