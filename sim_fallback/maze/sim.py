"""One 50 s trial of the tactile RCX robot in a MazeWorld.

Control loop (seed sections 4 and 5.1), ticking every ``TICK_S`` = 10 ms:
whenever a motor's hold has run out the touch sensors are read, classify()
gives S1..S9 and that motor takes the state's command from the genome's
controller_table.  Left and right hold their commands independently for their
own delays (seed eq. 5 delays; "even if the sensor state changes in the
meantime the specified motor action is not aborted prior to the delay
period"); a 0 ms delay lasts one tick.  S1 (no contact) drives both motors
forward (seed 5.1).

Motion that would put an outline point into a wall or can is refused for the
whole tick: the robot stalls and the tail wheel does not turn.

Speed.  The world is a precomputed distance grid (world.py).  Every sensor or
outline group keeps a clearance budget: after a look-up at some pose, the group
cannot touch anything until its points have moved further than the clearance,
and the movement since is bounded by the accumulated |v| dt + |omega| dt * R.
So ticks far from obstacles cost no look-ups at all, and free driving in S1 is
jumped over in one exact arc up to the first tick at which any group could
come into contact.  When the robot stalls with the pose unchanged since the
sensors were read and both motors already on the command that state gives,
nothing can ever change again (fixed point), so the rest of the trial is
skipped.  All of this is exact with respect to tick-by-tick stepping of the
same model: it only skips work whose outcome is already known.

Trial randomness comes from the trial seed only (random.Random(seed)): a start
pose uniform over the free corridor with a uniform heading, and one motor gain
per side drawn uniformly from 1 +- ``MOTOR_GAIN_SPREAD`` (real LEGO motors are
never equal, so "straight" drifts into a slow curve).  No per-tick noise: the
same genome and seed always give the same result, and the fitness still varies
with the start pose as the seed reports.
"""

from __future__ import annotations

import math
import random
from array import array
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Callable, Iterable

from robot_kinds.rcx_wallfollower import (
    DEFAULT_ACTION,
    WALK_ACTIONS,
    MotorCommand,
    SensorState,
    StateAction,
    TouchReadings,
    classify,
    controller_table,
)

from . import robot as rb
from .world import MazeWorld, default_maze

try:  # the compiled plain stepper (setup.py builds it; optional)
    from . import _plainstep
except ImportError:  # pragma: no cover - exercised only where no C compiler was found
    _plainstep = None

MOTOR_GAIN_SPREAD = 0.02
START_CLEARANCE_CM = 1.0
TICKS_PER_PROGRESS = 100  # progress() about once per simulated second
PATH_EVERY_TICKS = 25  # a replay's pose every 0.25 s: 201 poses in a 50 s trial, a few KB of JSON
assert TICKS_PER_PROGRESS % PATH_EVERY_TICKS == 0
# Before an S1 jump a group is re-measured if its budget would stop the jump
# within this many ticks and it has used up at least _JUMP_REFRESH_USED_CM
# since it was last measured (re-measuring can win back at most that much).
_JUMP_REFRESH_TICKS = 100
_JUMP_REFRESH_USED_CM = 1.0

ProgressCallback = Callable[[float, int], None]


@dataclass
class MazeTrialResult:
    genome: str | None
    seed: int | None
    rotation_count: int
    sim_seconds: float
    distance_m: float  # rotation_count * 5.9 mm, the seed's reading of the count
    path_m: float  # length of the path of the body centre
    collisions: int  # times the robot went from moving to stalled
    stalled_seconds: float
    start_pose: tuple[float, float, float]  # x cm, y cm, heading rad
    end_pose: tuple[float, float, float]
    motor_gains: tuple[float, float]
    state_ticks: dict[str, int] = field(default_factory=dict)  # ticks per S-state in command
    fixed_point_at_s: float | None = None  # when the robot froze for good, if it did
    cycle_skipped_s: float = 0.0  # time fast-forwarded through a repeating limit cycle
    world: str = ""

    def as_dict(self) -> dict:
        return {
            "genome": self.genome,
            "seed": self.seed,
            "rotation_count": self.rotation_count,
            "sim_seconds": self.sim_seconds,
            "distance_m": self.distance_m,
            "path_m": self.path_m,
            "collisions": self.collisions,
            "stalled_seconds": self.stalled_seconds,
            "start_pose": list(self.start_pose),
            "end_pose": list(self.end_pose),
            "motor_gains": list(self.motor_gains),
            "state_ticks": dict(self.state_ticks),
            "fixed_point_at_s": self.fixed_point_at_s,
            "cycle_skipped_s": self.cycle_skipped_s,
            "world": self.world,
        }


def _classify_table() -> tuple[list[int], list[bool]]:
    """classify() for all 64 sensor combinations, indexed by
    bumper_left | bumper_right<<1 | l_in<<2 | l_out<<3 | r_in<<4 | r_out<<5,
    plus, per bumper pair, whether the antennas can change the answer."""
    states = []
    for bits in range(64):
        touch = TouchReadings(*(bool(bits >> i & 1) for i in range(6)))
        states.append(int(classify(touch)))
    antennas_matter = [len({states[b | a << 2] for a in range(16)}) > 1 for b in range(4)]
    return states, antennas_matter


_CLASSIFY, _ANTENNAS_MATTER = _classify_table()


class _Groups:
    """Sample-point groups in grid units, in a fixed order: the three bumpers
    (outline and sensor at once), six stretches of rear and sides, the left
    and right antenna."""

    OUTLINE_NAMES = (
        "bumper_left",
        "bumper_centre",
        "bumper_right",
        "rear_left",
        "rear_right",
        "side_left_front",
        "side_left_back",
        "side_right_front",
        "side_right_back",
    )
    BUMPER_LEFT, BUMPER_CENTRE, BUMPER_RIGHT = 0, 1, 2
    OUTLINE = tuple(range(len(OUTLINE_NAMES)))
    ANTENNAS = (len(OUTLINE_NAMES), len(OUTLINE_NAMES) + 1)
    ALL = tuple(range(len(OUTLINE_NAMES) + 2))

    def __init__(self, cell_cm: float) -> None:
        outline = rb.outline_groups()
        pts_cm = [outline[n] for n in self.OUTLINE_NAMES]
        self.antenna_dir = []
        self.antenna_root = []
        for side in ("left", "right"):
            root, u, pts = rb.antenna_geometry(side)
            pts_cm.append(pts)
            self.antenna_root.append(root)
            self.antenna_dir.append(u)
        ih = 1.0 / cell_cm
        self.points = [[(px * ih, py * ih) for px, py in pts] for pts in pts_cm]
        self.reach = [max(math.hypot(px, py) for px, py in pts) for pts in pts_cm]
        self.threshold = [rb.BUMPER_TRIGGER_CM] * 3 + [0.0] * (len(self.OUTLINE_NAMES) - 3) + [rb.ANTENNA_TRIGGER_CM] * 2


@lru_cache(maxsize=8)
def _groups_for(cell_cm: float) -> _Groups:
    """The sample-point groups for a grid cell size, built once (nobody mutates them)."""
    return _Groups(cell_cm)


def _check_start_pose(world: MazeWorld, groups: _Groups, pose: tuple[float, float, float]) -> None:
    """ValueError if the body outline at ``pose`` reads as inside an obstacle on the grid."""
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    ih = 1.0 / world.cell_cm
    xb, yb = (x - world.grid_x0) * ih, (y - world.grid_y0) * ih
    cells, w = world.cells, world.grid_w
    for g in _Groups.OUTLINE:
        if min([cells[int(yb + s * px + c * py) * w + int(xb + c * px - s * py)] for px, py in groups.points[g]]) < 0.0:
            raise ValueError(f"start pose {pose} puts the body into an obstacle")


def check_start_pose(world: MazeWorld, pose: tuple[float, float, float]) -> None:
    """ValueError if the robot's body at ``pose`` (x cm, y cm, heading rad) would be inside a wall or a can."""
    _check_start_pose(world, _groups_for(world.cell_cm), pose)


def random_start_pose(world: MazeWorld, rng: random.Random) -> tuple[float, float, float]:
    """Uniform position over the free space (body at least 1 cm clear of any
    obstacle), uniform heading."""
    groups = _groups_for(world.cell_cm)
    x_min, y_min, x_max, y_max = world.start_region()
    outline = [p for g in _Groups.OUTLINE for p in groups.points[g]]
    h = world.cell_cm
    while True:
        x, y = rng.uniform(x_min, x_max), rng.uniform(y_min, y_max)
        th = rng.uniform(-math.pi, math.pi)
        c, s = math.cos(th), math.sin(th)
        if all(
            world.lookup(x + (c * px - s * py) * h, y + (s * px + c * py) * h) >= START_CLEARANCE_CM
            for px, py in outline
        ):
            return x, y, th


def run_controller(
    world: MazeWorld,
    table: dict[SensorState, StateAction],
    start_pose: tuple[float, float, float],
    duration_s: float = 50.0,
    motor_gains: tuple[float, float] = (1.0, 1.0),
    progress: ProgressCallback | None = None,
    trace: list | None = None,
    check_start: bool = True,
    shortcuts: bool = True,
    engine: str = "auto",
    path: list | None = None,
) -> MazeTrialResult:
    """Run a controller table (S1..S9 -> StateAction) from a given pose.

    ``path``, if given, receives (seconds, x, y, heading) at the start and
    every PATH_EVERY_TICKS ticks: what the page's replay draws.  Unlike
    ``trace`` it costs the compiled engine nothing but the calls.

    Raises ValueError if the body outline at ``start_pose`` already reads as
    inside an obstacle on the grid (it could never move then); ``check_start``
    False skips that, for sensing a pose that touches a wall.

    ``shortcuts`` False turns off every speed-up (clearance budgets, S1 jumps,
    held-command arcs, fixed-point and limit-cycle skipping) and steps plainly
    tick by tick; it exists to check that the speed-ups change nothing.  It
    applies to the Python engine only: the compiled engine always steps
    plainly, so its results never report a fixed point or a skipped cycle.

    ``trace``, if given, receives (tick, x, y, heading, state) after every
    executed step (jumps add one entry at their end); it is for tests and
    plots and slows the run down.

    ``engine``: "compiled" steps plainly in C (_plainstep.c), giving the very
    doubles the Python plain loop gives; "python" runs _PythonLoop below;
    "auto" (the default) takes the compiled one when it is built and no
    trace is asked for.  Rotation counts, collisions and state ticks are the
    same whichever runs.
    """
    if _use_compiled_engine(engine, trace):
        return _compiled_plain_run(world, table, start_pose, duration_s, motor_gains, progress, check_start, path)
    if path is not None:  # the Python loop: sampled from its trace, stepped plainly so every tick is in it (jumps would skip poses)
        steps: list = []
        result = run_controller(world, table, start_pose, duration_s, motor_gains, progress, steps, check_start, False, "python")
        if trace is not None:
            trace.extend(steps)
        path.extend(_sampled_path(start_pose, steps, int(round(duration_s / rb.TICK_S))))
        return result
    loop = _PythonLoop(world, table, start_pose, duration_s, motor_gains, shortcuts)
    if check_start:
        _check_start_pose(world, loop.groups, start_pose)
    return loop.run(progress, trace)


def _use_compiled_engine(engine: str, trace: list | None) -> bool:
    """Whether run_controller's ``engine`` (with or without a ``trace``) means the compiled loop."""
    if engine not in ("auto", "compiled", "python"):
        raise ValueError(f"engine must be 'auto', 'compiled' or 'python', not {engine!r}")
    if engine == "compiled" and _plainstep is None:
        raise RuntimeError("the compiled maze stepper (sim_fallback.maze._plainstep) is not built; reinstall with a C compiler")
    if engine == "compiled" or (engine == "auto" and _plainstep is not None and trace is None):
        if trace is not None:
            raise ValueError("the compiled engine keeps no trace; use engine='python'")
        return True
    return False


class _PythonLoop:
    """run_controller's Python engine: one trial's state and the steps of its loop.

    Each tick: when a motor's hold has run out, read the sensors and take the
    new commands (``_take_commands``), then either jump over free driving
    (``_jump_free_driving``), hold both commands in one arc
    (``_held_arc_ticks``, ``_drive_held_arc``) or step one tick
    (``_step_one_tick``), which a wall may refuse (``_stall``).

    Clearance budgets (the module docstring's "Speed"): ``travel_cm`` and
    ``turn_rad`` add up |v| dt and |omega| dt since the start; group g's
    budget ``clearance[g]`` was measured when they stood at ``travel_at[g]``
    and ``turn_at[g]``.  Every float operation is the one, in the order, of
    _plainstep.c when ``shortcuts`` is off: the two engines give the very
    same doubles.
    """

    __slots__ = (
        # the world and the robot, fixed for the trial
        "groups", "cells", "grid_w", "inv_cell_cm", "grid_x0", "grid_y0", "slack",
        "points", "reach", "threshold", "rows", "motion", "arcs", "forward", "forward_step",
        "n_ticks", "shortcuts", "world_name", "start_pose", "motor_gains",
        # the pose and its clearance budgets
        "x", "y", "heading", "cos_h", "sin_h", "travel_cm", "turn_rad", "travel_at", "turn_at", "clearance",
        # the controller
        "left_drive", "left_hold", "right_drive", "right_hold", "state", "moved_since_sense", "stalled",
        # the counts and the speed-ups' bookkeeping
        "tick", "tail_cm", "path_cm", "collisions", "stalled_ticks", "state_ticks",
        "fixed_point_tick", "cycle_skipped_ticks", "next_progress", "jump_limiter", "decisions",
    )

    def __init__(
        self,
        world: MazeWorld,
        table: dict[SensorState, StateAction],
        start_pose: tuple[float, float, float],
        duration_s: float,
        motor_gains: tuple[float, float],
        shortcuts: bool,
    ) -> None:
        self.world_name = world.name
        self.start_pose, self.motor_gains = tuple(start_pose), tuple(motor_gains)
        groups = self.groups = _groups_for(world.cell_cm)
        self.cells, self.grid_w = world.cells, world.grid_w
        self.inv_cell_cm = 1.0 / world.cell_cm
        self.grid_x0, self.grid_y0 = world.grid_x0, world.grid_y0
        # With shortcuts off every budget comes out -inf, so every group is re-measured.
        self.slack = world.lookup_slack if shortcuts else math.inf
        self.points, self.reach, self.threshold = groups.points, groups.reach, groups.threshold
        self.shortcuts = shortcuts
        self.n_ticks = int(round(duration_s / rb.TICK_S))

        self.rows = rows = _rows(table)
        self.motion = motion = _motion_table(motor_gains)
        max_hold = max(max(row[1], row[3]) for row in rows)
        # arcs[drive code][k]: the body-frame displacement of holding that code for k ticks
        self.arcs = [[rb.arc_step(m[0], m[1], k * rb.TICK_S) for k in range(max_hold + 1)] for m in motion]
        self.forward = motion[rb.FWD * 3 + rb.FWD]
        self.forward_step = [self.forward[5] + self.forward[6] * self.reach[g] for g in _Groups.ALL]

        self.x, self.y, self.heading = start_pose
        self.cos_h, self.sin_h = math.cos(self.heading), math.sin(self.heading)
        self.travel_cm = self.turn_rad = 0.0
        n_groups = len(self.points)
        self.travel_at = [0.0] * n_groups
        self.turn_at = [0.0] * n_groups
        self.clearance = [-1.0] * n_groups  # start with every budget spent

        self.left_drive = self.right_drive = rb.FWD
        self.left_hold = self.right_hold = 0  # nothing held: the first tick senses
        self.state = 1
        self.moved_since_sense = True
        self.stalled = False

        self.tick = 0
        self.tail_cm = self.path_cm = 0.0
        self.collisions = self.stalled_ticks = 0
        self.state_ticks = [0] * 10
        self.fixed_point_tick = None
        self.cycle_skipped_ticks = 0
        self.next_progress = TICKS_PER_PROGRESS
        self.jump_limiter = 0  # the group that cut the last S1 jump attempt short
        # decision snapshots for cycle detection: key -> (tick, tail, path, collisions, stalled, state_ticks)
        self.decisions: dict | None = {} if shortcuts else None

    def run(self, progress: ProgressCallback | None, trace: list | None) -> MazeTrialResult:
        """Step to the end of the trial (or to a fixed point) and return its result."""
        reporting = progress is not None or trace is not None
        while self.tick < self.n_ticks:
            if self.left_hold == 0 or self.right_hold == 0:
                self._take_commands()
                if self.decisions is not None and self.state != 1 and self._skip_limit_cycle():
                    break
                if self.shortcuts and self._jump_free_driving():
                    if reporting:
                        self._report(progress, trace)
                    continue
            drive_code = self.left_drive * 3 + self.right_drive
            ticks = self._held_arc_ticks(drive_code)
            if ticks > 1:
                self._drive_held_arc(drive_code, ticks)
            elif not self._step_one_tick(self.motion[drive_code]) and self._stall():
                break  # frozen for good: _stall booked the rest of the trial
            self.left_hold -= ticks
            self.right_hold -= ticks
            self.tick += ticks
            self.state_ticks[self.state] += ticks
            if reporting:
                self._report(progress, trace)
        return self._result(progress)

    # -- sensing, against the clearance budgets

    def _group_min(self, group: int, xb: float, yb: float, cos_h: float, sin_h: float) -> float:
        """The least grid distance under a group's points with the body at (xb, yb) in grid units."""
        cells, width = self.cells, self.grid_w
        return min([cells[int(yb + sin_h * px + cos_h * py) * width + int(xb + cos_h * px - sin_h * py)] for px, py in self.points[group]])

    def _remaining(self, group: int) -> float:
        """What is left of a group's clearance budget (<= 0: it may touch something)."""
        return self.clearance[group] - (self.travel_cm - self.travel_at[group]) - (self.turn_rad - self.turn_at[group]) * self.reach[group]

    def _record(self, group: int, group_min: float) -> None:
        """A fresh budget for a group just measured at the current travel and turn."""
        self.travel_at[group], self.turn_at[group] = self.travel_cm, self.turn_rad
        self.clearance[group] = group_min - self.threshold[group] - self.slack

    def _measure(self, group: int, xb: float, yb: float) -> float:
        group_min = self._group_min(group, xb, yb, self.cos_h, self.sin_h)
        self._record(group, group_min)
        return group_min

    def _grid_xy(self, x: float, y: float) -> tuple[float, float]:
        return (x - self.grid_x0) * self.inv_cell_cm, (y - self.grid_y0) * self.inv_cell_cm

    def _bumper_pressed(self, group: int, xb: float, yb: float) -> bool:
        if self._remaining(group) > 0:
            return False
        return self._measure(group, xb, yb) < self.threshold[group]

    def _antenna_bend(self, side: int, xb: float, yb: float) -> int:
        """0 no contact, 1 bent to the robot's left (CCW), 2 to its right."""
        group = _Groups.ANTENNAS[side]
        if self._remaining(group) > 0:
            return 0
        cells, width, cos_h, sin_h = self.cells, self.grid_w, self.cos_h, self.sin_h
        points = self.points[group]
        values = [cells[int(yb + sin_h * px + cos_h * py) * width + int(xb + cos_h * px - sin_h * py)] for px, py in points]
        group_min = min(values)
        self._record(group, group_min)
        if group_min >= self.threshold[group]:
            return 0
        px, py = points[values.index(group_min)]
        ix, iy = int(xb + cos_h * px - sin_h * py), int(yb + sin_h * px + cos_h * py)
        normal_x = cells[iy * width + ix + 1] - cells[iy * width + ix - 1]  # contact normal ~ grad sdf
        normal_y = cells[(iy + 1) * width + ix] - cells[(iy - 1) * width + ix]
        ux, uy = self.groups.antenna_dir[side]
        wx, wy = cos_h * ux - sin_h * uy, sin_h * ux + cos_h * uy
        # torque of the wall force about the root, (p - root) x n, p - root || u
        return 1 if wx * normal_y - wy * normal_x >= 0 else 2

    def _sense(self) -> int:
        """The sensor state S1..S9 at the current pose."""
        xb, yb = self._grid_xy(self.x, self.y)
        centre = self._bumper_pressed(_Groups.BUMPER_CENTRE, xb, yb)
        bits = (centre or self._bumper_pressed(_Groups.BUMPER_LEFT, xb, yb)) | (
            centre or self._bumper_pressed(_Groups.BUMPER_RIGHT, xb, yb)
        ) << 1
        if _ANTENNAS_MATTER[bits]:
            left = self._antenna_bend(0, xb, yb)  # CCW bends the left antenna outwards
            right = self._antenna_bend(1, xb, yb)  # CCW bends the right antenna inwards
            bits |= (left == 2) << 2 | (left == 1) << 3 | (right == 1) << 4 | (right == 2) << 5
        return _CLASSIFY[bits]

    def _outline_in_reach(self, travel_cm: float, turn_rad: float) -> list[int]:
        """The outline groups whose budgets a pose at this travel and turn may have spent."""
        travel_at, turn_at, reach, clearance = self.travel_at, self.turn_at, self.reach, self.clearance
        return [g for g in _Groups.OUTLINE if (travel_cm - travel_at[g]) + (turn_rad - turn_at[g]) * reach[g] >= clearance[g]]

    # -- the controller

    def _take_commands(self) -> None:
        """Read the sensors; each motor whose hold has run out takes the state's command."""
        self.state = state = self._sense()
        self.moved_since_sense = False
        row = self.rows[state]
        if self.left_hold == 0:
            self.left_drive, self.left_hold = row[0], row[1]
        if self.right_hold == 0:
            self.right_drive, self.right_hold = row[2], row[3]

    def _skip_limit_cycle(self) -> bool:
        """Record a decision; on the same decision at the same pose (to float
        noise) repeat the cycle since as often as it fits.  True if that
        reaches the end of the trial.

        A limit cycle cannot consist of S1 decisions only (straight driving
        never returns to a pose), so the caller records the others only.
        """
        key = (
            round(self.x, 6), round(self.y, 6), round(self.heading, 8),
            self.left_drive, self.right_drive, self.left_hold, self.right_hold, self.state, self.stalled,
        )
        earlier = self.decisions.get(key)
        if earlier is None:
            self.decisions[key] = (self.tick, self.tail_cm, self.path_cm, self.collisions, self.stalled_ticks, self.state_ticks[:])
            return False
        then_tick, then_tail_cm, then_path_cm, then_collisions, then_stalled_ticks, then_state_ticks = earlier
        period = self.tick - then_tick
        repeats = (self.n_ticks - self.tick) // period
        self.tick += repeats * period
        self.tail_cm += repeats * (self.tail_cm - then_tail_cm)
        self.path_cm += repeats * (self.path_cm - then_path_cm)
        self.collisions += repeats * (self.collisions - then_collisions)
        self.stalled_ticks += repeats * (self.stalled_ticks - then_stalled_ticks)
        for state in range(10):
            self.state_ticks[state] += repeats * (self.state_ticks[state] - then_state_ticks[state])
        self.cycle_skipped_ticks = repeats * period
        self.decisions = None
        return self.tick >= self.n_ticks

    # -- motion

    def _jump_free_driving(self) -> bool:
        """In S1 with both motors forward for a tick, jump to the first tick at
        which anything could touch; False (nothing moved) if that is under 2 ticks away."""
        if not (
            self.state == 1
            and self.left_hold == 1
            and self.right_hold == 1
            and self.left_drive == rb.FWD
            and self.right_drive == rb.FWD
            and self._remaining(self.jump_limiter) >= 2 * self.forward_step[self.jump_limiter]
        ):
            return False
        ticks = self._free_driving_ticks()
        if ticks < 2:
            return False
        forward = self.forward
        self._move_along_arc(rb.arc_step(forward[0], forward[1], ticks * rb.TICK_S), ticks, forward)
        self.left_hold = self.right_hold = 0
        self.tick += ticks
        self.state_ticks[1] += ticks
        return True

    def _free_driving_ticks(self) -> int:
        """How many ticks of straight driving no group can touch anything in,
        at most to the end of the trial.  A group whose budget would stop it
        early is measured again first; the group that limits it is kept in
        ``jump_limiter``, to try first next time."""
        ticks = self.n_ticks - self.tick
        xb, yb = self._grid_xy(self.x, self.y)
        for group in _Groups.ALL:
            step = self.forward_step[group]
            remaining = self._remaining(group)
            if (
                remaining < _JUMP_REFRESH_TICKS * step
                and (
                    (self.travel_cm - self.travel_at[group]) + (self.turn_rad - self.turn_at[group]) * self.reach[group] >= _JUMP_REFRESH_USED_CM
                    or remaining < 2 * step
                )
                and (self.travel_at[group] != self.travel_cm or self.turn_at[group] != self.turn_rad)
            ):
                self._measure(group, xb, yb)
                remaining = self._remaining(group)
            group_ticks = int(remaining / step) if remaining > 0 else 0
            if group_ticks * step >= remaining:
                group_ticks -= 1
            if group_ticks < ticks:
                ticks = group_ticks
                self.jump_limiter = group
        return ticks

    def _held_arc_ticks(self, drive_code: int) -> int:
        """For how many ticks both commands can be held in one arc: until the
        first one runs out, if no outline group can reach an obstacle meanwhile, else 1."""
        ticks = min(self.left_hold, self.right_hold, self.n_ticks - self.tick)
        if ticks > 1:
            motion = self.motion[drive_code]
            if self._outline_in_reach(self.travel_cm + ticks * motion[5], self.turn_rad + ticks * motion[6]):
                return 1
            return ticks
        return 1

    def _drive_held_arc(self, drive_code: int, ticks: int) -> None:
        self._move_along_arc(self.arcs[drive_code][ticks], ticks, self.motion[drive_code])
        self.moved_since_sense = True

    def _move_along_arc(self, arc: tuple[float, float, float], ticks: int, motion: tuple[float, ...]) -> None:
        """Move by a body-frame arc (dx, dy, dheading) driven for ``ticks`` ticks of ``motion``."""
        dx, dy, dheading = arc
        cos_h, sin_h = self.cos_h, self.sin_h
        self.x += cos_h * dx - sin_h * dy
        self.y += sin_h * dx + cos_h * dy
        self.heading += dheading
        self.cos_h, self.sin_h = math.cos(self.heading), math.sin(self.heading)
        self.travel_cm += ticks * motion[5]
        self.turn_rad += ticks * motion[6]
        self.tail_cm += ticks * motion[0] * rb.TICK_S
        self.path_cm += ticks * motion[5]
        self.stalled = False

    def _step_one_tick(self, motion: tuple[float, ...]) -> bool:
        """One tick of ``motion``, refused whole (False, nothing moved) if an
        outline point would go into an obstacle."""
        speed, _, dx, dy, dheading, tick_travel_cm, tick_turn_rad = motion
        cos_h, sin_h = self.cos_h, self.sin_h
        x = self.x + cos_h * dx - sin_h * dy
        y = self.y + sin_h * dx + cos_h * dy
        heading = self.heading + dheading
        new_cos, new_sin = math.cos(heading), math.sin(heading)
        travel_cm, turn_rad = self.travel_cm + tick_travel_cm, self.turn_rad + tick_turn_rad
        xb, yb = self._grid_xy(x, y)
        measured = []
        for group in self._outline_in_reach(travel_cm, turn_rad):
            group_min = self._group_min(group, xb, yb, new_cos, new_sin)
            if group_min < 0.0:
                return False
            measured.append((group, group_min))
        self.x, self.y, self.heading, self.cos_h, self.sin_h = x, y, heading, new_cos, new_sin
        self.travel_cm, self.turn_rad = travel_cm, turn_rad
        for group, group_min in measured:
            self._record(group, group_min)
        self.tail_cm += speed * rb.TICK_S  # the tail wheel rolls with the longitudinal speed only
        self.path_cm += tick_travel_cm
        self.moved_since_sense = True
        self.stalled = False
        return True

    def _stall(self) -> bool:
        """Book a refused tick; True if the robot is frozen for good, with the
        rest of the trial booked as stalled."""
        if not self.stalled:
            self.collisions += 1
        self.stalled = True
        self.stalled_ticks += 1
        row = self.rows[self.state]
        if self.shortcuts and not self.moved_since_sense and self.left_drive == row[0] and self.right_drive == row[2]:
            # Same pose, same perception, same commands: frozen for good.
            self.fixed_point_tick = self.tick
            rest = self.n_ticks - self.tick
            self.state_ticks[self.state] += rest
            self.stalled_ticks += rest - 1
            self.tick = self.n_ticks
            return True
        return False

    # -- reporting

    def _report(self, progress: ProgressCallback | None, trace: list | None) -> None:
        if trace is not None:
            trace.append((self.tick, self.x, self.y, self.heading, self.state))
        if progress is not None and self.tick >= self.next_progress:
            progress(self.tick * rb.TICK_S, rb.rotation_count(self.tail_cm))
            self.next_progress = (self.tick // TICKS_PER_PROGRESS + 1) * TICKS_PER_PROGRESS

    def _result(self, progress: ProgressCallback | None) -> MazeTrialResult:
        count = rb.rotation_count(self.tail_cm)
        if progress is not None and self.next_progress - TICKS_PER_PROGRESS < self.n_ticks:
            progress(self.n_ticks * rb.TICK_S, count)
        dt = rb.TICK_S
        return MazeTrialResult(
            genome=None,
            seed=None,
            rotation_count=count,
            sim_seconds=self.n_ticks * dt,
            distance_m=count * rb.CM_PER_COUNT / 100.0,
            path_m=self.path_cm / 100.0,
            collisions=self.collisions,
            stalled_seconds=self.stalled_ticks * dt,
            start_pose=self.start_pose,
            end_pose=(self.x, self.y, self.heading),
            motor_gains=self.motor_gains,
            state_ticks={f"S{i}": self.state_ticks[i] for i in range(1, 10)},
            fixed_point_at_s=None if self.fixed_point_tick is None else self.fixed_point_tick * dt,
            cycle_skipped_s=self.cycle_skipped_ticks * dt,
            world=self.world_name,
        )


def _rows(table: dict[SensorState, StateAction]) -> list[tuple[int, int, int, int]]:
    """rows[state] = (left drive, left hold ticks, right drive, right hold ticks);
    a 0 ms delay lasts one tick, S1 and unlisted states drive forward."""
    rows: list[tuple[int, int, int, int]] = [(rb.FWD, 1, rb.FWD, 1)] * 10
    for st, row in table.items():
        rows[int(st)] = (
            rb.DRIVE_CODE[row.left.direction],
            max(1, row.left.delay_ms // 10),
            rb.DRIVE_CODE[row.right.direction],
            max(1, row.right.delay_ms // 10),
        )
    return rows


def _motion_table(motor_gains: tuple[float, float]) -> list[tuple[float, ...]]:
    """motion[dl*3+dr] = (v, omega, dx, dy, dtheta per tick, |v| dt, |omega| dt)."""
    motion = []
    for dl_ in (rb.FWD, rb.REV, rb.FLT):
        for dr_ in (rb.FWD, rb.REV, rb.FLT):
            v, om = rb.body_twist(*rb.side_speeds(dl_, dr_, *motor_gains))
            mdx, mdy, mdth = rb.arc_step(v, om, rb.TICK_S)
            motion.append((v, om, mdx, mdy, mdth, abs(v) * rb.TICK_S, abs(om) * rb.TICK_S))
    return motion


# State vector layout shared with _plainstep.c (see its header comment).
_ST_X, _ST_Y, _ST_TH, _ST_TAIL, _ST_PATH, _ST_COLLISIONS, _ST_STALLED_TICKS, _ST_TICK = range(8)
_ST_TL, _ST_TR, _ST_DL, _ST_DR, _ST_STATE, _ST_STALLED, _ST_STATE_TICKS = range(8, 15)


def _world_tables(world: MazeWorld) -> tuple[bytes, bytes, list[int], list[float]]:
    """The world's grid and the robot's sample points as C buffers, built once per world.

    Keyed on the grid itself, so a world whose grid is replaced afterwards
    gets fresh buffers instead of silently stepping in the old one.
    """
    key = (len(world.cells), world.grid_w, world.grid_h, world.grid_x0, world.grid_y0, world.cell_cm)
    cached_cells, cached_key, cached = getattr(world, "_plainstep_tables", (None, None, None))
    if cached_cells is not world.cells or cached_key != key:
        groups = _groups_for(world.cell_cm)
        offsets = [0]
        flat: list[float] = []
        for pts in groups.points:
            for px, py in pts:
                flat += (px, py)
            offsets.append(offsets[-1] + len(pts))
        ants = [coord for u in groups.antenna_dir for coord in u]
        cached = (
            array("d", world.cells).tobytes(),
            array("d", flat).tobytes(),
            offsets,
            [world.grid_x0, world.grid_y0, 1.0 / world.cell_cm, rb.TICK_S, *groups.threshold, *ants],
        )
        world._plainstep_tables = (world.cells, key, cached)
    return cached


def _step_tables(
    world: MazeWorld, table: dict[SensorState, StateAction], motor_gains: tuple[float, float]
) -> tuple[bytes, bytes, array, array]:
    """(cells, points, ints, reals): every input of _plainstep.run but the state."""
    cells, points, offsets, reals_head = _world_tables(world)
    rows = [code for row in _rows(table) for code in row]
    ints = array("i", [*offsets, *rows, *_CLASSIFY, *map(int, _ANTENNAS_MATTER), world.grid_w, world.grid_h])
    reals = array("d", [*reals_head, *(m for row in _motion_table(motor_gains) for m in row)])
    return cells, points, ints, reals


def _initial_state(start_pose: tuple[float, float, float]) -> array:
    """The state the Python loop starts from: at the pose, nothing held (so the
    first tick senses), both motors forward, state S1, not stalled, no ticks."""
    x, y, th = start_pose
    return array("d", [x, y, th, 0.0, 0.0, 0, 0, 0, 0, 0, rb.FWD, rb.FWD, 1, 0] + [0] * 10)


def _sampled_path(start_pose: tuple[float, float, float], steps: list, n_ticks: int) -> list[tuple[float, float, float, float]]:
    """(seconds, x, y, heading) every PATH_EVERY_TICKS from a trace: the last pose reached by each sample's tick."""
    out, pose, i = [], tuple(start_pose), 0
    for tick in range(0, n_ticks + 1, PATH_EVERY_TICKS):
        while i < len(steps) and steps[i][0] <= tick:
            pose = steps[i][1:4]
            i += 1
        out.append((tick * rb.TICK_S, *pose))
    return out


def _compiled_plain_run(
    world: MazeWorld,
    table: dict[SensorState, StateAction],
    start_pose: tuple[float, float, float],
    duration_s: float,
    motor_gains: tuple[float, float],
    progress: ProgressCallback | None,
    check_start: bool,
    path: list | None = None,
) -> MazeTrialResult:
    """run_controller's plain loop in C; progress is reported between 1 s chunks (the path sampled between smaller ones)."""
    if check_start:
        _check_start_pose(world, _groups_for(world.cell_cm), start_pose)
    cells, points, ints, reals = _step_tables(world, table, motor_gains)
    st = _initial_state(start_pose)
    n_ticks = int(round(duration_s / rb.TICK_S))
    if progress is None and path is None:
        _plainstep.run(cells, points, ints, reals, st, n_ticks)
    else:
        # The C loop runs to a given tick and stops; run in chunks gives the very same steps.
        chunk = PATH_EVERY_TICKS if path is not None else TICKS_PER_PROGRESS
        if path is not None:
            path.append((0.0, *start_pose))
        for until in range(chunk, n_ticks + chunk, chunk):
            _plainstep.run(cells, points, ints, reals, st, min(until, n_ticks))
            if path is not None:
                path.append((min(until, n_ticks) * rb.TICK_S, st[_ST_X], st[_ST_Y], st[_ST_TH]))
            if progress is not None and (until % TICKS_PER_PROGRESS == 0 or until >= n_ticks):
                progress(st[_ST_TICK] * rb.TICK_S, rb.rotation_count(st[_ST_TAIL]))
    count = rb.rotation_count(st[_ST_TAIL])
    state_ticks = st[_ST_STATE_TICKS:]
    return MazeTrialResult(
        genome=None,
        seed=None,
        rotation_count=count,
        sim_seconds=n_ticks * rb.TICK_S,
        distance_m=count * rb.CM_PER_COUNT / 100.0,
        path_m=st[_ST_PATH] / 100.0,
        collisions=int(st[_ST_COLLISIONS]),
        stalled_seconds=int(st[_ST_STALLED_TICKS]) * rb.TICK_S,
        start_pose=tuple(start_pose),
        end_pose=(st[_ST_X], st[_ST_Y], st[_ST_TH]),
        motor_gains=tuple(motor_gains),
        state_ticks={f"S{i}": int(state_ticks[i]) for i in range(1, 10)},
        world=world.name,
    )


def perceive(world: MazeWorld, pose: tuple[float, float, float]) -> SensorState:
    """The sensor state the robot reads standing at ``pose``: one tick of the
    real control loop, so it exercises exactly the simulator's sensing."""
    table = {state: DEFAULT_ACTION for state in SensorState}
    ticks = run_controller(world, table, pose, duration_s=rb.TICK_S, check_start=False).state_ticks
    return SensorState(int(next(k for k, v in ticks.items() if v)[1:]))


def trial_conditions(world: MazeWorld, seed: int) -> tuple[tuple[float, float, float], tuple[float, float]]:
    """Start pose and motor gains of a trial, drawn from its integer seed."""
    rng = random.Random(seed)
    pose = random_start_pose(world, rng)
    gains = (
        1.0 + rng.uniform(-MOTOR_GAIN_SPREAD, MOTOR_GAIN_SPREAD),
        1.0 + rng.uniform(-MOTOR_GAIN_SPREAD, MOTOR_GAIN_SPREAD),
    )
    return pose, gains


def simulate_trial(
    genome: str,
    seed: int,
    duration_s: float = 50.0,
    world: MazeWorld | None = None,
    progress: ProgressCallback | None = None,
    engine: str = "auto",
    motor_scale: float = 1.0,
    start_pose: tuple[float, float, float] | None = None,
    path: list | None = None,
) -> MazeTrialResult:
    """One trial of ``genome`` (64-bit rcx-wallfollower string); the fitness is
    ``result.rotation_count``.  ``engine`` and ``path`` as for run_controller.

    ``motor_scale`` multiplies both motors' speed: a particular robot's
    wheels, or a sagging battery (sim_fallback/maze/drift.py).  At 1.0 the
    trial is exactly the undrifted one.

    ``start_pose`` None places the robot at the random pose drawn from
    ``seed`` (an ideal operator's fresh placement); a pose continues from
    there, as a real robot continues from where its last trial left it
    (the seed still draws the motor gains).
    """
    world = world if world is not None else default_maze()
    table = controller_table(genome)
    pose, gains = trial_conditions(world, seed)
    if motor_scale != 1.0:
        if not 0.05 <= motor_scale <= 2.0:
            raise ValueError("motor_scale must be in [0.05, 2]")
        gains = (gains[0] * motor_scale, gains[1] * motor_scale)
    if start_pose is not None:
        pose = start_pose
    result = run_controller(world, table, pose, duration_s, gains, progress, engine=engine, check_start=start_pose is None, path=path)
    result.genome = genome
    result.seed = seed
    return result


def mean_rotation_count(genome: str, seeds: Iterable[int], duration_s: float = 50.0, world: MazeWorld | None = None) -> float:
    """Mean count over several start poses: what a genome is really worth.

    One trial is dominated by where the robot starts (it gets stuck or it
    does not), so a reported best is judged by this mean, never by its luckiest trial.
    """
    counts = [simulate_trial(genome, seed=seed, duration_s=duration_s, world=world).rotation_count for seed in seeds]
    if not counts:
        raise ValueError("need at least one start-pose seed")
    return sum(counts) / len(counts)


@dataclass(frozen=True)
class WalkPlan:
    """The numbers of the start-pose random walk, as firmware/rcx/bridge.nqc defines them (in timer units)."""

    unit_ticks: int  # control ticks per timer unit (100 ms / 10 ms)
    move_units: tuple[int, int]  # a move lasts this many units, uniform, inclusive
    clear_move_units: int  # each back-off move once the time is up
    clear_max_units: int  # at most this long backing off


def _constant_table(action: tuple) -> dict[SensorState, StateAction]:
    left, right = action
    return {state: StateAction(state, MotorCommand(left, 0), MotorCommand(right, 0)) for state in SensorState}


_WALK_TABLES = [_constant_table(action) for action in WALK_ACTIONS]
_STRAIGHT_MOVES = tuple(i for i, (left, right) in enumerate(WALK_ACTIONS) if left == right)


def random_walk(
    world: MazeWorld,
    start_pose: tuple[float, float, float],
    seconds: float,
    rng: random.Random,
    plan: WalkPlan,
    motor_gains: tuple[float, float] = (1.0, 1.0),
) -> tuple[tuple[float, float, float], int, float]:
    """The NQC bridge's random walk (bridge.nqc, random_walk()) from ``start_pose``; returns (end pose, moves driven, seconds driven).

    The same algorithm as the brick's, with its numbers (``plan``), but not its
    random draws: each move is one of WALK_ACTIONS, equally likely, for a
    whole number of timer units; a straight move whose tail wheel stops
    turning for a unit ends, and the next move is another action; once the
    time is up, while a touch switch is pressed, the robot turns or backs
    off (never forward) for ``clear_move_units`` at a time, up to ``clear_max_units``.
    """
    unit_s = plan.unit_ticks * rb.TICK_S
    total = round(seconds / unit_s)

    def drive(pose, action: int, units: int):
        return run_controller(world, _WALK_TABLES[action], pose, units * unit_s, motor_gains, check_start=False)

    pose, done, moves, stuck = start_pose, 0, 0, None
    while done < total:
        action = rng.randrange(len(WALK_ACTIONS))
        if action == stuck:
            action = (action + 1 + rng.randrange(len(WALK_ACTIONS) - 1)) % len(WALK_ACTIONS)
        stuck = None
        moves += 1
        for _ in range(min(rng.randint(*plan.move_units), total - done)):
            step = drive(pose, action, 1)
            pose, done = step.end_pose, done + 1
            if action in _STRAIGHT_MOVES and step.rotation_count == 0:
                stuck = action
                break
    backed = 0
    while perceive(world, pose) != SensorState.NO_CONTACT and backed < plan.clear_max_units:
        pose = drive(pose, 1 + rng.randrange(len(WALK_ACTIONS) - 1), plan.clear_move_units).end_pose
        backed, moves = backed + plan.clear_move_units, moves + 1
    return pose, moves, (done + backed) * unit_s
