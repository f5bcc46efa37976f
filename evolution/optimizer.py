"""The optimizer seam: ask/tell over any genome space, in the style of pycma's ``OOOptimizer``.

Pure code, no I/O.  The run service is the only caller; it stores what the
optimizer asks for, runs trials, and tells it the outcome.  The rules every
optimizer keeps (tests/test_optimizers.py checks them for each one):

* ``ask(n)`` proposes new candidates.  ``n`` is how many the service could
  put on robots now: 0 while every robot is busy, never 0 when nothing is
  out.  An optimizer with a natural batch (a GA's generation, CMA-ES's
  lambda) returns its whole batch whatever ``n`` is, or nothing while the
  last batch has not been told.  A steady-state optimizer returns at most
  ``n``, each candidate its own batch (``Candidate.batch``), so each is told
  as soon as it is settled.
* Every candidate is told exactly once, with its fitness or as given up
  (``Evaluation(number, None)``: every trial of it failed).  Tells may come
  in any order and in parts.  Telling an unknown or already told candidate
  raises ``ValueError`` and changes nothing.
* ``stop()`` is ``None`` while the optimizer wants to go on, else a
  :class:`StopReason`; after it, ``ask`` returns nothing.
* Fitness is compared by the optimizer's :class:`Direction`.
* ``state_dict()`` is plain JSON (no pickle: loading a database row must
  never run code).  ``from_state_dict(state, space)`` rebuilds an optimizer
  whose every future ask equals the original's, bit for bit.  The service
  saves the state after every tell, in the transaction of the result that
  caused it.
* Randomness comes only from the seed given at construction.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass
from typing import Any, ClassVar, Sequence

from evolution.direction import Direction
from evolution.genomes import GenomeSpace


@dataclass(frozen=True)
class Candidate:
    """One proposed genome and how it was made."""

    number: int  # the optimizer's running number, unique within a run (0, 1, 2, ...)
    genome: Any  # the space's canonical JSON form
    operator: str
    generation: int  # the optimizer's generation, for curves; a steady-state optimizer counts its own
    index: int  # position within that generation
    parents: tuple[int, ...] = ()  # numbers of earlier candidates
    # The batch it is told in: candidates of one batch are told together, once
    # all are settled.  None: the ask's batch (the number of its first
    # candidate).  A steady-state optimizer gives each candidate its own
    # number here, so each is told the moment its result is in.
    batch: int | None = None


@dataclass(frozen=True)
class Evaluation:
    number: int
    fitness: float | None  # None: given up

    @property
    def given_up(self) -> bool:
        return self.fitness is None


@dataclass(frozen=True)
class StopReason:
    message: str
    failed: bool = False  # the run cannot go on (e.g. every candidate given up), as opposed to done

    def __str__(self) -> str:
        return self.message


class Optimizer(ABC):
    #: the name a run config selects it by (``"optimizer": "cmaes"``)
    name: ClassVar[str]
    #: the run config key holding its settings (``"cmaes": {...}``), and their frozen dataclass
    settings_field: ClassVar[str]
    settings_type: ClassVar[type]
    #: the genome spaces it can search
    spaces: ClassVar[tuple[type[GenomeSpace], ...]]
    #: asks at most n at a time, each candidate its own batch (no generation barrier); the run
    #: service then refuses what works per generation (the surrogate's sampling plan, re-measurements)
    steady_state: ClassVar[bool] = False
    #: its tell or the work before its next ask (a model's fit) may take seconds: the conductor always
    #: rehearses it outside the write lock and leaves results that land meanwhile for its next round
    slow_tell: ClassVar[bool] = False

    def __init__(self, settings: Any, space: GenomeSpace, direction: Direction, seed: int) -> None:
        if not isinstance(space, self.spaces):
            accepted = ", ".join(s.representation for s in self.spaces)
            raise ValueError(f"optimizer {self.name} searches {accepted} genomes, not {space.representation}")
        self.settings, self.space, self.direction, self.seed = settings, space, direction, seed
        self._next_number = 0  # the number the next candidate asked for gets

    @abstractmethod
    def ask(self, n: int) -> list[Candidate]: ...

    @abstractmethod
    def tell(self, results: Sequence[Evaluation]) -> None: ...

    @abstractmethod
    def stop(self) -> StopReason | None: ...

    def prepare(self, ahead: int = 1) -> None:
        """Do now the work an ``ask`` of up to ``ahead`` needs (a model's fit, its candidates), so that the ask itself is quick.

        The conductor calls it after a tell, outside the write transaction,
        with as many as the run's robots could take.  It changes no future
        ask: an optimizer that is not prepared does the same work in ``ask``.
        The default has nothing to do.
        """
        return None

    @property
    @abstractmethod
    def generation(self) -> int:
        """The generation the optimizer is in now (the one being asked or awaiting tells)."""

    @property
    def generation_limit(self) -> int | None:
        """At most this many generations, where the optimizer has such a limit."""
        return self.generation_limit_of(self.settings)

    @classmethod
    def generation_limit_of(cls, settings: Any) -> int | None:
        return None

    @abstractmethod
    def state_dict(self) -> dict[str, Any]: ...

    def _common_state(self) -> dict[str, Any]:
        """The part of every state_dict that is the same for each optimizer; subclasses add their own."""
        return {
            "optimizer": self.name,
            "settings": asdict(self.settings),
            "direction": self.direction.value,
            "seed": self.seed,
            "next_number": self._next_number,
        }

    @classmethod
    @abstractmethod
    def from_state_dict(cls, state: dict[str, Any], space: GenomeSpace) -> "Optimizer": ...


def check_tells(results: Sequence[Evaluation], waiting: set[int]) -> None:
    """Refuse, before anything changes, a tell of a candidate that is not waiting for one."""
    numbers = [r.number for r in results]
    if len(set(numbers)) != len(numbers):
        raise ValueError("the same candidate is told twice in one tell")
    unknown = [n for n in numbers if n not in waiting]
    if unknown:
        raise ValueError(f"candidate(s) {unknown} are not waiting for a tell (unknown, or told already)")
    for r in results:
        if r.fitness is not None and not (isinstance(r.fitness, (int, float)) and r.fitness == r.fitness and abs(r.fitness) != float("inf")):
            raise ValueError(f"candidate {r.number}: fitness must be a finite number or None (given up)")


class BatchOut:
    """The one batch a batch optimizer has out, and the tells it has had for it so far.

    Shared by the GA and CMA-ES: both ask a whole batch, take its tells in
    any order and in parts, and act once the batch is complete.
    """

    def __init__(self) -> None:
        self.waiting: list[tuple[int, Any]] = []  # (number, genome) in index order
        self.told: dict[int, float | None] = {}

    def __bool__(self) -> bool:
        return bool(self.waiting)

    def open(self, candidates: Sequence[Candidate]) -> None:
        self.waiting = [(c.number, c.genome) for c in candidates]
        self.told = {}

    def tell(self, results: Sequence[Evaluation]) -> list[tuple[int, Any, float | None]] | None:
        """Record tells; once every candidate is told, the batch as (number, genome, fitness) in index order."""
        check_tells(results, {n for n, _ in self.waiting} - set(self.told))
        for r in results:
            self.told[r.number] = None if r.fitness is None else float(r.fitness)
        if len(self.told) < len(self.waiting):
            return None
        complete = [(number, genome, self.told[number]) for number, genome in self.waiting]
        self.waiting, self.told = [], {}
        return complete

    def state(self) -> dict[str, Any]:
        return {"waiting": [[n, g] for n, g in self.waiting], "told": {str(k): v for k, v in self.told.items()}}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> "BatchOut":
        batch = cls()
        batch.waiting = [(int(n), g) for n, g in state["waiting"]]
        batch.told = {int(k): v for k, v in state["told"].items()}
        return batch
