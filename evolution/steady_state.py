"""Steady-state tournament evolution of FSMs (biped-fsm-evolution.txt, section 3.2), as an
:class:`~evolution.optimizer.Optimizer`.

Pure code: numpy and the standard library only, no I/O.

The seed's loop: evaluate an initial population; then, over and over, pick
two parents by tournament, make two offspring by crossover (p = 0.10) and
mutation (structural 0.02, parametric 0.03), insert them in place of the two
worst individuals, and evaluate them.

**No generation barrier.**  On a fleet, trials finish at different times, so
this optimizer never waits for a batch:

* every candidate is its own batch (``Candidate.batch``), so the run service
  tells each one as soon as its result is in;
* ``ask(n)`` gives at most ``n`` offspring (``n`` is how many robots are free
  now, 0 when all are busy), breeding from whoever is evaluated at that
  moment.  Offspring are bred in pairs; when only one is wanted the second
  waits, already bred, for the next ask;
* the initial population is asked in full on the first ask (the queue holds
  what the robots cannot take yet), as the seed evaluates it first.

**Replacement.**  A told offspring takes the place of the worst member of
the population, never of itself or its sibling: in the seed's sequential
loop the two offspring replace the two worst, and an offspring worse than
everyone still enters (it is the next one to go).  A given-up offspring (all
its trials failed) enters nothing.  The population never exceeds
``population_size``; while initial members are still out it may be smaller.

**Randomness** of pair p comes from ``SeedSequence([seed, 0xF5A, p])`` and
of the initial population from ``SeedSequence([seed, 0xF5A])``; breeding
also reads the population, so the state holds the population, the
candidates out and the offspring bred but not yet asked.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any, Literal, Sequence

import numpy as np
from annotated_types import Interval, MinLen

from evolution.fields import Count, Number, check_bounds, restore
from evolution.direction import Direction
from evolution.fsm import Fsm, FsmSpace, crossover, linear_fsm, mutate_parameters, mutate_structure, random_fsm
from evolution.genomes import GenomeSpace
from evolution.optimizer import Candidate, Evaluation, Optimizer, StopReason, check_tells

OPERATOR_LINEAR = "linear-init"
OPERATOR_RANDOM = "random-init"


@dataclass(frozen=True)
class SteadyStateConfig:
    """Steady-state FSM evolution settings (run config key ``steady_state``); defaults are the seed's (section 4.1) where it gives one.

    This dataclass is the only definition: the API validates run configs against it.
    """

    __pydantic_config__ = {"use_attribute_docstrings": True, "extra": "forbid"}

    population_size: Annotated[Count, Interval(ge=2, le=100_000)] = 400
    """individuals in the population (the seed: 400)"""
    max_evaluations: Annotated[Count, Interval(ge=2, le=100_000_000)] = 20_000
    """stop once this many candidates have been evaluated (initial population included)"""
    crossover_probability: Annotated[Number, Interval(ge=0.0, le=1.0)] = 0.10
    """chance that the two parents swap one state (section 3.2.1)"""
    structural_mutation_probability: Annotated[Number, Interval(ge=0.0, le=1.0)] = 0.02
    """chance, per offspring and per each of the five structural mutations of Fig. 3, that it is applied"""
    parametric_mutation_probability: Annotated[Number, Interval(ge=0.0, le=1.0)] = 0.03
    """chance, per value of the FSM, that it creeps (section 3.2.2)"""
    creep: Annotated[Number, Interval(gt=0.0, le=1.0)] = 0.1
    """a parametric mutation's step: normal, with this fraction of the value's range as standard deviation (the seed: "a small, random amount")"""
    tournament_size: Annotated[Count, Interval(ge=1, le=100_000)] = 2
    """individuals per tournament (the seed gives none; 2 is the common choice)"""
    tournament_probability: Annotated[Number, Interval(ge=0.0, le=1.0)] = 0.75
    """chance that the best of a tournament wins; otherwise another of its members, at random"""
    initial_population: Literal["linear", "random"] = "linear"
    """linear FSMs from the reference states (state i -> i+1, the last -> 1), or general random FSMs (section 3.3)"""
    reference_states: Annotated[list[list[Number]], MinLen(1)] | None = None
    """the rough reference states of linear FSMs, each a full state's variables; default the robot kind's"""
    random_max_states: Annotated[Count, Interval(ge=1, le=1000)] = 4
    """a random initial FSM has 1 to this many states"""

    def __post_init__(self) -> None:
        check_bounds(self)
        if not self.population_size <= self.max_evaluations:
            raise ValueError("max_evaluations must be at least population_size")
        if not self.tournament_size <= self.population_size:
            raise ValueError("tournament_size must be in [1, population_size]")


@dataclass
class _Member:
    number: int
    genome: dict[str, Any]
    fitness: float


class SteadyStateFsm(Optimizer):
    name = "steady-state"
    settings_field = "steady_state"
    settings_type = SteadyStateConfig
    spaces = (FsmSpace,)
    steady_state = True

    def __init__(self, settings: SteadyStateConfig, space: GenomeSpace, direction: Direction, seed: int) -> None:
        super().__init__(settings, space, direction, seed)
        self.space: FsmSpace
        references = settings.reference_states if settings.reference_states is not None else self.space.reference_states
        if settings.initial_population == "linear":
            if not references:
                raise ValueError("linear initial FSMs need reference states, and this robot kind has none: give steady_state.reference_states")
            self._references = [self.space.check_variables(s, f"steady_state.reference_states[{i}]") for i, s in enumerate(references)]
            if len(self._references) > self.space.max_states:
                raise ValueError(f"at most {self.space.max_states} reference states")
        else:
            self._references = []
        self._population: list[_Member] = []
        self._out: dict[int, tuple[int | None, dict[str, Any]]] = {}  # asked, not told: number -> (its sibling's number or None, genome)
        self._spare: list[Candidate] = []  # bred, not yet asked
        self._initial_asked = False
        self._pairs_bred = 0
        self._evaluated = 0
        self._given_up = 0

    # -- asking --

    @property
    def generation(self) -> int:
        """Offspring told, in population sizes: "generation" g has seen g * population_size offspring."""
        return max(0, self._evaluated - self.settings.population_size) // self.settings.population_size

    @classmethod
    def generation_limit_of(cls, settings: SteadyStateConfig) -> int:
        # The initial population is generation 0 and offspring k is 1 + k // P, so 1500 evaluations of
        # P = 40 make generations 0..37: 38 of them, as a GA's "generations" counts its own.
        offspring = max(0, settings.max_evaluations - settings.population_size)
        return 1 + -(-offspring // settings.population_size)

    def _asked(self) -> int:
        return self._next_number - len(self._spare)

    def ask(self, n: int) -> list[Candidate]:
        if self.stop() is not None:
            return []
        if not self._initial_asked:
            self._initial_asked = True
            return self._initial_candidates()
        room = self.settings.max_evaluations - self._asked()
        wanted = min(max(n, 0), room)
        if len(self._population) < 2 and not self._spare:
            return []  # nothing to breed from yet: the next tell asks again
        out: list[Candidate] = []
        while len(out) < wanted:
            if not self._spare:
                self._spare = self._breed_pair()
            candidate = self._spare.pop(0)
            self._out[candidate.number] = (self._sibling_of(candidate), candidate.genome)
            out.append(candidate)
        return out

    def _sibling_of(self, candidate: Candidate) -> int:
        # After the initial population (numbers 0 .. P-1), offspring are numbered in pairs P + 2k, P + 2k + 1.
        first = self.settings.population_size
        return candidate.number + 1 if (candidate.number - first) % 2 == 0 else candidate.number - 1

    def _initial_candidates(self) -> list[Candidate]:
        rng = np.random.default_rng(np.random.SeedSequence([self.seed & 0xFFFFFFFF, 0xF5A]))
        candidates = []
        for index in range(self.settings.population_size):
            if self.settings.initial_population == "linear":
                fsm, operator = linear_fsm(self.space, self._references, rng), OPERATOR_LINEAR
            else:
                fsm, operator = random_fsm(self.space, rng, self.settings.random_max_states), OPERATOR_RANDOM
            number = self._next_number
            self._next_number += 1
            candidates.append(Candidate(number, self.space.to_json(fsm), operator, 0, index, batch=number))
            self._out[number] = (None, candidates[-1].genome)
        return candidates

    def _breed_pair(self) -> list[Candidate]:
        rng = np.random.default_rng(np.random.SeedSequence([self.seed & 0xFFFFFFFF, 0xF5A, self._pairs_bred]))
        self._pairs_bred += 1
        a = self._tournament(rng, exclude=None)
        b = self._tournament(rng, exclude=a)
        parents = (self._population[a], self._population[b])
        children = [self.space.parse(parents[0].genome), self.space.parse(parents[1].genome)]
        crossed = rng.random() < self.settings.crossover_probability
        if crossed:
            children = list(crossover(children[0], children[1], rng))
        candidates = []
        for child in children:
            child, structural = self._mutate(child, rng)
            operator = "+".join((["crossover"] if crossed else []) + structural + ["parametric"])
            number = self._next_number
            self._next_number += 1
            # Offspring k (from 0) is "generation" 1 + k // P at index k % P: unique, as the trial seeds need.
            k = number - self.settings.population_size
            generation, index = 1 + k // self.settings.population_size, k % self.settings.population_size
            candidates.append(Candidate(number, self.space.to_json(child), operator, generation, index, (parents[0].number, parents[1].number), batch=number))
        return candidates

    def _mutate(self, fsm: Fsm, rng: np.random.Generator) -> tuple[Fsm, list[str]]:
        fsm, structural = mutate_structure(fsm, self.space, self.settings.structural_mutation_probability, self.settings.creep, rng)
        fsm = mutate_parameters(fsm, self.space, self.settings.parametric_mutation_probability, self.settings.creep, rng)
        return fsm, structural

    def _tournament(self, rng: np.random.Generator, exclude: int | None) -> int:
        """Index of the winner of one tournament among the population (``exclude`` takes no part, when others can)."""
        pool = [i for i in range(len(self._population)) if i != exclude] or list(range(len(self._population)))
        size = min(self.settings.tournament_size, len(pool))
        entrants = [pool[int(k)] for k in rng.choice(len(pool), size=size, replace=False)]
        entrants.sort(key=lambda i: (-self.direction.sign * self._population[i].fitness, self._population[i].number))
        if len(entrants) == 1 or rng.random() < self.settings.tournament_probability:
            return entrants[0]
        return entrants[1 + int(rng.integers(len(entrants) - 1))]

    # -- telling --

    def tell(self, results: Sequence[Evaluation]) -> None:
        check_tells(results, set(self._out))
        for r in results:
            sibling, genome = self._out.pop(r.number)
            self._evaluated += 1
            if r.fitness is None:
                self._given_up += 1
                continue
            self._insert(_Member(r.number, genome, float(r.fitness)), keep={r.number, sibling})

    def _insert(self, member: _Member, keep: set[int | None]) -> None:
        self._population.append(member)
        while len(self._population) > self.settings.population_size:
            candidates = [i for i, m in enumerate(self._population) if m.number not in keep]
            worst = min(candidates, key=lambda i: (self.direction.sign * self._population[i].fitness, -self._population[i].number))
            del self._population[worst]

    def stop(self) -> StopReason | None:
        if self._evaluated >= self.settings.max_evaluations and not self._out:
            return StopReason(f"{self._evaluated} evaluations, the limit")
        if self._initial_asked and not self._out and len(self._population) < 2 and not self._spare:
            return StopReason(f"{self._given_up} of {self._evaluated} candidates given up: fewer than two evaluated individuals to breed from", failed=True)
        return None

    @property
    def population(self) -> list[tuple[int, dict[str, Any], float]]:
        """(number, genome, fitness) of the current population, in the order members entered."""
        return [(m.number, m.genome, m.fitness) for m in self._population]

    # -- state --

    def state_dict(self) -> dict[str, Any]:
        return {
            **self._common_state(),
            "references": [list(r) for r in self._references],
            "population": [[m.number, m.genome, m.fitness] for m in self._population],
            "out": [[number, sibling, genome] for number, (sibling, genome) in self._out.items()],
            "spare": [_candidate_state(c) for c in self._spare],
            "initial_asked": self._initial_asked,
            "pairs_bred": self._pairs_bred,
            "evaluated": self._evaluated,
            "given_up": self._given_up,
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any], space: GenomeSpace) -> "SteadyStateFsm":
        settings = restore(SteadyStateConfig, state["settings"])
        optimizer = cls(settings, space, Direction(state["direction"]), state["seed"])
        optimizer._next_number = state["next_number"]
        optimizer._references = [tuple(r) for r in state["references"]]
        optimizer._population = [_Member(n, g, f) for n, g, f in state["population"]]
        optimizer._out = {int(n): (s, g) for n, s, g in state["out"]}
        optimizer._spare = [_candidate_from_state(c) for c in state["spare"]]
        for key in ("initial_asked", "pairs_bred", "evaluated", "given_up"):
            setattr(optimizer, f"_{key}", state[key])
        return optimizer


def _candidate_state(c: Candidate) -> dict[str, Any]:
    return {"number": c.number, "genome": c.genome, "operator": c.operator, "generation": c.generation, "index": c.index, "parents": list(c.parents)}


def _candidate_from_state(raw: dict[str, Any]) -> Candidate:
    return Candidate(raw["number"], raw["genome"], raw["operator"], raw["generation"], raw["index"], tuple(raw["parents"]), batch=raw["number"])
