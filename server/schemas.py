"""Pydantic models at the API edge: request bodies and responses."""

from __future__ import annotations

import datetime as dt
import json
import math
from typing import Annotated, Any, Literal, Union

from pydantic import AfterValidator, BaseModel, ConfigDict, Discriminator, Field, Strict, Tag, TypeAdapter, ValidationInfo, WithJsonSchema, create_model, field_validator, model_validator

from robot_kinds import KINDS, get_kind
from robot_kinds.base import START_POSE_NONE, START_POSE_OPERATOR, START_POSE_POLICIES
from evolution.fields import Count, Number
from evolution.noise import NOISE_PRESETS, NoiseSettings
from evolution.registry import OPTIMIZERS
from evolution.sampling import SamplingSettings


def _known_kind(value: str) -> str:
    if value not in KINDS:
        raise ValueError(f"unknown robot kind {value!r}; known kinds: {', '.join(sorted(KINDS))}")
    return value


# An enum in OpenAPI; checked here so that the refusal lists the known kinds.
KnownKind = Annotated[str, AfterValidator(_known_kind), WithJsonSchema({"type": "string", "enum": sorted(KINDS), "description": "a robot kind"})]


def _storable(value: str) -> str:
    if "\x00" in value:
        raise ValueError("must not contain NUL (U+0000): PostgreSQL's text columns cannot hold it")
    return value


# Text that goes into a text column: bench/api_fuzz.py found a NUL in a
# failure's reason answered 500 on PostgreSQL.
Text = Annotated[str, AfterValidator(_storable), Field(json_schema_extra={"pattern": "^[^\\u0000]*$"})]


NoisePreset = Literal[tuple(NOISE_PRESETS)]  # type: ignore[valid-type]


class _Strict(BaseModel):
    # No unknown fields; the numeric fields are Count and Number, which coerce nothing.
    model_config = ConfigDict(extra="forbid")


# ---- errors -----------------------------------------------------------------------------


class FieldError(BaseModel):
    """One field that failed validation."""

    loc: list[str | int] = Field(description='where: "body", "path" or "query", then the field\'s path, e.g. ["body", "genome", 3]')
    msg: str
    type: str = Field(description="pydantic's error type (e.g. missing, greater_than_equal), or genome for a genome the kind refuses")


class ErrorResponse(BaseModel):
    """Every 4xx answer has this shape: a machine code, a sentence for people, and, on a 422, the fields at fault."""

    code: Literal["unauthenticated", "forbidden", "not_found", "method_not_allowed", "conflict", "body_too_large", "invalid_input"] = Field(
        description="one per status: 401, 403, 404, 405, 409, 413, 422"
    )
    detail: str = Field(description="what is wrong, in a sentence a person can act on")
    errors: list[FieldError] = Field(default_factory=list, description="422 only: every field at fault (empty when no single field is)")


class Health(BaseModel):
    status: Literal["ok", "store unreachable"]
    version: str
    store: Literal["sqlite", "postgresql"]
    store_reachable: bool


RobotName = Annotated[str, Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9._-]+$")]
RobotClassName = Literal["hardware", "emulated", "simulated"]


class RobotRestriction(_Strict):
    """Which robots may measure a run; a lease from any other never gets its trials."""

    robot_class: RobotClassName | None = Field(None, description="only robots of this class (null: either)")
    names: list[RobotName] | None = Field(None, min_length=1, max_length=1000, description="only these robots, by name (null: any of the run's kind)")


class PoseCard(_Strict):
    """Marked start poses on the arena floor (issue 26): the kind's one card, the same in every run, so a lab marks its floor once."""

    marks: int = Field(ge=2, le=64, description="how many of the card's marks, from mark 1 (a card of 8 is the first 8 of a card of 20); each trial starts on the one its trial seed picks")


class StartPose(_Strict):
    """What happens to the robot between two of the run's trials (README, "Start pose between trials")."""

    policy: Literal[START_POSE_POLICIES] = Field(  # type: ignore[valid-type]
        START_POSE_NONE,
        description="none: the trial starts where the last one left the robot (as a real robot does); "
        "random-walk: the robot first drives a random manoeuvre of walk_seconds, not counted in the fitness; "
        "operator: the daemon waits until someone confirms the robot is placed (the page, or evohil robot placed NAME)",
    )
    walk_seconds: Number = Field(5.0, ge=0.5, le=120, allow_inf_nan=False, description="random-walk only: how long the manoeuvre drives")
    pose_card: PoseCard | None = Field(
        None,
        description="operator only: the robot starts every trial on one of these marked poses (GET /api/v1/runs/{id}/pose-card lists them), "
        "and the racing finale puts every survivor of a round on the same marks, so that their comparison is paired",
    )

    @model_validator(mode="after")
    def _pose_card_needs_an_operator(self) -> "StartPose":
        if self.pose_card is not None and self.policy != START_POSE_OPERATOR:
            raise ValueError(f"start_pose.pose_card needs policy {START_POSE_OPERATOR}: someone puts the robot on the mark, got policy {self.policy}")
        return self


class PoseMarkView(BaseModel):
    number: int = Field(description="from 1, as printed on the card")
    x_cm: float
    y_cm: float
    heading_deg: float = Field(description="counter-clockwise from the arena's +x axis")


class PoseCardView(BaseModel):
    """A run's pose card: where to put the marks, and the arena to draw them in."""

    run_id: int
    marks: list[PoseMarkView]
    arena: dict[str, Any] | None = Field(description="the kind's arena (outer wall, islands, cans in cm), to draw the card in; null if the kind names none")


# ---- run configuration -----------------------------------------------------------------
#
# A run config is one model per optimizer, keyed on "optimizer" (a pydantic
# discriminated union, built from the optimizer registry).  Each optimizer's
# settings are its own frozen dataclass in evolution/, validated here
# as they are: defined once.

DEFAULT_OPTIMIZER = "bitstring-ga"


class RunConfigBase(_Strict):
    name: Text = Field("", max_length=200)
    robot_kind: KnownKind = Field("rcx-wallfollower", description=f"one of: {', '.join(sorted(KINDS))}")
    kind_options: dict[str, Any] = Field(default_factory=dict, validate_default=True, description="the robot kind's experiment options (e.g. function-nd's function and dimension)")
    trial_seconds: Number | None = Field(None, ge=0.1, le=24 * 3600, description="default: the kind's trial length; each kind has its own range (GET /api/v1/kinds)")
    seed: Count = Field(0, ge=0, le=2**31 - 1)
    target_fitness: Number | None = Field(
        None, allow_inf_nan=False, description="stop once a real trial reaches this (at or above when maximising, at or below when minimising); "
        "with noise off, a trial whose backend declared noise (raw noise_sd > 0) does not count, with noise handling the best estimate must reach it"
    )
    max_trial_attempts: Count | None = Field(None, ge=1, le=100, description="default: the server setting")
    on_trial_failed: Literal["requeue", "give_up"] = Field(
        "requeue", description="after a trial used up its attempts: queue a fresh copy, or give the individual up"
    )
    max_requeues: Count = Field(2, ge=0, le=100, description="fresh copies per individual before giving up")
    surrogate: SamplingSettings = Field(default_factory=SamplingSettings)
    max_real_trials: Count | None = Field(
        None, ge=1, le=10_000_000, description="the real-trial budget: the run ends once this many trials are measured (robot time is the currency)"
    )
    robots: RobotRestriction | None = Field(None, description="which robots may measure the run: a class, an allow-list of names, or both (default: any robot of the kind)")
    start_pose: StartPose | None = Field(
        None, description="what happens to the robot between trials; default: the robot kind's choice (GET /api/v1/kinds: default_start_pose)"
    )
    noise: NoisePreset | NoiseSettings | None = Field(
        None,
        description=f"noise handling: a preset ({', '.join(NOISE_PRESETS)}) or the settings; default: the robot kind's choice",
    )

    @field_validator("kind_options")
    @classmethod
    def _kind_options(cls, value: dict[str, Any], info: ValidationInfo) -> dict[str, Any]:
        # First: a kind's refusal quotes an unknown option's name, and one that
        # is not Unicode would make pydantic itself fail (a 500).
        bounded_json(value, "kind_options", RAW_MAX_DEPTH, RAW_MAX_BYTES)
        kind = info.data.get("robot_kind")
        return get_kind(kind).parse_options(value) if kind in KINDS else value

    @field_validator("noise", mode="after")
    @classmethod
    def _noise_preset(cls, value: Any) -> NoiseSettings | None:
        return NOISE_PRESETS[value] if isinstance(value, str) else value

    @model_validator(mode="after")
    def _trial_length_fits_the_kind(self) -> "RunConfigBase":
        if self.trial_seconds is not None and self.robot_kind in KINDS:
            low, high = get_kind(self.robot_kind).trial_seconds_range(self.kind_options)
            if not low <= self.trial_seconds <= high:
                raise ValueError(f"trial_seconds must be in [{low:g}, {high:g}] for robot kind {self.robot_kind} with these kind_options, got {self.trial_seconds:g}")
        return self

    @model_validator(mode="after")
    def _start_pose_the_kind_can_do(self) -> "RunConfigBase":
        if self.robot_kind not in KINDS:
            return self
        if self.start_pose is None:
            self.start_pose = StartPose(policy=get_kind(self.robot_kind).default_start_pose)
        if self.start_pose.policy not in (policies := get_kind(self.robot_kind).start_pose_policies):
            raise ValueError(
                f"start_pose.policy {self.start_pose.policy} is not carried out by the backends of robot kind {self.robot_kind}; it has: {', '.join(policies)}"
            )
        card = self.start_pose.pose_card
        if card is not None and get_kind(self.robot_kind).pose_card(self.kind_options, card.marks) is None:
            raise ValueError(f"start_pose.pose_card: robot kind {self.robot_kind} names no arena to draw the marks in")
        return self

    @model_validator(mode="after")
    def _race_needs_budget(self) -> "RunConfigBase":
        if isinstance(self.noise, NoiseSettings) and self.noise.races and self.max_real_trials is None:
            raise ValueError("noise.race_fraction needs max_real_trials: the finale is a share of the real-trial budget")
        return self


def _run_config_model(optimizer: type) -> type[RunConfigBase]:
    words = "".join(part.capitalize() for part in optimizer.name.replace("-", " ").split())
    return create_model(
        f"{words}RunConfig",
        __base__=RunConfigBase,
        __doc__=f"A run with optimizer {optimizer.name}; its settings under {optimizer.settings_field!r}.",
        # Optional only for the default, so that exactly one of the union's
        # schemas matches a body without it (the oneOf a client reads).
        optimizer=(Literal[optimizer.name], optimizer.name if optimizer.name == DEFAULT_OPTIMIZER else ...),
        **{optimizer.settings_field: (optimizer.settings_type, Field(default_factory=optimizer.settings_type))},
    )


RUN_CONFIG_MODELS: dict[str, type[RunConfigBase]] = {name: _run_config_model(cls) for name, cls in OPTIMIZERS.items()}


def _optimizer_tag(value: Any) -> str | None:
    # "optimizer" may be left out: the default is the seed's GA.
    if isinstance(value, dict):
        return value.get("optimizer", DEFAULT_OPTIMIZER)
    return getattr(value, "optimizer", None)


RunConfig = Annotated[
    Union[tuple(Annotated[model, Tag(name)] for name, model in RUN_CONFIG_MODELS.items())],  # type: ignore[misc]
    Discriminator(_optimizer_tag, custom_error_type="unknown_optimizer", custom_error_message=f"optimizer must be one of: {', '.join(sorted(OPTIMIZERS))}"),
]
_run_config_adapter: TypeAdapter = TypeAdapter(RunConfig)


def parse_run_config(body: dict[str, Any]) -> RunConfigBase:
    """Validate a run config outside a request (CLI, benchmarks, tests)."""
    return _run_config_adapter.validate_python(body)


# ---- runs ---------------------------------------------------------------------------


# Why an individual, and so its trials, exists (server.store.states.IndividualPurpose's values).
PurposeName = Literal["search", "remeasure", "race", "reference", "verify"]


class TrialCounts(BaseModel):
    queued: int = 0
    leased: int = 0
    done: int = 0
    failed: int = 0
    cancelled: int = 0


class BatchStoring(BaseModel):
    """A batch of more candidates than one write transaction stores, while the conductor stores it a chunk at a time."""

    stored: int = Field(description="candidates stored so far; their trials are queued, and robots lease them meanwhile")
    of: int = Field(description="candidates in the batch")


class Measurement(BaseModel):
    """One real trial behind an individual's fitness: who measured it, with what (the rest is in GET .../trials)."""

    lease_id: int
    trial_id: int
    fitness: float
    robot: str
    robot_class: RobotClassName
    backend: str | None = Field(description="as the daemon declared it; null for daemons from before issue 14 and for the server's own simulated robot")
    firmware: str | None
    ended_at: dt.datetime | None


class BestIndividual(BaseModel):
    individual_id: int = Field(description="the first individual that measured this genome")
    generation: int
    genome: Any = Field(description="the kind's canonical JSON form: a bit string, a list of floats, ...")
    fitness: float = Field(description="its best single real trial")
    trials: int = Field(description="real trials of this genome, pooled over every individual that carried it")
    mean: float = Field(description="the mean of those trials")
    stderr: float | None = Field(None, description="standard error of that mean (the run's trial noise / sqrt(trials)); null before the run has a noise figure, over a single trial, and when every trial's backend declared it noise-free")
    estimate: float = Field(description="what the run estimates the genome is worth (see the run's noise.estimate)")
    interval_95: tuple[float, float] | None = Field(
        None,
        description="a 95 % interval for the genome's true mean: its mean ± Student's t (97.5 %, the run's trial noise's degrees of freedom) standard "
        "errors; null where stderr is, and for a noise of 0. It assumes every genome's trials vary alike, and is not corrected for the best being "
        "picked among many",
    )
    measured_by: list[Measurement] | None = Field(
        None, description="the reported best only: every real trial of the genome in the run, pooled over all its individuals as the estimate is"
    )


class EstimateFigures(BaseModel):
    trials: int
    mean: float
    stderr: float | None = Field(None, description="as BestIndividual.stderr: null over a single trial")
    estimate: float
    interval_95: tuple[float, float] | None = Field(None, description="as BestIndividual.interval_95")


class RemeasuredGenome(BaseModel):
    """What the operator's re-measurements of one genome measured (POST .../remeasure), and its estimate before and after them."""

    individual_id: int = Field(description="the first of the optimizer's individuals that carried the genome (else the first re-measurement)")
    genome: Any
    values: list[float] = Field(description="the re-measurements' results, in trial order")
    before: EstimateFigures | None = Field(description="the genome's estimate from the run's other trials; null if only re-measurements measured it")
    after: EstimateFigures = Field(description="its estimate now, re-measurements pooled in")


class RaceStatus(BaseModel):
    phase: Literal["racing", "decided"]
    round: int = Field(description="the successive-halving round now measured (0-based), or the last one when decided")
    rounds: int
    survivors: list[Any] = Field(description="genomes still in the race, best estimate first")
    trials: int = Field(description="real trials the finale has measured")
    budget: int = Field(description="real trials set aside for the finale")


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
    kind_options: dict[str, Any]
    optimizer: str
    direction: Literal["maximize", "minimize"] = Field(description="whether larger or smaller fitness is better; best, curves and target follow it")
    fitness_unit: str = Field("", description="what the fitness is measured in, as the kind declares it ('counts', 'm', 'mm'); empty for a pure number")
    state: str
    generation: int = Field(description="the generation being bred or measured, as an index from 0 (the initial population)")
    generations: int | None = Field(description="the optimizer's generation limit, where it has one")
    generation_label: str = Field(
        description="the same for people, counted from 1 as everywhere people read it (CLI, page): 'generation 5 of 20'"
    )
    seed: int
    trial_seconds: float
    target_fitness: float | None
    end_reason: str | None
    best: BestIndividual | None = Field(
        None, description="the reported best, chosen as best_basis says; only real trials count, predicted fitness never does"
    )
    best_basis: Literal["single-trial", "estimate", "race"] | None = Field(
        None,
        description="how best was chosen: the luckiest single trial (noise off), the best estimate, or the racing finale's survivor "
        "(once the operator's re-measurements have measured something, a raced run reports by the estimate, which pools them)",
    )
    best_single_trial: BestIndividual | None = Field(None, description="the genome with the best single real trial")
    best_estimate: BestIndividual | None = Field(None, description="the genome with the best estimate")
    max_real_trials: Count | None = Field(None, description="the real-trial budget, if the run has one")
    remeasurements: TrialCounts = Field(
        default_factory=TrialCounts,
        description="the re-measurements the operator asked for (POST /api/v1/runs/{run_id}/remeasure), by trial state: on top of the budget, "
        "and leased even after the run ended; trials counts them too",
    )
    remeasured: list[RemeasuredGenome] = Field(
        default_factory=list, description="each genome the operator's re-measurements measured: the values, and its estimate before and after"
    )
    race: RaceStatus | None = Field(None, description="the racing finale, once it has begun")
    trials: TrialCounts
    real_trials: int = Field(description="trials that produced a measured result: the robot time used")
    budget_used: int = Field(0, description="of those, the ones max_real_trials counts: all but the operator's re-measurements")
    robot_seconds: float = Field(
        0.0, description="robot time measured, not nominal: the seconds from grant to end of every lease of the run that ended, failed ones too"
    )
    individuals_bred: int
    storing: BatchStoring | None = Field(None, description="while a big batch is being stored, how far it is (GET the run again until this is null)")
    surrogate: SurrogateStatus
    created_at: dt.datetime
    finished_at: dt.datetime | None
    archived_at: dt.datetime | None = Field(None, description="when it was taken off the default run list (GET /api/v1/runs?archived=include shows it)")
    config: dict[str, Any]


class GenerationStats(BaseModel):
    generation: int
    individuals: int
    evaluated: int = Field(description="individuals with a real fitness")
    predicted: int = Field(0, description="individuals with a predicted fitness")
    pending: int = Field(0, description="individuals still waiting for a trial; 0 once the generation is settled (given-up individuals settle it too)")
    max: float | None
    mean: float | None
    min: float | None
    best: float | None = Field(None, description="max or min, by the run's direction")
    real_trials: int = Field(description="trials that produced a measured result")
    attempts: int = Field(description="leases granted, including expired and failed ones")


class FsmTransitionView(BaseModel):
    priority: int = Field(description="1 is checked first (the seed's leftmost condition)")
    variable: str = Field(description="the condition variable compared, e.g. z6 (the biped's total posture deviation)")
    op: Literal["<", ">"]
    constant: float = Field(description="in the variable's unit")
    target: int = Field(description="the state it leads to, numbered from 1")
    variable_meaning: str = Field("", description="what the variable is, as the kind says (z6: the total posture deviation, sqrt(z1^2 + ... + z5^2)); empty when it says nothing")
    unit: str = Field("", description="the variable's and so the constant's unit, e.g. rad; empty for a pure number or a kind that names none")


class FsmStateView(BaseModel):
    number: int = Field(description="states are numbered from 1; the FSM starts in state 1")
    reachable: bool = Field(description="some chain of transitions leads here from state 1; an unreachable state can never be entered (dead code)")
    variables: dict[str, float] = Field(description="the state's variables by name, in the kind's order; their units are the FSM's variable_units")
    transitions: list[FsmTransitionView] = Field(description="in priority order; if none holds, the FSM stays in this state")


class FsmView(BaseModel):
    """An FSM genome laid out for drawing: states as nodes, prioritised transitions as labelled edges."""

    states: list[FsmStateView]
    transitions: int = Field(description="transition conditions in all")
    reachable_states: int = Field(description="states some chain of transitions leads to from state 1, state 1 included")
    variable_units: dict[str, str] = Field(
        default_factory=dict, description="each state variable's unit, as the kind names it (biped: Kp_* Nm/rad and Kd_* Nm s/rad, both negative: restoring gains; phi_ref_* rad; tau0_* Nm)"
    )
    condition_legend: str = Field("", description="one line saying what the condition variables are, as the kind words it (the page shows it under the graph)")


class IndividualView(BaseModel):
    id: int
    generation: int
    index: int
    number: int = Field(description="the optimizer's candidate number")
    genome: Any = Field(description='the kind\'s canonical JSON form: a bit string, a list of floats, or an FSM {"states": [...]}')
    fsm: FsmView | None = Field(None, description="for FSM genomes: the same FSM with its variables and conditions named")
    decoded: list[dict[str, Any]]
    operator: str
    parent_ids: list[int]
    parent_generations: list[int | None] = Field(
        default_factory=list, description="each parent's generation, in parent_ids' order (a steady-state parent may be of any earlier one)"
    )
    status: str
    fitness: float | None
    fitness_source: str | None
    predicted_fitness: float | None = Field(None, description="the surrogate's f̂ when it was consulted")
    predicted_error: float | None = Field(None, description="the surrogate's ê where the fitness is predicted")
    real_trials: int = Field(description="real measurements behind the fitness (reused ones included)")
    told: bool = Field(description="its fitness (or 'given up') has been told to the optimizer")
    purpose: PurposeName = Field(
        "search", description="search: asked by the optimizer; remeasure, race and reference: trials the run service added (re-measurement, racing finale, calibration); verify: a re-measurement the operator asked for (POST /api/v1/runs/{run_id}/remeasure)"
    )
    measured_by: list[Measurement] = Field(
        default_factory=list, description="its real trials, in the order measured: the robot, its class, the backend and firmware of each"
    )


class FsmStructurePoint(BaseModel):
    number: int = Field(description="the optimizer's candidate number: evaluations in the order they were asked")
    individual_id: int
    states: int
    transitions: int
    fitness: float | None = Field(description="null: given up, or not measured yet")
    best_states: int | None = Field(description="states of the best FSM measured up to this candidate")
    best_fitness: float | None


class TrialReplay(BaseModel):
    trial_id: int
    individual_id: int
    fitness: float
    replay: dict[str, Any] = Field(description="what the robot recorded, e.g. the biped's link angles over time")


# ---- robot kinds ---------------------------------------------------------------------------


class KindView(BaseModel):
    name: str
    description: str
    kind_options: dict[str, Any] = Field(description="the options this description is for (the kind's defaults unless given)")
    genome: dict[str, Any] = Field(description="the genome space: representation and size")
    direction: Literal["maximize", "minimize"]
    fitness_min: float
    fitness_max: float
    trial_seconds_default: float
    display_columns: list[dict[str, str]] = Field(description="key and label of the decoded rows' columns")
    start_pose_policies: list[str] = Field(description="the start-pose policies this kind's backends carry out")
    default_start_pose: str = Field(description="the start-pose policy of a run that names none")
    details: dict[str, Any] = Field(default_factory=dict, description="what the kind derives from these options (e.g. omega_max of an AsGuard gait)")


class GenomeCheck(_Strict):
    genome: Any = Field(description="a genome in the kind's canonical JSON form")
    kind_options: dict[str, Any] = Field(default_factory=dict)


class GenomeDecoded(BaseModel):
    kind: str
    genome: Any = Field(description="the genome, normalised")
    key: str = Field(description="its canonical text, as stored")
    decoded: list[dict[str, Any]]


# ---- robots ---------------------------------------------------------------------------


class RobotCreate(_Strict):
    name: RobotName
    kind: KnownKind
    robot_class: RobotClassName = Field(
        "hardware",
        description="hardware: the robot itself measures; emulated: a hardware backend talks to evohil's emulator (evohil sim rcx / sim asguard), "
        "which says so on the wire; simulated: a simulator stands in for it. A daemon whose backend or robot is of another class is refused.",
    )


class RobotCreated(BaseModel):
    id: int
    name: str
    kind: str
    robot_class: RobotClassName
    token: str = Field(description="shown once; the server keeps only its hash")


class RobotTokenRotated(BaseModel):
    name: str
    token: str = Field(description="the robot's new token, shown once; the old one no longer works")


class PlacementConfirmation(_Strict):
    lease_id: Count | None = Field(None, ge=1, le=2**31 - 1, description="the attempt the robot was placed for (the page sends it); default: the one it holds now")


MAX_QUEUED_REMEASUREMENTS = 200  # an operator's re-measurements waiting at once, per run: a typo of 5000 would hold the fleet for days


class RemeasureRequest(_Strict):
    """What an operator asks to re-measure: the reported best by default, or one individual's genome."""

    trials: Count = Field(5, ge=1, le=100, description="real trials to add, each from its own start pose (trial seed)")
    individual_id: Count | None = Field(
        None, ge=1, le=2**31 - 1, description="the individual whose genome to re-measure; default: the run's reported best (GET /api/v1/runs/{run_id}: best)"
    )


class RemeasureOrder(BaseModel):
    run_id: int
    individual_id: int = Field(description="the individual whose genome is re-measured (the reported best's, unless one was named)")
    genome: Any = Field(description="the genome, in the kind's canonical JSON form")
    trial_ids: list[int] = Field(description="the trials queued, one per re-measurement; they are GET /api/v1/runs/{run_id}/trials rows like any other")
    nominal_robot_seconds: float = Field(description="what they cost at the run's trial_seconds each, before any start-pose manoeuvre")
    remeasurements: TrialCounts = Field(description="every re-measurement the operator asked for in this run, these included, by trial state")


class RemeasureWithdrawal(BaseModel):
    run_id: int
    withdrawn: int = Field(description="queued re-measurements cancelled; those already on a robot finish and count")
    remeasurements: TrialCounts


class RobotPlaced(BaseModel):
    name: str
    lease_id: int
    trial_id: int
    run_id: int
    placed_at: dt.datetime


SESSION_ID_PATTERN = r"^[A-Za-z0-9_-]{8,64}$"


# How a daemon's declared firmware says that an emulator answered; the daemon's copy is
# protocols/emulators.py (the server imports no wire protocol; tests/test_emulated_robots.py holds them equal).
EMULATOR_FIRMWARE_PREFIX = "emulator: "


class LeaseRequest(_Strict):
    """What the daemon asking runs its trials with (robot_clients sends it); every field optional for older daemons."""

    backend: str | None = Field(None, max_length=64, pattern=r"^[A-Za-z0-9._-]+$", description="the backend's name, e.g. rcx or sim-maze")
    simulated: Annotated[bool, Strict()] | None = Field(None, description="whether the backend is a simulator; refused (403) when the robot's class says otherwise")
    backend_version: Text | None = Field(None, max_length=64, description="the daemon's version (evohil's)")
    host: Text | None = Field(None, max_length=255, description="the lab PC the daemon runs on")
    firmware: Text | None = Field(
        None,
        max_length=128,
        description="what runs on the robot, e.g. the RCX's NQC bridge and its source's digest; "
        f"it starts with {EMULATOR_FIRMWARE_PREFIX!r} when one of evohil's emulators answered (the robot must be registered as emulated)",
    )
    session: str | None = Field(
        None,
        pattern=SESSION_ID_PATTERN,
        description="the daemon's session id: a robot serves one session at a time, and another daemon's session gets 409 until this one ends "
        "(DELETE /api/v1/sessions/{session}) or goes a lease period without a request or a lease in flight",
    )

    @property
    def emulated(self) -> bool:
        """The daemon's robot is one of evohil's emulators, as its firmware answer said."""
        return self.firmware is not None and self.firmware.startswith(EMULATOR_FIRMWARE_PREFIX)


class SessionClaim(LeaseRequest):
    """A daemon claims its robot before it touches it: the same declaration as a lease request's, with the session required."""

    session: str = Field(pattern=SESSION_ID_PATTERN, description="the daemon's session id (it keeps it across restarts on the same PC)")
    starting: Annotated[bool, Strict()] = Field(
        True, description="the daemon is starting and holds no trial: leases of the robot still active are its previous run's, and are failed"
    )


class SessionHeld(BaseModel):
    session: str
    robot: str
    kind: str = Field(description="the robot's kind: a daemon whose backend cannot run it stops before it touches the robot")
    expires_at: dt.datetime = Field(description="unless the daemon speaks to the server again before then (a lease request, heartbeat or result)")
    lease_seconds: float = Field(description="how long the session, and a lease, lasts without word from the daemon")
    leases_given_back: list[int] = Field(
        default_factory=list, description="leases of the robot still active from this daemon's previous run (it crashed mid-trial), failed now so their trials are queued again"
    )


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
    start_mark: int | None = Field(None, description="start_pose.pose_card runs: the mark this trial starts on (its lease's start_mark), whatever the daemon reports")


class TrialRecord(BaseModel):
    """One attempt at a trial, with where its number came from: a run's audit log (issue 14)."""

    lease_id: int
    run_id: int
    trial_id: int
    individual_id: int
    generation: int = Field(description="the individual's generation, from 0 as the API numbers them (the page and the CLI show it from 1)")
    index: int | None = Field(
        description="the individual's place in its generation; null for the trials the run service adds (re-measurements, the racing finale, calibration)"
    )
    genome: Any = Field(description="the measured genome, in the kind's JSON form (as IndividualView.genome)")
    purpose: PurposeName = Field(
        "search", description="why the trial exists, as IndividualView.purpose says: verify is a re-measurement the operator asked for"
    )
    attempt: int
    outcome: Literal["active", "completed", "failed", "expired"] = Field(description="completed: a result; failed: the robot reported a failure; expired: it went silent")
    fitness: float | None = Field(description="the measured fitness, on the attempt that produced it")
    robot: str
    robot_class: RobotClassName
    backend: str | None = Field(description="as the daemon declared it; null for daemons from before issue 14")
    backend_version: str | None
    firmware: str | None
    daemon_host: str | None
    battery_start_v: float | None
    battery_end_v: float | None
    granted_at: dt.datetime
    ended_at: dt.datetime | None
    served_by: str | None = Field(description="the server that granted the lease or took its last heartbeat")
    placed_at: dt.datetime | None = Field(None, description="start-pose policy operator: when someone confirmed the robot was placed for this attempt")
    raw: dict[str, Any] | None = Field(
        None, description="with ?raw=true, the completed attempt's raw measurements as the robot posted them (e.g. wedged, the start pose, timing)"
    )


class RobotView(BaseModel):
    id: int
    name: str
    kind: str
    robot_class: RobotClassName
    created_at: dt.datetime
    last_seen_at: dt.datetime | None
    first_seen_at: dt.datetime | None = Field(None, description="its first contact with the server (for robots from before 0011: its last one then)")
    revoked_at: dt.datetime | None = Field(None, description="when its token was revoked; it leases nothing since")
    archived_at: dt.datetime | None = Field(None, description="when it was taken off the default fleet list (GET /api/v1/robots?archived=include shows it)")
    last_refused_at: dt.datetime | None = Field(None, description="the last time the server refused its daemon (a refused request does not count as contact)")
    last_refusal: str | None = Field(None, description="why, as the daemon was told")
    trials_done: int = Field(0, description="leases it ended with a result")
    trials_failed: int = Field(0, description="leases it ended with a failure it reported")
    leases_expired: int = Field(0, description="leases it let expire (went silent)")
    session_host: str | None = Field(None, description="the host of the daemon session that drives it now, if one does")
    session_started_at: dt.datetime | None = None
    session_expires_at: dt.datetime | None = Field(
        None, description="when the session lapses unless its daemon asks again; a lease in flight holds it beyond that"
    )


# ---- leases ---------------------------------------------------------------------------


class LeaseGranted(BaseModel):
    lease_id: int
    trial_id: int
    run_id: int
    attempt: int
    robot_kind: str
    kind_options: dict[str, Any] = Field(description="the run's options for the kind (e.g. function-nd's function and dimension)")
    genome: Any = Field(description="the kind's canonical JSON form, validated by the kind")
    decoded: list[dict[str, Any]]
    trial_seconds: float
    trial_seed: int
    lease_deadline: dt.datetime
    lease_seconds: float
    heartbeat_seconds: float = Field(description="heartbeat at least this often to keep the lease")
    start_pose: StartPose = Field(default_factory=StartPose, description="the run's start-pose policy: what the daemon does before the trial")
    start_mark: PoseMarkView | None = Field(None, description="start_pose.pose_card only: the mark to put the robot on for this trial")


# What a robot may send as free-form JSON: small and shallow, because the
# operators' page serves progress back every 2 s and raw is kept forever.
PROGRESS_MAX_DEPTH, PROGRESS_MAX_BYTES = 4, 4 * 1024
RAW_MAX_DEPTH, RAW_MAX_BYTES = 8, 64 * 1024


def _is_unicode(text: str) -> bool:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def bounded_json(value: Any, what: str, max_depth: int, max_bytes: int) -> Any:
    """Refuse NaN and infinity, text that is not Unicode, nesting deeper than ``max_depth`` and more than ``max_bytes`` of JSON."""
    stack = [(value, 1)]  # iterative: a hostile nesting must not exhaust Python's recursion
    while stack:
        item, depth = stack.pop()
        if isinstance(item, float) and not math.isfinite(item):
            raise ValueError(f"{what} must not contain NaN or infinity")
        # A lone surrogate ("\\ud800" is valid JSON) was stored, then every
        # view that served it back failed to encode it: a 500 for good.
        for text in (item, *item.keys()) if isinstance(item, dict) else (item,):
            if isinstance(text, str) and not _is_unicode(text):
                raise ValueError(f"{what} must not contain text that is not Unicode (a lone surrogate such as \\ud800)")
        if isinstance(item, (dict, list)):
            if depth > max_depth:
                raise ValueError(f"{what} is nested deeper than {max_depth} levels")
            stack.extend((child, depth + 1) for child in (item.values() if isinstance(item, dict) else item))
    size = len(json.dumps(value, separators=(",", ":")))
    if size > max_bytes:
        raise ValueError(f"{what} is {size} bytes of JSON; at most {max_bytes} are kept")
    return value


class Heartbeat(_Strict):
    progress: dict[str, Any] | None = Field(
        None, description=f"free-form, e.g. elapsed seconds and count so far; at most {PROGRESS_MAX_DEPTH} levels and {PROGRESS_MAX_BYTES} bytes, no NaN"
    )

    @field_validator("progress")
    @classmethod
    def _bounded_progress(cls, value: dict[str, Any] | None) -> dict[str, Any] | None:
        return None if value is None else bounded_json(value, "progress", PROGRESS_MAX_DEPTH, PROGRESS_MAX_BYTES)


class HeartbeatAck(BaseModel):
    lease_id: int
    lease_deadline: dt.datetime
    abort: bool = Field(description="true when the run was cancelled: stop the trial and post a failure (a re-measurement the operator asked for is never aborted)")
    placed: bool = Field(False, description="start-pose policy operator: someone confirmed the robot is placed, so the trial may start")


def _fitness_ranges() -> str:
    ranges = []
    for name in sorted(KINDS):
        kind = get_kind(name)
        facts = kind.describe(kind.parse_options({}))
        ranges.append(f"{name} [{facts['fitness_min']:g}, {facts['fitness_max']:g}] ({facts['direction']})")
    return "; ".join(ranges)


Volts = Annotated[Number, Field(ge=0, le=1000, allow_inf_nan=False)]


class TrialResult(_Strict):
    battery_start_v: Volts | None = Field(None, description="the robot's supply before the trial, where the backend reads it")
    battery_end_v: Volts | None = Field(None, description="and after it")
    fitness: Number = Field(
        allow_inf_nan=False,
        description="a JSON number (a string or a boolean is refused) in the run's kind's range, else 422. With the kinds' default options: "
        + _fitness_ranges()
        + ". A run's options can change it: GET /api/v1/kinds/{name}?kind_options=... states it.",
    )
    raw: dict[str, Any] = Field(
        default_factory=dict, description=f"raw measurements, kept with the trial; at most {RAW_MAX_DEPTH} levels and {RAW_MAX_BYTES} bytes, no NaN"
    )

    @field_validator("raw")
    @classmethod
    def _bounded_raw(cls, value: dict[str, Any]) -> dict[str, Any]:
        # NaN is not JSON; refusing it here keeps the stored raw result portable.
        return bounded_json(value, "raw measurements", RAW_MAX_DEPTH, RAW_MAX_BYTES)


class ResultAck(BaseModel):
    lease_id: int
    trial_id: int
    state: str
    fitness: float
    late: bool = Field(description="the lease had expired, but nobody had taken the trial over, so the result counts")
    recorded_at: dt.datetime


class TrialFailure(_Strict):
    reason: Text = Field(min_length=1, max_length=2000)
    started: Annotated[bool, Strict()] = Field(
        True,
        description="false: the robot never began the trial (say, its link was lost while the parameters were downloaded), "
        "so the attempt is not counted against the trial's max_attempts",
    )


class FailureAck(BaseModel):
    lease_id: int
    trial_id: int
    trial_state: str
    recorded_at: dt.datetime


class RunEventRecord(BaseModel):
    """One entry of a run's event log: what happened to its trials and to the run, in the order it happened."""

    id: int
    at: dt.datetime
    event: str = Field(description="e.g. run-created, batch-asked, leased, result, robot-failure, lease-expired, requeued, placed, run-paused, run-completed")
    trial_id: int | None
    lease_id: int | None
    detail: dict[str, Any] | None = Field(description="what the event carries: a fitness, a failure's reason, a robot, ...")


EXPORT_TABLES = ("generations", "individuals", "trials", "events")
ExportTable = Literal["generations", "individuals", "trials", "events"]
