"""Robot kind ``rcx-wallfollower``: the tactile LEGO RCX of the seed
(rcx-tactile-wall-following-ga-lwr.txt, sections 4-6).

This module is the single definition of the kind (``KIND`` at the bottom keeps
the :class:`~robot_kinds.base.RobotKind` contract).  The server, the robot
daemon, the simulators, the firmware map and the NQC exporter import it; none
of them keeps a copy of the layout.

Genome layout (64 bits, a string of '0'/'1', index 0 first):

    bits  0- 7  sensor state S2 (front bumper)
    bits  8-15  S3 (left bumper)
    bits 16-23  S4 (right bumper)
    bits 24-31  S5 (left antenna bent outwards)
    bits 32-39  S6 (left antenna bent inwards)
    bits 40-47  S7 (right antenna bent inwards)
    bits 48-55  S8 (right antenna bent outwards)
    bits 56-63  S9 (both antennas bent outwards)

Within a state the 8 bits are the seed's s1..s8 in order:

    s1 s2 s3   motor action code, s1 the most significant bit (0-7), see
               MOTOR_ACTIONS below
    s4..s8     delays by seed eq. 5:
                   left  delay = 40*s4 + 20*s5 + 10*s6  ms
                   right delay = 40*s4 + 20*s7 + 10*s8  ms

S1 (no contact) is not in the genome: both motors forward, 0 ms (seed 5.1).

Motor action codes.  Each motor is forward, reverse or float; float/float is
excluded so the robot never stands still (seed 5.1), which leaves exactly 8.
The seed does not publish its numbering, so ours groups the actions by how
they move the robot:

    code  left   right   motion
      0   fwd    fwd     straight ahead
      1   fwd    rev     spin clockwise (turn right on the spot)
      2   rev    fwd     spin counter-clockwise (turn left on the spot)
      3   rev    rev     straight back
      4   fwd    float   arc right: only the left side drives forward
      5   float  fwd     arc left: only the right side drives forward
      6   rev    float   back up on the left side only
      7   float  rev     back up on the right side only
"""

from __future__ import annotations

import copy
import enum
from dataclasses import dataclass
from typing import Any

from robot_kinds import rcx_pose_card
from robot_kinds.base import START_POSE_POLICIES, START_POSE_RANDOM_WALK, Options, PoseMark, ProgramExport, RobotKind
from evolution.direction import Direction
from evolution.genomes import BitStrings, GenomeError
from evolution.surrogate import Distance, HammingDistance

KIND_NAME = "rcx-wallfollower"

GENOME_BITS = 64
BITS_PER_STATE = 8
TRIAL_SECONDS_DEFAULT = 50.0  # seed section 6: "a period of 50 seconds"

# The rotation count is the fitness.  Obstacle-free straight driving for 50 s
# gives about 1000 counts (seed 5.2); a brick cannot report much more than that
# forwards or backwards, so anything beyond +/-1500 is a corrupted report.
FITNESS_MIN = -1500.0
FITNESS_MAX = 1500.0
DIRECTION = Direction.MAXIMIZE  # the tail wheel's count: further along the wall is better
GENOME_SPACE = BitStrings(GENOME_BITS)


class MotorDirection(enum.Enum):
    FORWARD = "fwd"
    REVERSE = "rev"
    FLOAT = "float"


F, R, X = MotorDirection.FORWARD, MotorDirection.REVERSE, MotorDirection.FLOAT

# code -> (left, right); see the module docstring for the reasoning.
MOTOR_ACTIONS: tuple[tuple[MotorDirection, MotorDirection], ...] = (
    (F, F),
    (F, R),
    (R, F),
    (R, R),
    (F, X),
    (X, F),
    (R, X),
    (X, R),
)
ACTION_CODES = {action: code for code, action in enumerate(MOTOR_ACTIONS)}


class SensorState(enum.IntEnum):
    """The nine perceptions of seed 5.1, numbered as the seed numbers them."""

    NO_CONTACT = 1
    FRONT_BUMPER = 2
    LEFT_BUMPER = 3
    RIGHT_BUMPER = 4
    LEFT_ANTENNA_OUTWARD = 5
    LEFT_ANTENNA_INWARD = 6
    RIGHT_ANTENNA_INWARD = 7
    RIGHT_ANTENNA_OUTWARD = 8
    BOTH_ANTENNAS_OUTWARD = 9

    @property
    def label(self) -> str:
        return _STATE_LABELS[self]


_STATE_LABELS = {
    SensorState.NO_CONTACT: "no contact",
    SensorState.FRONT_BUMPER: "front bumper",
    SensorState.LEFT_BUMPER: "left bumper",
    SensorState.RIGHT_BUMPER: "right bumper",
    SensorState.LEFT_ANTENNA_OUTWARD: "left antenna outward",
    SensorState.LEFT_ANTENNA_INWARD: "left antenna inward",
    SensorState.RIGHT_ANTENNA_INWARD: "right antenna inward",
    SensorState.RIGHT_ANTENNA_OUTWARD: "right antenna outward",
    SensorState.BOTH_ANTENNAS_OUTWARD: "left & right antenna outward",
}

# States S2..S9 in genome order.
GENOME_STATES: tuple[SensorState, ...] = tuple(SensorState(i) for i in range(2, 10))


@dataclass(frozen=True)
class TouchReadings:
    """The six binary touch sensors of the robot (seed section 4, Fig. 1).

    The three front bumpers share two touch sensors: the left bumper presses
    ``bumper_left``, the right one ``bumper_right`` and the centre bumper both.
    """

    bumper_left: bool = False
    bumper_right: bool = False
    left_antenna_in: bool = False
    left_antenna_out: bool = False
    right_antenna_in: bool = False
    right_antenna_out: bool = False


def classify(touch: TouchReadings) -> SensorState:
    """Map the six touch sensors to one of S1..S9 (seed 5.1 priorities).

    Bumpers come first; antennas only count when no bumper is pressed.  Among
    the antenna states "both outwards" (S9) is checked before the single
    antenna states, then the left antenna before the right one.  The seed lists
    no state for the remaining antenna combinations (for example both bent
    inwards), so the left antenna decides those.
    """
    if touch.bumper_left and touch.bumper_right:
        return SensorState.FRONT_BUMPER
    if touch.bumper_left:
        return SensorState.LEFT_BUMPER
    if touch.bumper_right:
        return SensorState.RIGHT_BUMPER
    if touch.left_antenna_out and touch.right_antenna_out:
        return SensorState.BOTH_ANTENNAS_OUTWARD
    if touch.left_antenna_out:
        return SensorState.LEFT_ANTENNA_OUTWARD
    if touch.left_antenna_in:
        return SensorState.LEFT_ANTENNA_INWARD
    if touch.right_antenna_in:
        return SensorState.RIGHT_ANTENNA_INWARD
    if touch.right_antenna_out:
        return SensorState.RIGHT_ANTENNA_OUTWARD
    return SensorState.NO_CONTACT


@dataclass(frozen=True)
class MotorCommand:
    direction: MotorDirection
    delay_ms: int


@dataclass(frozen=True)
class StateAction:
    """One row of the seed's Table 1."""

    state: SensorState
    left: MotorCommand
    right: MotorCommand

    def as_row(self) -> dict:
        return {
            "state": f"S{int(self.state)}",
            "label": self.state.label,
            "left_direction": self.left.direction.value,
            "left_delay_ms": self.left.delay_ms,
            "right_direction": self.right.direction.value,
            "right_delay_ms": self.right.delay_ms,
        }


DEFAULT_ACTION = StateAction(
    SensorState.NO_CONTACT,
    MotorCommand(MotorDirection.FORWARD, 0),
    MotorCommand(MotorDirection.FORWARD, 0),
)


def validate_genome(genome: str) -> str:
    return GENOME_SPACE.validate(genome)


def delays_ms(s4: int, s5: int, s6: int, s7: int, s8: int) -> tuple[int, int]:
    # seed eq. 5: dt_l = 40*s4 + 20*s5 + 10*s6, dt_r = 40*s4 + 20*s7 + 10*s8
    return 40 * s4 + 20 * s5 + 10 * s6, 40 * s4 + 20 * s7 + 10 * s8


def decode_state_bits(state: SensorState, bits: str) -> StateAction:
    s = [int(b) for b in bits]
    code = 4 * s[0] + 2 * s[1] + s[2]
    left_dir, right_dir = MOTOR_ACTIONS[code]
    left_delay, right_delay = delays_ms(s[3], s[4], s[5], s[6], s[7])
    return StateAction(state, MotorCommand(left_dir, left_delay), MotorCommand(right_dir, right_delay))


def decode_genome(genome: str) -> list[StateAction]:
    """Genome -> the seed's Table 1: S1 (fixed) followed by S2..S9."""
    validate_genome(genome)
    rows = [DEFAULT_ACTION]
    for i, state in enumerate(GENOME_STATES):
        rows.append(decode_state_bits(state, genome[i * BITS_PER_STATE : (i + 1) * BITS_PER_STATE]))
    return rows


def controller_table(genome: str) -> dict[SensorState, StateAction]:
    return {row.state: row for row in decode_genome(genome)}


def encode_state(action: tuple[MotorDirection, MotorDirection], left_delay_ms: int, right_delay_ms: int) -> str:
    """Inverse of :func:`decode_state_bits`.

    Eq. 5 shares s4 (40 ms) between both motors, so a pair of delays is
    encodable only if both are >= 40 ms or both are < 40 ms, each a multiple of
    10 ms up to 70 ms.
    """
    if action not in ACTION_CODES:
        raise GenomeError(f"motor action {action} is not one of the 8 allowed actions")
    for d in (left_delay_ms, right_delay_ms):
        if d % 10 or not 0 <= d <= 70:
            raise GenomeError(f"delay {d} ms is not a multiple of 10 in 0-70 ms")
    s4l, s4r = left_delay_ms >= 40, right_delay_ms >= 40
    if s4l != s4r:
        raise GenomeError(
            f"delays {left_delay_ms}/{right_delay_ms} ms cannot share the 40 ms bit s4 (seed eq. 5)"
        )
    s4 = int(s4l)
    rest_l, rest_r = left_delay_ms - 40 * s4, right_delay_ms - 40 * s4
    code = ACTION_CODES[action]
    bits = [code >> 2 & 1, code >> 1 & 1, code & 1, s4, rest_l // 20, rest_l // 10 % 2, rest_r // 20, rest_r // 10 % 2]
    return "".join(str(b) for b in bits)


def encode_genome(table: dict[SensorState, tuple[tuple[MotorDirection, MotorDirection], int, int]]) -> str:
    """Build a genome from {state: ((left, right), left_ms, right_ms)} for S2..S9."""
    missing = [s for s in GENOME_STATES if s not in table]
    if missing:
        raise GenomeError(f"no action given for {', '.join(f'S{int(s)}' for s in missing)}")
    return "".join(encode_state(*table[s]) for s in GENOME_STATES)


def format_table(genome: str) -> str:
    """Plain-text rendering of the seed's Table 1 for a genome."""
    header = f"{'sensor state':<34} {'left motor':<16} {'right motor':<16}"
    lines = [header, f"{'':<34} {'dir':<6}{'delay':>8}   {'dir':<6}{'delay':>8}", "-" * len(header)]
    for row in decode_genome(genome):
        name = f"S{int(row.state)}: {row.state.label}"
        lines.append(
            f"{name:<34} {row.left.direction.value:<6}{row.left.delay_ms:>5} ms   "
            f"{row.right.direction.value:<6}{row.right.delay_ms:>5} ms"
        )
    return "\n".join(lines)


# The walk of the start-pose policy random-walk drives these actions (both
# forward, turn right, turn left, both back): bridge.nqc's Random(WALK_ACTIONS)
# picks the code, and the maze simulator's walk draws from the same four.
WALK_ACTIONS = MOTOR_ACTIONS[:4]
# A trial whose tail-wheel count never got further than this from zero (as
# sampled about once a second, and at the end) is reported as probably wedged
# (raw["wedged"]): the seed's S1 drives both wheels forward whenever nothing
# touches, so a robot that got nowhere in a whole trial was held by a wall, or
# its genome froze it against one, or it turned on the spot.  Either way the
# next trial starts from the same spot unless the run's start_pose moves it.
WEDGED_MAX_COUNTS = 2
WEDGED_MIN_TRIAL_SECONDS = 5.0


def looks_wedged(farthest_count: int, trial_seconds: float) -> bool:
    """``farthest_count``: the largest |rotation count| seen during the trial."""
    return trial_seconds >= WEDGED_MIN_TRIAL_SECONDS and abs(farthest_count) <= WEDGED_MAX_COUNTS


def wedge_report(farthest_count: int, trial_seconds: float) -> dict[str, Any]:
    """What a backend puts in raw about a wedge, the same for the brick and the simulator."""
    wedged = looks_wedged(farthest_count, trial_seconds)
    report: dict[str, Any] = {"wedged": wedged, "farthest_count": farthest_count}
    if wedged:
        report["wedged_why"] = (
            f"in {trial_seconds:g} s the tail wheel never got more than {abs(farthest_count)} counts from where it started "
            f"(at most {WEDGED_MAX_COUNTS}: the robot got nowhere); the next trial starts from the same spot unless the run's start_pose moves the robot"
        )
    return report


class RcxWallFollower(RobotKind):
    name = KIND_NAME
    start_pose_policies = START_POSE_POLICIES  # the NQC bridge and the maze simulator both drive the random walk
    # A robot a genome left wedged starts every later trial wedged: bench/start_pose.py measured
    # the reported genome at 2.0x with a 5 s walk against none (docs/benchmarks.md, "Start pose").
    default_start_pose = START_POSE_RANDOM_WALK
    description = "LEGO RCX tactile wall-follower: 64-bit sensor-state -> motor-action table, tail-wheel rotation count after the trial"
    trial_seconds_default = TRIAL_SECONDS_DEFAULT
    display_columns = (
        ("state", "state"),
        ("label", "sensor state"),
        ("left_direction", "left"),
        ("left_delay_ms", "left ms"),
        ("right_direction", "right"),
        ("right_delay_ms", "right ms"),
    )
    program_formats = ("nqc",)

    def genome_space(self, options: Options) -> BitStrings:
        return GENOME_SPACE

    def direction(self, options: Options) -> Direction:
        return DIRECTION

    def default_noise(self, options: Options) -> str:
        # One 50 s trial is dominated by the start pose; bench/noise.py (docs/benchmarks.md) chose this
        # preset on run seeds 1-20 (1.69 x the seed's honest score at 200 real trials, 75 % paired wins).
        # On 50 seeds it was not chosen on it is 1.02 x (49 % wins): no worse, and no preset is shown better.
        return "smoothed-race"

    def fitness_range(self, options: Options) -> tuple[float, float]:
        return FITNESS_MIN, FITNESS_MAX

    def failed_trial_at_most(self, options: Options) -> float:
        # A wedged trial's tail wheel never gets more than WEDGED_MAX_COUNTS from zero, so it ends there or below.
        return float(WEDGED_MAX_COUNTS)

    def fitness_unit(self, options: Options) -> str:
        return "counts"  # the tail wheel's rotation-sensor counts over the trial

    def surrogate_distance(self, options: Options) -> Distance:
        return HammingDistance(GENOME_BITS)  # seed eq. 2

    def decode(self, genome: Any, options: Options) -> list[dict[str, Any]]:
        return [row.as_row() for row in decode_genome(genome)]

    def format_table(self, genome: Any, options: Options) -> str:
        return format_table(genome)

    def export_program(
        self, format: str, genome: Any, options: Options, *, duration_s: float | None = None, title: str | None = None
    ) -> ProgramExport | None:
        if format not in self.program_formats:
            return None
        from robot_kinds import rcx_nqc  # it imports this module, and reads bridge.nqc only when a program is written

        return ProgramExport(rcx_nqc.MEDIA_TYPE, "nqc", rcx_nqc.export_nqc(genome, duration_s=duration_s, title=title))

    def pose_card(self, options: Options, marks: int) -> tuple[PoseMark, ...]:
        return _POSE_CARD[:marks]  # a lease asks for its mark: built once, not per request

    def arena(self, options: Options) -> dict[str, Any]:
        return copy.deepcopy(rcx_pose_card.ARENA)  # the caller's to keep


# One card for every run, drawn once in the seed's arena as the simulators place a robot afresh (rcx_pose_card.py).
_POSE_CARD = tuple(PoseMark(n, x, y, heading) for n, (x, y, heading) in enumerate(rcx_pose_card.MARKS, start=1))

KIND = RcxWallFollower()
