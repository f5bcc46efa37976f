"""State machines of runs, trials and leases: the allowed transitions, in one place."""

from __future__ import annotations

import dataclasses
import enum
from typing import Any


class IllegalTransition(RuntimeError):
    pass


class _StateMachine(str, enum.Enum):
    """A str enum whose members know which states may follow them."""

    def can_become(self, new: "_StateMachine") -> bool:
        return new in _TRANSITIONS[type(self)][self]

    def check_transition(self, new: "_StateMachine") -> "_StateMachine":
        if not self.can_become(new):
            raise IllegalTransition(f"{type(self).__name__} {self.value} cannot become {new.value}")
        return new

    def is_finished(self) -> bool:
        return not _TRANSITIONS[type(self)][self]


class RunState(_StateMachine):
    RUNNING = "running"
    PAUSED = "paused"
    COMPLETED = "completed"
    CANCELLED = "cancelled"
    FAILED = "failed"


class TrialState(_StateMachine):
    QUEUED = "queued"
    LEASED = "leased"
    DONE = "done"
    FAILED = "failed"
    CANCELLED = "cancelled"


class LeaseState(_StateMachine):
    ACTIVE = "active"
    COMPLETED = "completed"  # the robot posted a result
    FAILED = "failed"  # the robot posted a failure
    EXPIRED = "expired"  # not heartbeated before its deadline


class RobotClass(str, enum.Enum):
    """What measures for a robot: the robot itself, a hardware backend talking to one of evohil's emulators, or a simulator standing in for it.

    EMULATED is the hardware backends' path (the IR link, the CAN bus) with
    ``evohil sim rcx`` / ``evohil sim asguard`` at its far end: the emulator
    says so on the wire (protocols/emulators.py) and the daemon declares it,
    so its trials are never stored as the robot's own.
    """

    HARDWARE = "hardware"
    EMULATED = "emulated"
    SIMULATED = "simulated"


class FitnessSource(str, enum.Enum):
    REAL = "real"  # measured on a robot (or a simulated one standing in for it)
    PREDICTED = "predicted"  # from a surrogate model; never trains it, never "best"


class IndividualStatus(str, enum.Enum):
    PENDING = "pending"  # waiting for its trial
    EVALUATED = "evaluated"
    GIVEN_UP = "given_up"  # every trial failed and the run chose not to retry


class RacePhase(_StateMachine):
    RACING = "racing"  # its rounds are measured
    DECIDED = "decided"  # the winner is named; the run has ended


@dataclasses.dataclass
class RaceState:
    """The racing finale's state (server/service/racing.py), kept as JSON in ``runs.noise_state["race"]``."""

    phase: RacePhase
    round: int  # the round being measured, from 0 (the last one once decided)
    schedule: list[list[int]]  # per round: [survivors, trials each]
    survivors: list[str]  # genome keys, best first as of the last round
    budget: int  # real trials the finale may use
    started_after: str  # why the search ended
    winner: str | None = None
    # The run's last trial when the race was decided: the operator's re-measurements after it overrule the verdict.
    last_trial_id: int | None = None

    @classmethod
    def of(cls, noise_state: dict[str, Any] | None) -> "RaceState | None":
        stored = (noise_state or {}).get("race")
        if stored is None:
            return None
        return cls(**{**stored, "phase": RacePhase(stored["phase"])})

    def stored(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "phase": self.phase.value}

    @property
    def racing(self) -> bool:
        return self.phase == RacePhase.RACING


_TRANSITIONS: dict[type, dict] = {
    RacePhase: {RacePhase.RACING: {RacePhase.DECIDED}, RacePhase.DECIDED: set()},
    RunState: {
        RunState.RUNNING: {RunState.PAUSED, RunState.COMPLETED, RunState.CANCELLED, RunState.FAILED},
        # PAUSED -> COMPLETED/FAILED: results of trials already on a robot when
        # the operator paused still count, and the last one may end the run.
        RunState.PAUSED: {RunState.RUNNING, RunState.CANCELLED, RunState.COMPLETED, RunState.FAILED},
        RunState.COMPLETED: set(),
        RunState.CANCELLED: set(),
        RunState.FAILED: set(),
    },
    TrialState: {
        # QUEUED -> DONE: a late result from an expired lease whose trial
        # nobody has leased again yet; robot time is too dear to throw away.
        TrialState.QUEUED: {TrialState.LEASED, TrialState.DONE, TrialState.CANCELLED},
        # LEASED -> CANCELLED: the run was cancelled while a robot held the trial.
        TrialState.LEASED: {TrialState.DONE, TrialState.QUEUED, TrialState.FAILED, TrialState.CANCELLED},
        TrialState.DONE: set(),
        # FAILED -> DONE: the late result of the lease whose expiry used up the
        # last attempt, when nobody has measured the individual since.
        TrialState.FAILED: {TrialState.DONE},
        TrialState.CANCELLED: set(),
    },
    LeaseState: {
        # EXPIRED -> COMPLETED: the late result above.
        LeaseState.ACTIVE: {LeaseState.COMPLETED, LeaseState.FAILED, LeaseState.EXPIRED},
        LeaseState.EXPIRED: {LeaseState.COMPLETED},
        LeaseState.COMPLETED: set(),
        LeaseState.FAILED: set(),
    },
}


class IndividualPurpose(str, enum.Enum):
    """Why an individual exists: the optimizer asked for it, or the run service added a trial of a known genome."""

    SEARCH = "search"  # asked by the optimizer, and told to it
    REMEASURE = "remeasure"  # another trial of a genome with a good estimate (noise.remeasure_per_generation)
    RACE = "race"  # a trial of the successive-halving finale
    REFERENCE = "reference"  # a drift calibration trial of the run's reference genome
    # A re-measurement the operator asked for (POST /runs/{id}/remeasure): on top
    # of the run's budget, and leased even once the run has ended.
    VERIFY = "verify"
