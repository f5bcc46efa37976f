"""CMA-ES through pycma (``cma``), as an :class:`~evolution.optimizer.Optimizer`.

Pure code: no I/O.  pycma does the evolution strategy; this module only fits
it to the seam.  The defaults are the AsGuard seed's settings
(asguard-hybrid-leg-wheel-gaits-cmaes.txt, section 2.2.2): sigma0 0.5 on
genomes in [0, 1], fitness and parameter tolerances 5e-3, at most 500
generations, and "each evolution starts at a different essentially random
position in parameter space" (x0 drawn from the run seed unless given).

**State without pickle.**  pycma's own persistence is pickle, and loading a
database row must never be able to run code.  Copying pycma's internals
(mean, covariance, paths, step size, the fitness histories its termination
criteria read) into JSON would be tied to one pycma version's private
attributes.  Instead the state is the settings, the seed and every batch's
told fitness values; :meth:`CMAES.from_state_dict` replays them.  pycma is
deterministic once its normal deviates come from our own seeded
``numpy.random.Generator`` (its ``randn`` option), so the replay reproduces
each ask bit for bit; a digest of the last ask is stored and checked, so a
pycma upgrade that changed its sampling fails loudly instead of silently
continuing a different search.  A replay costs about 2 ms per generation on
10-D problems; the run service keeps live optimizers in a cache keyed by the
state's digest so it replays only after a restart.

**Given-up candidates.**  pycma needs a value for every member of the
batch.  A given-up candidate gets the median of the batch's measured values:
that is pycma's own rule for NaN values (``tell`` sets them to the median),
applied here explicitly so the replay log is plain numbers.  A batch where
every candidate was given up ends the run as failed.
"""

from __future__ import annotations

import hashlib
import math
import warnings
from dataclasses import dataclass
from typing import Annotated, Any, Sequence

import numpy as np
from annotated_types import Interval

from evolution.fields import Count, Number, check_bounds, restore
from evolution.direction import Direction
from evolution.genomes import GenomeSpace, RealVectors
from evolution.optimizer import BatchOut, Candidate, Evaluation, Optimizer, StopReason

OPERATOR_SAMPLE = "cmaes-sample"


@dataclass(frozen=True)
class CMAESConfig:
    """CMA-ES settings (run config key ``cmaes``); the defaults are the AsGuard seed's.

    This dataclass is the only definition: the API validates run configs against it.
    """

    __pydantic_config__ = {"use_attribute_docstrings": True, "extra": "forbid"}

    sigma0: Annotated[Number, Interval(ge=1e-12, le=1e3)] = 0.5
    """initial step size, in genome units (the genome box is usually [0, 1])"""
    popsize: Annotated[Count, Interval(ge=3, le=10_000)] | None = None
    """lambda, candidates per generation; default pycma's 4 + 3 ln N"""
    tolfun: Annotated[Number, Interval(ge=0.0, le=1e12)] = 5e-3
    """stop when the fitness values of recent generations differ by less than this"""
    tolx: Annotated[Number, Interval(ge=0.0, le=1e12)] = 5e-3
    """stop when the search moves less than this in parameter space"""
    max_generations: Annotated[Count, Interval(ge=1, le=100_000)] = 500
    """stop after this many generations"""
    bounds: tuple[Number, Number] | None = None
    """search box [low, high] for every coordinate; default the robot kind's genome box"""
    x0: list[Number] | None = None
    """initial mean; default uniformly random in the box, drawn from the run seed"""

    def __post_init__(self) -> None:
        # sigma0's limits: pycma diverges to NaN for a huge one and fails an assertion for a tiny one.
        check_bounds(self)
        if self.bounds is not None and not (all(math.isfinite(b) for b in self.bounds) and self.bounds[0] < self.bounds[1]):
            raise ValueError("bounds must be [low, high] with low < high")


class CMAES(Optimizer):
    name = "cmaes"
    settings_field = "cmaes"
    settings_type = CMAESConfig
    spaces = (RealVectors,)

    def __init__(self, settings: CMAESConfig, space: GenomeSpace, direction: Direction, seed: int) -> None:
        super().__init__(settings, space, direction, seed)
        if space.dimension < 2:
            raise ValueError("CMA-ES needs a genome of at least 2 coordinates (pycma)")
        self._low, self._high = self._box()
        x0 = settings.x0
        if x0 is None:
            start = np.random.default_rng(np.random.SeedSequence([seed & 0xFFFFFFFF, 0xC3A]))
            x0 = [float(v) for v in start.uniform(self._low, self._high)]
        self.x0 = space.validate(x0, field="cmaes.x0")
        if any(not lo <= x <= hi for x, lo, hi in zip(self.x0, self._low, self._high)):
            raise ValueError("cmaes.x0 must lie inside cmaes.bounds")
        self._told_batches: list[list[float | None]] = []
        self._out = BatchOut()
        self._batch: list[list[float]] = []  # the genomes pycma asked for last
        self._ask_digest: str | None = None
        self._stop: StopReason | None = None
        self._es = self._new_strategy()

    def _box(self) -> tuple[list[float], list[float]]:
        space: RealVectors = self.space  # type: ignore[assignment]
        if self.settings.bounds is None:
            return list(space.low), list(space.high)
        low, high = self.settings.bounds
        if any(low < lo or high > hi for lo, hi in zip(space.low, space.high)):
            raise ValueError(f"cmaes.bounds [{low:g}, {high:g}] must lie inside the kind's genome box")
        return [float(low)] * space.dimension, [float(high)] * space.dimension

    def _new_strategy(self):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # pycma's "no matplotlib, no cma.plot()": we never plot
            import cma  # imported here: pycma is slow to import and only CMA-ES runs need it

        rng = np.random.default_rng(np.random.SeedSequence([self.seed & 0xFFFFFFFF, 0xC3A, 1]))
        options = {
            "bounds": [self._low, self._high],
            "tolfun": self.settings.tolfun,
            "tolx": self.settings.tolx,
            "maxiter": self.settings.max_generations,
            # Our own generator, not numpy's global one: runs in one process must not share randomness.
            "randn": lambda *shape: rng.standard_normal(shape),
            "verbose": -9,
        }
        if self.settings.popsize is not None:
            options["popsize"] = self.settings.popsize
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "seed ... will never be used": right, randn is ours
            return cma.CMAEvolutionStrategy(self.x0, self.settings.sigma0, options)

    @property
    def generation(self) -> int:
        return len(self._told_batches)

    @classmethod
    def generation_limit_of(cls, settings) -> int:
        return settings.max_generations

    def ask(self, n: int) -> list[Candidate]:
        if self._stop is not None or self._out:
            return []
        self._ask_batch()
        candidates = [Candidate(self._next_number + index, genome, OPERATOR_SAMPLE, self.generation, index) for index, genome in enumerate(self._batch)]
        self._next_number += len(candidates)
        self._out.open(candidates)
        return candidates

    def _ask_batch(self) -> None:
        # Inside [low, high] by pycma's boundary handling; clipped once more so
        # that no rounding can put a genome outside the kind's box.
        batch = [np.clip(x, self._low, self._high) for x in self._es.ask()]
        self._batch = [[float(v) for v in x] for x in batch]
        self._ask_digest = _digest(self._batch)

    def tell(self, results: Sequence[Evaluation]) -> None:
        batch = self._out.tell(results)
        if batch is None:
            return
        values = [fitness for _, _, fitness in batch]
        self._told_batches.append(values)
        self._tell_strategy([genome for _, genome, _ in batch], values)

    def _tell_strategy(self, batch: list[list[float]], values: list[float | None]) -> None:
        measured = [v for v in values if v is not None]
        if not measured:
            self._stop = StopReason(f"generation {len(self._told_batches) - 1} has no evaluated candidate: every trial failed", failed=True)
            return
        median = float(np.median(measured))
        # pycma minimises: a maximised fitness is told as its negation.
        f = [-self.direction.sign * (median if v is None else v) for v in values]
        self._es.tell([np.asarray(x) for x in batch], f)
        stop = self._es.stop()
        if stop:
            self._stop = StopReason("pycma stopped: " + ", ".join(f"{k} {v:g}" if isinstance(v, (int, float)) else k for k, v in stop.items()))

    def stop(self) -> StopReason | None:
        return self._stop

    def state_dict(self) -> dict[str, Any]:
        return {
            **self._common_state(),
            "dimension": self.space.dimension,
            "x0": self.x0,
            "told_batches": [list(values) for values in self._told_batches],  # a copy: the live list keeps growing
            **self._out.state(),
            "last_ask_sha256": self._ask_digest,
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any], space: GenomeSpace) -> "CMAES":
        settings = dict(state["settings"])
        if settings.get("bounds") is not None:
            settings["bounds"] = tuple(settings["bounds"])
        if space.dimension != state["dimension"]:
            raise ValueError(f"state is for {state['dimension']}-D genomes, the space has {space.dimension}")
        es = cls(restore(CMAESConfig, settings), space, Direction(state["direction"]), state["seed"])
        if es.x0 != state["x0"]:  # drawn from the seed again; a mismatch means numpy's generator changed
            raise RuntimeError("the initial mean drawn from the run seed differs from the stored one; this run cannot continue bit for bit")
        for values in state["told_batches"]:
            es._ask_batch()
            es._told_batches.append(values)
            es._tell_strategy(es._batch, values)
        es._next_number = state["next_number"]
        es._out = BatchOut.from_state(state)
        if es._out:
            es._ask_batch()  # the batch out, asked again: it must be the very genomes stored
        if es._ask_digest != state["last_ask_sha256"] or (es._out and es._batch != [genome for _, genome in es._out.waiting]):
            raise RuntimeError(
                "replaying the stored CMA-ES tells did not reproduce the last batch asked "
                "(was pycma or numpy upgraded mid-run?); this run cannot continue bit for bit"
            )
        return es


def _digest(batch: list[list[float]]) -> str:
    return hashlib.sha256(np.asarray(batch, dtype=float).tobytes()).hexdigest()
