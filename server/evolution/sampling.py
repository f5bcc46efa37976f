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
trials.  Adaptive k (after lq-CMA-ES, peers.md): start with a few in that
order and keep adding real trials in model order until Kendall's tau between
the model's predictions and the measurements of this generation reaches the
target (at least three pairs are needed before tau is believed).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from server.evolution.surrogate import Distance, LWRSurrogate, kendall_tau

MIN_PAIRS_FOR_TAU = 3


@dataclass(frozen=True)
class SamplingSettings:
    enabled: bool = False
    real_per_generation: int = 3
    full_real_every: int = 5
    warmup_samples: int = 20
    adaptive: bool = False
    tau_target: float = 0.85
    adaptive_initial: int = 2
    adaptive_batch: int = 1
    on_duplicate: str = "reuse"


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


def build_model(distance: Distance, measurements: dict[str, list[float]]) -> LWRSurrogate | None:
    genomes = [g for g, values in measurements.items() for _ in values]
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
) -> GenerationPlan:
    """``measurements``: genome -> every real fitness measured for it so far in this run."""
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
    model = build_model(distance, measurements)
    if model is not None and candidates:
        prediction = model.predict([genomes[i] for i in candidates])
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
    plan.real = acquisition_order(plan.predicted, candidates)[:k]
    # A twin waits for its first copy's measurement only if that copy is
    # measured; otherwise it shares the first copy's prediction.
    measured = set(plan.real)
    for index, first in list(plan.twins.items()):
        if first not in measured:
            del plan.twins[index]
            plan.predicted[index] = plan.predicted[first]
    return plan


def acquisition_order(predicted: dict[int, tuple[float, float]], indices: Sequence[int]) -> list[int]:
    """Largest f̂ + ê first (seed section 3); an infinite ê (no nearby residual) sorts first."""
    return sorted(indices, key=lambda i: (-(predicted[i][0] + predicted[i][1]), i))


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
