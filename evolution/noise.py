"""Noise-aware evolution: what a genome is really worth, which one to report, and how to race finalists.

Pure code (numpy and the core only).  One trial of a robot is noisy: on the
simulated maze the start pose alone moves a genome's count from 0 to 800.
``docs/benchmarks.md`` and ``../shared/reference/noise-findings.md`` measured
what that does to the seed's GA: it finds good genomes and reports the wrong
one, its luckiest single trial.  This module holds the product's answer:

* :func:`estimate_genomes` pools each genome's real trials (count, mean,
  standard error) and gives it an *estimate* that borrows strength from the
  rest of the run: the plain mean, the mean shrunk toward the run's mean of
  all trials, ``(sum + w * mu) / (n + w)``, or the LWR model on all real
  trials.  Predictions never enter: only real trials are pooled.
* :func:`reported_order` ranks genomes by estimate; its first is the run's
  reported best.
* :func:`halving_schedule` plans a successive-halving finale over the top
  candidates within a fixed number of trials.

The standard error of a mean of n trials is sigma / sqrt(n), where sigma is
the run's trial-to-trial noise: the pooled within-genome standard deviation
when at least :data:`MIN_NOISE_DOF` repeat measurements exist, else the
standard deviation of all trials (which overstates it; a single trial of an
unrepeated genome is then honestly shown as very uncertain).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Annotated, Any, Literal, Sequence

import numpy as np
from annotated_types import Interval

from evolution.fields import Count, Number, check_bounds
from evolution.direction import Direction
from evolution.genomes import GenomeSpace
from evolution.surrogate import Distance, LWRSurrogate

MIN_NOISE_DOF = 3  # repeat measurements before the within-genome spread is believed

Estimator = Literal["mean", "shrunk", "lwr", "outcome"]


@dataclass(frozen=True)
class NoiseSettings:
    """How a run copes with noisy trials (run config key ``noise``, or a preset name).

    This dataclass is the only definition: the API validates run configs
    against it.  Every switch is measured in ``bench/noise.py``.
    """

    __pydantic_config__ = {"use_attribute_docstrings": True, "extra": "forbid"}

    estimate: Estimator = "shrunk"
    """a genome's estimate from the real trials: 'mean' of its own, 'shrunk' toward the run's mean, 'lwr' (the model on all real trials),
    or 'outcome' (for kinds whose trials either work or fail: its chance of a trial that works, shrunk toward the run's, times
    the LWR model of the trials that worked; issue 26)"""
    shrink_weight: Annotated[Number, Interval(ge=0.0, le=100.0)] = 2.0
    """w for 'shrunk': the run's mean counts as w trials"""
    outcome_prior_trials: Annotated[Number, Interval(ge=0.0, le=1000.0)] = 4.0
    """for 'outcome': the run's rate of trials that worked counts as this many of a genome's own trials"""
    report: Literal["single-trial", "estimate"] = "estimate"
    """the reported best: the luckiest single trial (the seed), or the best estimate"""
    select_on: Literal["trial", "pooled", "estimate"] = "trial"
    """what the optimizer is told: each candidate's own trial, its genome's pooled trials shrunk toward the run's mean (as 'shrunk'), or the run's estimate, at that moment"""
    remeasure_per_generation: Annotated[Count, Interval(ge=0, le=100)] = 0
    """re-measurements added to each batch, for the genomes with the best estimates"""
    remeasure_pick: Literal["best", "lucb"] = "best"
    """which genomes are re-measured: the best estimates ('best'), or the best estimate and then the other genomes whose
    estimate plus one standard error is highest ('lucb': the leader and its likeliest challengers, as LUCB samples them)"""
    race_fraction: Annotated[Number, Interval(ge=0.0, lt=1.0)] = 0.0
    """share of max_real_trials kept for a successive-halving finale over the best candidates (0 = none, below 1)"""
    race_candidates: Annotated[Count, Interval(ge=2, le=64)] = 8
    """genomes entering the finale, best estimates first"""
    race_poses: Literal["own", "common"] = "own"
    """the finale's start poses: each trial its own ('own'), or the same ones for every survivor of a round ('common': paired
    comparisons; they pair only where the start pose follows the trial seed: on the simulators' seeded placement, or on
    a pose card, whose finale is always paired)"""
    search_poses: Literal["own", "generation"] = "own"
    """the search's start poses: each trial its own ('own'), or one for all of a generation's search trials ('generation': the
    optimizer compares a generation's candidates on the same pose, and the next generation on another; a trial queued again
    after a failure shares the pose of its generation's other trials of that copy number)"""
    race_rank: Literal["estimate", "race-trials"] = "estimate"
    """how the finale ranks its survivors: by the run's estimate, or by the mean of their own finale trials alone"""
    reference_genome: Any = None
    """a known genome (e.g. the hand-designed controller) measured on each robot every calibrate_every of its trials, in the kind's JSON form"""
    calibrate_every: Annotated[Count, Interval(ge=0, le=10_000)] = 0
    """a robot's trials between its reference trials (0 = no calibration)"""
    calibration: Literal["ratio", "offset"] = "ratio"
    """how a robot's drift is taken out: divide by its speed relative to the fleet (ratio), or subtract its offset"""

    def __post_init__(self) -> None:
        if self.estimate not in ("mean", "shrunk", "lwr", "outcome"):
            raise ValueError("estimate must be 'mean', 'shrunk', 'lwr' or 'outcome'")
        if self.report not in ("single-trial", "estimate"):
            raise ValueError("report must be 'single-trial' or 'estimate'")
        if self.select_on not in ("trial", "pooled", "estimate"):
            raise ValueError("select_on must be 'trial', 'pooled' or 'estimate'")
        check_bounds(self)
        if (self.calibrate_every > 0) != (self.reference_genome is not None):
            raise ValueError("calibration needs both reference_genome and calibrate_every > 0")
        if self.calibration not in ("ratio", "offset"):
            raise ValueError("calibration must be 'ratio' or 'offset'")
        if self.race_poses not in ("own", "common"):
            raise ValueError("race_poses must be 'own' or 'common'")
        if self.search_poses not in ("own", "generation"):
            raise ValueError("search_poses must be 'own' or 'generation'")
        if self.race_rank not in ("estimate", "race-trials"):
            raise ValueError("race_rank must be 'estimate' or 'race-trials'")
        if self.remeasure_pick not in ("best", "lucb"):
            raise ValueError("remeasure_pick must be 'best' or 'lucb'")

    @property
    def calibrates(self) -> bool:
        return self.calibrate_every > 0

    def selection_settings(self) -> "NoiseSettings":
        """The settings whose estimate the optimizer is told (select_on 'pooled' or 'estimate')."""
        return replace(self, estimate="shrunk") if self.select_on == "pooled" else self

    @property
    def races(self) -> bool:
        return self.race_fraction > 0.0

    @property
    def is_off(self) -> bool:
        """The seed's behaviour exactly: no extra trial, told raw trials, reports the best single trial."""
        return self.report == "single-trial" and self.select_on == "trial" and not self.remeasure_per_generation and not self.races


#: Named settings an experimenter can pick with ``"noise": "<name>"``.
NOISE_PRESETS: dict[str, NoiseSettings] = {
    # the seed's GA, bit for bit: raw trials told, the luckiest single trial reported
    # (its estimate is the plain mean of a genome's own trials, which is also right for a noise-free kind)
    "off": NoiseSettings(estimate="mean", report="single-trial"),
    # no extra robot time: the same search, but the genome with the best estimate is reported
    "estimate": NoiseSettings(),
    # select on the estimate, and two re-measurements a generation of the genomes with the best estimates
    "smoothed": NoiseSettings(select_on="estimate", remeasure_per_generation=2),
    # the GA selects on the shrunk pooled trials, 2 re-measurements a generation, and a successive-halving
    # finale over the last 30 % of the budget, all ranked by the LWR estimate (the best of bench/noise.py at 200 trials)
    "smoothed-race": NoiseSettings(estimate="lwr", select_on="pooled", remeasure_per_generation=2, race_fraction=0.3),
    # the plain search for 70 % of the budget, then successive halving of the 8 best by estimate
    "race": NoiseSettings(race_fraction=0.3),
}


@dataclass(frozen=True)
class GenomeEstimate:
    """A genome's real trials pooled, and its estimate."""

    key: str
    trials: int
    mean: float  # of its own real trials
    stderr: float  # of that mean: sigma / sqrt(trials)
    estimate: float  # what the run believes it is worth
    first_seen: int  # order of its first real trial in the run (ties go to the earlier)
    noise_dof: int = 0  # sigma's degrees of freedom (trial_noise_and_dof): Student's t for an interval


def trial_noise(measurements: dict[str, Sequence[float]]) -> float:
    """The run's trial-to-trial standard deviation (see the module docstring)."""
    return trial_noise_and_dof(measurements)[0]


def trial_noise_and_dof(measurements: dict[str, Sequence[float]]) -> tuple[float, int]:
    """That standard deviation and its degrees of freedom (0 with a single trial, whose sigma is infinite)."""
    squares, dof = 0.0, 0
    for values in measurements.values():
        if len(values) > 1:
            v = np.asarray(values, dtype=float)
            squares += float(((v - v.mean()) ** 2).sum())
            dof += len(v) - 1
    if dof >= MIN_NOISE_DOF:
        return math.sqrt(squares / dof), dof
    every = np.asarray([x for values in measurements.values() for x in values], dtype=float)
    return (float(every.std(ddof=1)), every.size - 1) if every.size > 1 else (math.inf, 0)


def estimate_genomes(
    measurements: dict[str, Sequence[float]],
    settings: NoiseSettings,
    space: GenomeSpace | None = None,
    distance: Distance | None = None,
    failed_at_most: float | None = None,
) -> dict[str, GenomeEstimate]:
    """Every measured genome's estimate.  ``measurements``: key -> its real fitness values, keys in first-trial order.

    ``space`` and ``distance`` are needed for the 'lwr' and 'outcome' estimates only, ``failed_at_most``
    (a trial at or below it failed: the kind's) for 'outcome' only.
    """
    measured = {k: [float(x) for x in v] for k, v in measurements.items() if len(v)}
    if not measured:
        return {}
    for key, values in measured.items():
        if not all(math.isfinite(x) for x in values):
            raise ValueError(f"genome {key}: a real trial is not a finite number")
    sigma, dof = trial_noise_and_dof(measured)
    every = [x for values in measured.values() for x in values]
    run_mean = sum(every) / len(every)
    values_of = {}
    if settings.estimate == "lwr" and len(every) >= 2:
        if space is None or distance is None:
            raise ValueError("the 'lwr' estimate needs the genome space and the kind's distance")
        model = LWRSurrogate.from_samples(distance, [space.from_key(k) for k, v in measured.items() for _ in v], every)
        predicted = model.predict([space.from_key(k) for k in measured])
        values_of = dict(zip(measured, (float(x) for x in predicted.mean)))
    elif settings.estimate == "outcome":
        values_of = _outcome_values(measured, settings.outcome_prior_trials, space, distance, failed_at_most)
    estimates = {}
    for order, (key, values) in enumerate(measured.items()):
        n = len(values)
        mean = sum(values) / n
        if settings.estimate == "shrunk":
            w = settings.shrink_weight
            value = (sum(values) + w * run_mean) / (n + w)
        elif settings.estimate in ("lwr", "outcome"):
            value = values_of.get(key, mean)
        else:
            value = mean
        estimates[key] = GenomeEstimate(key, n, mean, sigma / math.sqrt(n), value, order, dof)
    return estimates


def _outcome_values(
    measured: dict[str, list[float]], prior_trials: float, space: GenomeSpace | None, distance: Distance | None, failed_at_most: float | None
) -> dict[str, float]:
    """Each genome's P(a trial works) x what a working trial gives, plus the rest x what a failed one gives (issue 26).

    A maze trial either follows the wall or wedges early near 0, and which
    depends on the start pose more than on the genome.  A plain or LWR mean
    lets one wedged trial sink a good genome; here its chance of working is
    shrunk toward the run's (``prior_trials`` of them), and what it gives when
    it works comes from the LWR model of the working trials alone, its
    neighbours' included.
    """
    if space is None or distance is None or failed_at_most is None:
        raise ValueError("the 'outcome' estimate needs the genome space, the kind's distance and its failed-trial threshold")
    worked = {key: [x for x in values if x > failed_at_most] for key, values in measured.items()}
    failed = [x for values in measured.values() for x in values if x <= failed_at_most]
    trials = sum(len(values) for values in measured.values())
    rate = sum(len(values) for values in worked.values()) / trials
    failed_mean = sum(failed) / len(failed) if failed else 0.0
    samples = [(key, x) for key, values in worked.items() for x in values]
    if len(samples) >= 2:
        model = LWRSurrogate.from_samples(distance, [space.from_key(key) for key, _x in samples], [x for _key, x in samples])
        working_value = dict(zip(measured, (float(x) for x in model.predict([space.from_key(k) for k in measured]).mean)))
    else:  # too few working trials to model: each genome's own, else the run's
        run_working = sum(x for _key, x in samples) / len(samples) if samples else failed_mean
        working_value = {key: (sum(v) / len(v) if v else run_working) for key, v in worked.items()}
    values = {}
    for key, own in measured.items():
        p = (len(worked[key]) + prior_trials * rate) / (len(own) + prior_trials)
        values[key] = p * working_value[key] + (1.0 - p) * failed_mean
    return values


def reported_order(estimates: dict[str, GenomeEstimate], direction: Direction) -> list[GenomeEstimate]:
    """Best first: by estimate; a tie goes to more trials, then to the genome measured first."""
    return sorted(estimates.values(), key=lambda e: (-direction.sign * e.estimate, -e.trials, e.first_seen))


def remeasure_order(estimates: dict[str, GenomeEstimate], direction: Direction, count: int, pick: str = "best") -> list[GenomeEstimate]:
    """The ``count`` genomes to measure again, by the rule ``NoiseSettings.remeasure_pick`` names.

    'lucb' (Kalyanakrishnan et al. 2012, LUCB): the leader by estimate, then
    the challengers with the most optimistic bound, estimate + one standard
    error of their own trials.  A genome with one lucky trial has a wide
    bound and is measured again, where 'best' keeps confirming genomes that
    are already well measured.
    """
    ranked = reported_order(estimates, direction)
    if pick == "best" or count < 2 or len(ranked) < 2:
        return ranked[:count]
    leader, others = ranked[0], ranked[1:]
    bound = [direction.sign * e.estimate + (e.stderr if math.isfinite(e.stderr) else 0.0) for e in others]
    challengers = sorted(range(len(others)), key=lambda k: (-bound[k], k))
    return [leader, *(others[k] for k in challengers[: count - 1])]


@dataclass(frozen=True)
class HalvingRound:
    survivors: int  # genomes measured in this round
    trials_each: int


def halving_schedule(candidates: int, budget: int) -> list[HalvingRound]:
    """Successive halving of ``candidates`` genomes within ``budget`` trials (Karnin et al. 2013).

    ceil(log2 K) rounds; each round gets an equal share of what is left
    (the last round all of it), split evenly over its survivors, and half of
    them (rounded up) go on.  At least one trial each: with fewer trials
    than candidates the field is cut first.  The rounds never plan more than
    ``budget`` trials; what does not divide evenly moves on to later rounds.
    """
    if candidates < 1 or budget < 1:
        return []
    k = min(candidates, budget)
    if k == 1:
        return [HalvingRound(1, budget)]
    sizes = [k]
    while sizes[-1] > 2:
        sizes.append(math.ceil(sizes[-1] / 2))
    schedule, remaining = [], budget
    for r, size in enumerate(sizes):
        if schedule and size >= schedule[-1].survivors:
            size = schedule[-1].survivors - 1  # a cut field still halves towards one
        if size < 2:
            break
        available = remaining if r == len(sizes) - 1 else remaining // (len(sizes) - r)
        each = max(1, available // size)
        size = min(size, remaining // each)
        if size < 2:
            break
        schedule.append(HalvingRound(size, each))
        remaining -= size * each
    return schedule


# ---- drift calibration -------------------------------------------------------------------


@dataclass(frozen=True)
class RobotTrial:
    """One real trial, as calibration sees it."""

    robot: int
    sequence: int  # how many real trials this robot had finished in the run before this one
    fitness: float
    reference: bool  # a trial of the run's reference genome


def calibrate(trials: Sequence[RobotTrial], model: Literal["ratio", "offset"], bandwidth: float) -> list[float]:
    """Each trial's fitness with its robot's drift at that moment taken out.

    A robot's level at sequence t is the kernel-weighted mean of its
    reference trials (Gaussian weights in t, ``bandwidth`` = the calibration
    interval, so two or three neighbouring reference trials count: slow drift
    is followed, one trial's luck is averaged).  A reference trial far from
    its robot's median (below half or above double it) is left out first:
    the hand-designed controller gets stuck from some start poses and counts
    14 instead of 800, which says nothing about the robot.  The fleet's level
    is the median of every kept reference trial.  ``ratio``: fitness * fleet
    level / robot level (a slower robot counts proportionally less);
    ``offset``: fitness - (robot level - fleet level).  A robot without
    reference trials yet is left as it is, as is everything when the fleet's
    level is not positive under ``ratio``.
    """
    references: dict[int, list[tuple[int, float]]] = {}
    for t in trials:
        if t.reference:
            references.setdefault(t.robot, []).append((t.sequence, t.fitness))
    for robot, refs in references.items():
        middle = float(np.median([f for _, f in refs]))
        if middle > 0:
            references[robot] = [(s, f) for s, f in refs if middle / 2 <= f <= middle * 2] or refs
    if not references:
        return [t.fitness for t in trials]
    fleet = float(np.median([f for refs in references.values() for _, f in refs]))
    if model == "ratio" and fleet <= 0:
        return [t.fitness for t in trials]
    calibrated = []
    for t in trials:
        refs = references.get(t.robot)
        if not refs:
            calibrated.append(t.fitness)
            continue
        weights = np.array([math.exp(-0.5 * ((t.sequence - s) / bandwidth) ** 2) for s, _ in refs])
        values = np.array([f for _, f in refs])
        level = float(weights @ values / weights.sum()) if weights.sum() > 1e-12 else float(values[np.argmin([abs(t.sequence - s) for s, _ in refs])])
        if model == "ratio":
            calibrated.append(t.fitness * fleet / level if level > 0 else t.fitness)
        else:
            calibrated.append(t.fitness - (level - fleet))
    return calibrated
