"""The contract every robot kind keeps.  A kind is defined once, in its own module.

The server, the robot daemon, the simulators, the exporters, the CLI and the
web page all take what a kind is from its :class:`RobotKind`; none of them
keeps a copy.  A kind imports only the pure evolution core beneath it
(genome spaces, distances, directions), never the server, the clients or
the CLI above it.

Rules for a kind:

* ``name`` is the kind's id in the API and the registry (``robot_kinds.KINDS``).
* ``parse_options(raw)`` validates the run's ``kind_options`` (an experiment
  preset, a problem size) and returns them in canonical form; everything
  else takes the canonical options.  An unknown or bad option raises
  ``ValueError`` naming it.  A kind without options accepts only ``{}``.
* ``genome_space(options)`` is the genome's space; its canonical JSON form is
  what the API shows and what a robot receives.  ``validate_genome`` raises
  :class:`~evolution.genomes.GenomeError` naming the bad field.
* ``direction(options)`` says whether the fitness is maximised or
  minimised, and ``fitness_range(options)`` the finite range a real
  measurement can have; a report outside it is corrupt and refused.
* ``surrogate_distance(options)`` is the LWR model's distance over genomes,
  or None when the kind has none (its runs cannot use the surrogate or the
  'lwr' estimate, and are refused up front).
* ``decode(genome, options)`` gives rows for display (a list of dicts whose
  keys are ``display_columns``); ``format_table`` the same as plain text.
* ``export_program(format, genome, options, ...)`` writes a genome as a
  standalone program for the robot's own toolchain (rcx-wallfollower: NQC),
  in one of ``program_formats``, or returns None; a kind without one keeps
  the defaults (no formats, None), and the server's export route answers 409.
* ``fsm_legend(options)``: a kind whose genome is an FSM says what its
  numbers are (each condition variable's meaning and unit, the state
  variables' units) for the FSM view and the page; None names nothing.
* Methods are pure: no I/O, no global state (``export_program`` alone reads
  the kind's firmware source, which ships with it).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar, Mapping

from evolution.direction import Direction
from evolution.genomes import GenomeSpace
from evolution.surrogate import Distance

Options = Mapping[str, Any]

# Start-pose policies (issue 14): what happens to a robot between two trials.
# A real robot stays where the last trial left it, wedged or not.
START_POSE_NONE = "none"  # nothing: the next trial starts where the last one ended
START_POSE_RANDOM_WALK = "random-walk"  # the robot drives a short random manoeuvre first (its backend must know how)
START_POSE_OPERATOR = "operator"  # the daemon waits until someone confirms the robot is placed
START_POSE_POLICIES = (START_POSE_NONE, START_POSE_RANDOM_WALK, START_POSE_OPERATOR)


@dataclass(frozen=True)
class PoseMark:
    """One marked start pose of a pose card (issue 26): the operator puts the robot on mark ``number``, facing ``heading_deg``."""

    number: int  # from 1, as printed on the card and on the floor
    x_cm: float
    y_cm: float
    heading_deg: float  # counter-clockwise from the arena's +x axis

    def as_dict(self) -> dict[str, float]:
        return {"number": self.number, "x_cm": self.x_cm, "y_cm": self.y_cm, "heading_deg": self.heading_deg}

    @classmethod
    def from_dict(cls, mark: Mapping[str, Any]) -> "PoseMark":
        return cls(int(mark["number"]), float(mark["x_cm"]), float(mark["y_cm"]), float(mark["heading_deg"]))

    @property
    def pose(self) -> tuple[float, float, float]:
        """(x cm, y cm, heading rad), as the simulators take a start pose."""
        return self.x_cm, self.y_cm, math.radians(self.heading_deg)


def mark_of_trial(trial_seed: int, marks: int) -> int:
    """The pose-card mark (from 1) a trial starts on: its trial seed picks it, so trials that share a seed share a mark.

    The racing finale gives every survivor of a round the same seeds, so their comparison is paired on the card.
    """
    return trial_seed % marks + 1


@dataclass(frozen=True)
class ProgramExport:
    """One genome as a standalone program: the robot runs it with no PC."""

    media_type: str
    extension: str  # the file name's ending, without the dot ("nqc")
    text: str


@dataclass(frozen=True)
class FsmLegend:
    """What an FSM kind's numbers are, for people (the FSM view, the page's graph); the core's FSM space knows only names and ranges."""

    #: condition variable name -> (what it is, its unit; "" for a pure number)
    conditions: Mapping[str, tuple[str, str]]
    #: one line saying what all the condition variables are, e.g. under a graph of the FSM
    line: str
    #: state variable name -> its unit
    variable_units: Mapping[str, str]


class RobotKind(ABC):
    name: ClassVar[str]
    #: the start-pose policies its backends carry out (a run asking another is refused)
    start_pose_policies: ClassVar[tuple[str, ...]] = (START_POSE_NONE, START_POSE_OPERATOR)
    #: the policy of a run that names none
    default_start_pose: ClassVar[str] = START_POSE_NONE
    #: one line for operators
    description: ClassVar[str]
    trial_seconds_default: ClassVar[float]
    #: (key, label) of the columns of decode()'s rows, in display order
    display_columns: ClassVar[tuple[tuple[str, str], ...]]
    #: the formats export_program() writes ("nqc"), as the server's export route names them
    program_formats: ClassVar[tuple[str, ...]] = ()

    def default_noise(self, options: Options) -> str:
        """The noise preset (evolution/noise.py) of a run that names none.

        "off" suits a noise-free kind (a test function): shrinking its exact
        values toward the run's mean would only blur them.  A kind whose
        trials are noisy chooses by its benchmark.
        """
        return "off"

    def failed_trial_at_most(self, options: Options) -> float | None:
        """A trial whose fitness is at or below this failed outright (noise.estimate 'outcome'); None: the kind's trials do not split so."""
        return None

    def pose_card(self, options: Options, marks: int) -> tuple[PoseMark, ...] | None:
        """The first ``marks`` start poses of the kind's pose card, the same in every run (a lab marks its floor once); None: the kind has none."""
        return None

    def arena(self, options: Options) -> dict[str, Any] | None:
        """The kind's arena for drawing a pose card (walls as polygons in cm), or None."""
        return None

    def parse_options(self, raw: Options | None) -> dict[str, Any]:
        if raw:
            raise ValueError(f"robot kind {self.name} takes no kind_options, got {', '.join(sorted(raw))}")
        return {}

    @abstractmethod
    def genome_space(self, options: Options) -> GenomeSpace: ...

    @abstractmethod
    def direction(self, options: Options) -> Direction: ...

    @abstractmethod
    def fitness_range(self, options: Options) -> tuple[float, float]: ...

    def fitness_unit(self, options: Options) -> str:
        """What the fitness is measured in, for people: 'counts', 'm', '' for a pure number (the default)."""
        return ""

    @abstractmethod
    def surrogate_distance(self, options: Options) -> Distance | None: ...

    @abstractmethod
    def decode(self, genome: Any, options: Options) -> list[dict[str, Any]]: ...

    def validate_genome(self, genome: Any, options: Options, field: str = "genome") -> Any:
        return self.genome_space(options).validate(genome, field)

    def format_table(self, genome: Any, options: Options) -> str:
        """Plain-text table of decode()'s rows."""
        rows = self.decode(genome, options)
        cells = [[label for _, label in self.display_columns]] + [[_cell(row.get(key)) for key, _ in self.display_columns] for row in rows]
        widths = [max(len(line[i]) for line in cells) for i in range(len(self.display_columns))]
        lines = ["  ".join(c.ljust(w) for c, w in zip(line, widths)).rstrip() for line in cells]
        lines.insert(1, "-" * len(lines[0]))
        return "\n".join(lines)

    def export_program(
        self, format: str, genome: Any, options: Options, *, duration_s: float | None = None, title: str | None = None
    ) -> ProgramExport | None:
        """``genome`` as a standalone program in ``format``, or None when the kind writes none in that format.

        The program runs until stopped, or for ``duration_s`` seconds; ``title``
        heads it.  A duration the program cannot hold raises ``ValueError``.
        """
        return None

    def describe(self, options: Options) -> dict[str, Any]:
        low, high = self.fitness_range(options)
        return {
            "name": self.name,
            "description": self.description,
            "genome": self.genome_space(options).describe(),
            "direction": self.direction(options).value,
            "fitness_min": low,
            "fitness_max": high,
            "trial_seconds_default": self.trial_seconds_default,
            "display_columns": [{"key": k, "label": label} for k, label in self.display_columns],
            "start_pose_policies": list(self.start_pose_policies),
            "default_start_pose": self.default_start_pose,
            "details": self.details(options),
        }

    def trial_seconds_range(self, options: Options) -> tuple[float, float]:
        """The trial lengths a robot of this kind can run (a run asking for another is refused).

        A tenth of a second at least: the daemons time a trial and heartbeat in
        tenths, and a shorter "trial" (5e-324 s was accepted) measures nothing.
        """
        return 0.1, 24 * 3600.0

    def details(self, options: Options) -> dict[str, Any]:
        """Facts the kind derives from its options, for operators (JSON values)."""
        return {}

    def fsm_legend(self, options: Options) -> FsmLegend | None:
        """FSM kinds: what the condition and state variables are and their units; None for a kind that names none."""
        return None


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return "" if value is None else str(value)
