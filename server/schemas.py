"""Pydantic models at the API edge: request bodies and responses."""

from __future__ import annotations

import datetime as dt
import math
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator

from evohil.kinds import KINDS


def _known_kind(value: str) -> str:
    if value not in KINDS:
        raise ValueError(f"unknown robot kind {value!r}; known kinds: {', '.join(sorted(KINDS))}")
    return value


KnownKind = Annotated[str, AfterValidator(_known_kind)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


# ---- run configuration -----------------------------------------------------------------


class GASettings(_Strict):
    """Bit-string GA settings; the defaults are the seed's (section 6)."""

    population_size: int = Field(10, ge=2, le=10_000)
    generations: int = Field(20, ge=1, le=100_000)
    crossover_probability: float = Field(0.7, ge=0.0, le=1.0)
    mutation_probability: float = Field(0.01, ge=0.0, le=1.0, description="per bit")
    scaling_multiplier: float = Field(2.0, gt=1.0, le=10.0, description="expected copies of the best individual")
    elitism: int = Field(0, ge=0, description="best individuals copied unchanged; off in the seed")


class SurrogateSettings(_Strict):
    """The LWR sampling strategy of seed section 3.  Off by default: the seed's plain GA stays reproducible."""

    enabled: bool = False
    real_per_generation: int = Field(3, ge=1, description="k: individuals with the largest f̂ + ê that get real trials")
    full_real_every: int = Field(5, ge=1, description="M: every M-th generation is measured in full")
    warmup_samples: int = Field(20, ge=1, description="N: real trials only until the model has this many samples")
    adaptive: bool = Field(False, description="grow k until Kendall tau between model and truth reaches tau_target")
    tau_target: float = Field(0.85, ge=-1.0, le=1.0)
    adaptive_initial: int = Field(2, ge=1, description="real trials to start an adaptive generation with")
    adaptive_batch: int = Field(1, ge=1, description="real trials added while tau is below target")
    on_duplicate: Literal["reuse", "remeasure"] = Field(
        "reuse", description="a genome measured before: reuse its mean measurement, or measure it again (noise)"
    )


class RunConfig(_Strict):
    name: str = Field("", max_length=200)
    robot_kind: KnownKind = Field("rcx-wallfollower", description=f"one of: {', '.join(sorted(KINDS))}")
    optimizer: Literal["bitstring-ga"] = "bitstring-ga"
    ga: GASettings = Field(default_factory=GASettings)
    trial_seconds: float | None = Field(None, gt=0, le=24 * 3600, description="default: the kind's trial length")
    seed: int = Field(0, ge=0, le=2**31 - 1)
    target_fitness: float | None = Field(None, allow_inf_nan=False, description="stop once a real trial reaches this")
    max_trial_attempts: int | None = Field(None, ge=1, le=100, description="default: the server setting")
    on_trial_failed: Literal["requeue", "give_up"] = Field(
        "requeue", description="after a trial used up its attempts: queue a fresh copy, or give the individual up"
    )
    max_requeues: int = Field(2, ge=0, le=100, description="fresh copies per individual before giving up")
    surrogate: SurrogateSettings = Field(default_factory=SurrogateSettings)


# ---- runs ---------------------------------------------------------------------------


class TrialCounts(BaseModel):
    queued: int = 0
    leased: int = 0
    done: int = 0
    failed: int = 0
    cancelled: int = 0


class BestIndividual(BaseModel):
    individual_id: int
    generation: int
    genome: str
    fitness: float


class SurrogateStatus(BaseModel):
    enabled: bool
    adaptive: bool
    predicted_individuals: int = Field(description="individuals whose fitness came from the model")
    reused_individuals: int = Field(description="individuals that reused an earlier measurement of their genome")
    rank_tau: float | None = Field(None, description="Kendall tau of predicted against later-measured fitness (recent pairs)")
    rank_pairs: int = Field(0, description="pairs behind rank_tau")


class RunView(BaseModel):
    id: int
    name: str
    robot_kind: str
    optimizer: str
    state: str
    generation: int
    generations: int
    seed: int
    trial_seconds: float
    target_fitness: float | None
    end_reason: str | None
    best: BestIndividual | None = Field(None, description="best REAL fitness; predicted fitness never counts")
    trials: TrialCounts
    real_trials: int = Field(description="trials that produced a measured result: the robot time used")
    individuals_bred: int
    surrogate: SurrogateStatus
    created_at: dt.datetime
    finished_at: dt.datetime | None
    config: dict[str, Any]


class GenerationStats(BaseModel):
    generation: int
    individuals: int
    evaluated: int = Field(description="individuals with a real fitness")
    predicted: int = Field(0, description="individuals with a predicted fitness")
    max: float | None
    mean: float | None
    min: float | None
    real_trials: int = Field(description="trials that produced a measured result")
    attempts: int = Field(description="leases granted, including expired and failed ones")


class IndividualView(BaseModel):
    id: int
    generation: int
    index: int
    genome: str
    decoded: list[dict[str, Any]]
    operator: str
    parent_ids: list[int]
    status: str
    fitness: float | None
    fitness_source: str | None
    predicted_fitness: float | None = Field(None, description="the surrogate's f̂ when it was consulted")
    predicted_error: float | None = Field(None, description="the surrogate's ê where the fitness is predicted")
    real_trials: int = Field(description="real measurements behind the fitness (reused ones included)")


# ---- robots ---------------------------------------------------------------------------


class RobotCreate(_Strict):
    name: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9._-]+$")
    kind: KnownKind


class RobotCreated(BaseModel):
    id: int
    name: str
    kind: str
    token: str = Field(description="shown once; the server keeps only its hash")


class TrialInFlight(BaseModel):
    """A trial a robot holds right now, with what its last heartbeat said."""

    lease_id: int
    trial_id: int
    individual_id: int
    generation: int
    robot_id: int
    robot: str
    attempt: int
    trial_seconds: float
    granted_at: dt.datetime
    last_heartbeat_at: dt.datetime | None
    lease_deadline: dt.datetime
    elapsed_s: float | None = Field(None, description="trial seconds done, as the robot last reported")
    progress: dict[str, Any] | None = Field(None, description="the robot's last heartbeated progress, as sent")


class RobotView(BaseModel):
    id: int
    name: str
    kind: str
    created_at: dt.datetime
    last_seen_at: dt.datetime | None


# ---- leases ---------------------------------------------------------------------------


class LeaseGranted(BaseModel):
    lease_id: int
    trial_id: int
    run_id: int
    attempt: int
    robot_kind: str
    genome: str
    decoded: list[dict[str, Any]]
    trial_seconds: float
    trial_seed: int
    lease_deadline: dt.datetime
    lease_seconds: float
    heartbeat_seconds: float = Field(description="heartbeat at least this often to keep the lease")


class Heartbeat(_Strict):
    progress: dict[str, Any] | None = Field(None, description="free-form, e.g. elapsed seconds and count so far")


class HeartbeatAck(BaseModel):
    lease_id: int
    lease_deadline: dt.datetime
    abort: bool = Field(description="true when the run was cancelled: stop the trial and post a failure")


class TrialResult(_Strict):
    fitness: float = Field(allow_inf_nan=False)
    raw: dict[str, Any] = Field(default_factory=dict, description="raw measurements, kept with the trial")

    @field_validator("raw")
    @classmethod
    def _finite_raw(cls, value: dict[str, Any]) -> dict[str, Any]:
        # NaN is not JSON; refusing it here keeps the stored raw result portable.
        def walk(v: Any) -> None:
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError("raw measurements must not contain NaN or infinity")
            if isinstance(v, dict):
                for item in v.values():
                    walk(item)
            elif isinstance(v, list):
                for item in v:
                    walk(item)

        walk(value)
        return value


class ResultAck(BaseModel):
    lease_id: int
    trial_id: int
    state: str
    fitness: float
    late: bool = Field(description="the lease had expired, but nobody had taken the trial over, so the result counts")
    recorded_at: dt.datetime


class TrialFailure(_Strict):
    reason: str = Field(min_length=1, max_length=2000)


class FailureAck(BaseModel):
    lease_id: int
    trial_id: int
    trial_state: str
    recorded_at: dt.datetime
