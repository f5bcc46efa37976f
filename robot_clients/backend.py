"""The one interface every robot backend implements, hardware and simulators alike.

Like python-can's ``BusABC``: the daemon talks only to :class:`RobotBackend`;
each backend lives in its own module under ``robot_clients/backends/`` and is
chosen by name (see :mod:`robot_clients.backends`).  A backend knows how to
get a genome onto its robot, run one timed trial and read the fitness back;
it knows nothing about the server, leases or retries.

Options come from the command line as ``-o KEY=VALUE`` and are converted to
the types of the backend's ``__init__`` annotations in one place
(:mod:`robot_clients.backend_options`); a backend declares typed keyword
arguments and never parses strings.  A backend is a context manager, as
python-can's ``BusABC`` is: ``with create_backend(...) as backend`` closes
the link however the block ends.
"""

from __future__ import annotations

import abc
import termios
import threading
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar

# (elapsed trial seconds, measurements so far, e.g. {"rotation_count": 123})
ProgressCallback = Callable[[float, dict[str, Any]], None]


@dataclass(frozen=True)
class StartPoseOrder:
    """The run's start-pose policy for this trial (robot_kinds.base.START_POSE_POLICIES)."""

    policy: str = "none"
    walk_seconds: float = 5.0
    # start_pose.pose_card: the mark the operator puts the robot on ({number, x_cm, y_cm, heading_deg}), else None
    mark: dict[str, float] | None = None

    @property
    def mark_text(self) -> str:
        """The mark as the operator reads it: 'mark 3 (x -41.2 cm, y 23.3 cm, facing 123 deg)'."""
        m = self.mark
        return "" if m is None else f"mark {int(m['number'])} (x {m['x_cm']:g} cm, y {m['y_cm']:g} cm, facing {m['heading_deg']:g} deg)"


@dataclass(frozen=True)
class TrialSpec:
    """What a backend needs to run one trial; filled from the server's lease."""

    trial_id: int
    lease_id: int
    robot_kind: str
    genome: Any  # the kind's canonical JSON form (bits, a list of floats, ...)
    trial_seconds: float
    trial_seed: int
    decoded: list[dict[str, Any]] = field(default_factory=list)
    kind_options: dict[str, Any] = field(default_factory=dict)
    # random-walk is the backend's to drive (before the trial, not timed with it); the daemon handles operator.
    start_pose: StartPoseOrder = field(default_factory=StartPoseOrder)


@dataclass(frozen=True)
class TrialOutcome:
    fitness: float
    raw: dict[str, Any] = field(default_factory=dict)
    # The robot's supply before and after the trial, where the backend can
    # read it: stored with the trial (battery drift changes fitness).
    battery_start_v: float | None = None
    battery_end_v: float | None = None


class TrialFailed(Exception):
    """The trial could not be completed (robot reset, cable pulled, battery low).

    The daemon reports it to the server, which re-queues the trial.  A backend
    must raise this rather than return a fitness it does not trust.

    ``started=False``: the robot never began the trial (the link failed while
    its parameters went down, before the robot acknowledged the start).  The
    server then does not count the attempt: no robot time was spent on it.
    """

    def __init__(self, reason: str = "", *, started: bool = True) -> None:
        super().__init__(reason)
        self.started = started


class RobotLost(TrialFailed):
    """The robot itself is gone (silent board, dead link), not just this trial.

    The daemon reports the trial as failed, then reconnects the backend before
    it leases again: leasing on would only burn every queued trial's attempts
    on a robot that cannot answer.
    """


# What a robot's link raises when its device is gone at the OS level: a serial
# port or pseudo-terminal hung up (pyserial's SerialException is an OSError;
# termios.error, from tcflush/tcdrain on such a port, is not), an adapter
# unplugged.  A backend turns these into RobotLost; the daemon treats one that
# escapes a backend the same way.
LINK_ERRORS: tuple[type[BaseException], ...] = (OSError, termios.error)


class TrialAborted(TrialFailed):
    """The daemon asked the backend to stop (run cancelled, daemon shutting down)."""


class RobotBackend(abc.ABC):
    #: the name users select with ``--backend``
    name: ClassVar[str]
    #: robot kinds this backend can run trials for
    kinds: ClassVar[tuple[str, ...]]
    #: whether it is a simulator; the server refuses a simulator's daemon a
    #: hardware robot's token, and the other way round (None: not declared)
    simulated: ClassVar[bool | None] = None
    #: whether run_trial drives the random walk of start-pose policy random-walk
    #: before the trial (a trial asking for it from a backend that cannot is failed)
    can_random_walk: ClassVar[bool] = False

    def check_local(self) -> None:  # noqa: B027 - a hook: only a backend with local needs (a serial device) overrides it
        """Check what this PC needs without talking to the robot (a serial device that exists); raise if it is missing.

        The daemon calls it before it claims the robot on the server, so a local
        mistake stops it at once, and ``connect`` only after the claim, so a
        second daemon never disturbs a robot in the middle of another's trial.
        """

    @abc.abstractmethod
    def connect(self) -> dict[str, Any]:
        """Open the link and check the robot answers; returns a description for the log."""

    @abc.abstractmethod
    def run_trial(self, trial: TrialSpec, progress: ProgressCallback, abort: threading.Event) -> TrialOutcome:
        """Run one timed trial.  Call ``progress`` now and then; stop early when ``abort`` is set."""

    def firmware(self) -> str | None:
        """What runs on the robot, as the backend knows it once connected (the RCX's bridge); stored with every trial."""
        return None

    def close(self) -> None:  # noqa: B027 - a hook: a simulator has no link to release
        """Release the link.  Safe to call more than once."""

    def __enter__(self) -> "RobotBackend":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
