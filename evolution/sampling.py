"""Which individuals of a generation get a real trial (seed section 3's sampling strategy).

Pure code.  Given a freshly bred generation and every real measurement the
run has made so far, decide per individual:

* **reuse** — its genome was measured before: take the mean of those
  measurements instead of spending robot time again (``on_duplicate="reuse"``);
* **twin** — the same genome appears earlier in this generation: it waits for
  that one's measurement instead of costing a second trial;
* **real** — it gets a real trial now;
* **predicted** — its fitness comes from the LWR model (f̂, with ê stored).

The model never trains on predictions: it is rebuilt from the real
measurements alone each time it is consulted.

Fixed k (the seed): the k candidates with the largest f̂ + ê go to real
trials (smallest f̂ - ê for a minimised fitness).  Adaptive k (after lq-CMA-ES, peers.md): start with a few in that
order and keep adding real trials in model order until Kendall's tau between
the model's predictions and the measurements of this generation reaches the
target (at least three pairs are needed before tau is believed).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Literal, Sequence

import numpy as np
from annotated_types import Interval

from evolution.fields import Count, Flag, Number, check_bounds
from evolution.direction import Direction
from evolution.genomes import GenomeSpace
from evolution.surrogate import Distance, LWRSurrogate, kendall_tau

MIN_PAIRS_FOR_TAU = 3


@dataclass(frozen=True)
class SamplingSettings:
    """The LWR sampling strategy of seed section 3 (run config key ``surrogate``).

    Off by default, so the seed's plain GA stays reproducible.  This dataclass
    is the only definition: the API validates run configs against it.
    """

    __pydantic_config__ = {"use_attribute_docstrings": True, "extra": "forbid"}

    enabled: Flag = False
    """let the model decide which individuals of a generation get real trials"""
    real_per_generation: Annotated[Count, Interval(ge=1, le=10_000)] = 3
    """k: individuals with the best f̂ ± ê that get real trials"""
    full_real_every: Annotated[Count, Interval(ge=1, le=100_000)] = 5
    """M: every M-th generation is measured in full"""
    warmup_samples: Annotated[Count, Interval(ge=1, le=100_000)] = 20
    """N: real trials only until the model has this many samples"""
    adaptive: Flag = False
    """grow k until Kendall tau between model and truth reaches tau_target"""
    tau_target: Annotated[Number, Interval(ge=-1.0, le=1.0)] = 0.85
    """the rank agreement adaptive k stops at"""
    adaptive_initial: Annotated[Count, Interval(ge=1, le=10_000)] = 2
    """real trials to start an adaptive generation with"""
    adaptive_batch: Annotated[Count, Interval(ge=1, le=10_000)] = 1
    """real trials added while tau is below target"""
    on_duplicate: Literal["reuse", "remeasure"] = "reuse"
    """a genome measured before: reuse its mean measurement, or measure it again (noise)"""

    def __post_init__(self) -> None:
        check_bounds(self)
        if self.on_duplicate not in ("reuse", "remeasure"):
            raise ValueError("on_duplicate must be 'reuse' or 'remeasure'")


@dataclass
class GenerationPlan:
    real: list[int] = field(default_factory=list)
    reused: dict[int, tuple[float, int]] = field(default_factory=dict)  # index -> (mean, measurements)
    twins: dict[int, int] = field(default_factory=dict)  # index -> index of the first copy in this generation
    predicted: dict[int, tuple[float, float]] = field(default_factory=dict)  # index -> (f̂, ê), every scored index
    fully_real: bool = True

    @property
    def predicted_only(self) -> list[int]:
        settled = set(self.real) | set(self.reused) | set(self.twins)
        return [i for i in self.predicted if i not in settled]


def build_model(distance: Distance, space: GenomeSpace, measurements: dict[str, list[float]]) -> LWRSurrogate | None:
    genomes = [space.from_key(key) for key, values in measurements.items() for _ in values]
    fitness = [v for values in measurements.values() for v in values]
    if len(genomes) < 2:
        return None
    return LWRSurrogate.from_samples(distance, genomes, fitness)


def plan_generation(
    generation: int,
    genomes: Sequence[str],
    measurements: dict[str, list[float]],
    settings: SamplingSettings,
    distance: Distance,
    space: GenomeSpace,
    direction: Direction,
) -> GenerationPlan:
    """``genomes``: the batch's genome keys (``space.key``); ``measurements``: key -> every real fitness measured for it so far."""
    plan = GenerationPlan()
    first_copy: dict[str, int] = {}
    candidates: list[int] = []
    for index, genome in enumerate(genomes):
        if settings.on_duplicate == "reuse" and genome in measurements:
            values = measurements[genome]
            plan.reused[index] = (float(np.mean(values)), len(values))
        elif settings.on_duplicate == "reuse" and genome in first_copy:
            plan.twins[index] = first_copy[genome]
        else:
            first_copy.setdefault(genome, index)
            candidates.append(index)

    samples = sum(len(v) for v in measurements.values())
    model = build_model(distance, space, measurements)
    if model is not None and candidates:
        prediction = model.predict([space.from_key(genomes[i]) for i in candidates])
        for i, mean, error in zip(candidates, prediction.mean, prediction.error):
            plan.predicted[i] = (float(mean), float(error))

    plan.fully_real = (
        model is None
        or generation % settings.full_real_every == 0  # seed: "every few generations the entire population"
        or samples < settings.warmup_samples
    )
    if plan.fully_real:
        plan.real = candidates
        return plan
    k = settings.adaptive_initial if settings.adaptive else settings.real_per_generation
    plan.real = acquisition_order(plan.predicted, candidates, direction)[:k]
    # A twin waits for its first copy's measurement only if that copy is
    # measured; otherwise it shares the first copy's prediction.
    measured = set(plan.real)
    for index, first in list(plan.twins.items()):
        if first not in measured:
            del plan.twins[index]
            plan.predicted[index] = plan.predicted[first]
    return plan


def acquisition_order(predicted: dict[int, tuple[float, float]], indices: Sequence[int], direction: Direction) -> list[int]:
    """Most promising first: largest f̂ + ê when maximising (seed section 3), smallest f̂ - ê when minimising.

    An infinite ê (no nearby residual) sorts first either way.
    """
    sign = direction.sign
    return sorted(indices, key=lambda i: (-(sign * predicted[i][0] + predicted[i][1]), i))


def next_adaptive_batch(
    measured_pairs: Sequence[tuple[float, float]],
    remaining: Sequence[int],
    settings: SamplingSettings,
) -> list[int]:
    """More real trials while the model ranks this generation poorly.

    ``measured_pairs``: (prediction, measurement) of this generation's
    individuals measured so far; ``remaining``: predicted-only individuals in
    acquisition order.  Returns the next batch, or [] when tau is good enough
    or nothing is left.
    """
    if not remaining:
        return []
    if len(measured_pairs) >= MIN_PAIRS_FOR_TAU:
        predicted, measured = zip(*measured_pairs)
        tau = kendall_tau(predicted, measured)
        if np.isfinite(tau) and tau >= settings.tau_target:
            return []
    return list(remaining[: settings.adaptive_batch])
