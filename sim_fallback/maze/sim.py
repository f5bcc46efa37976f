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
    doubles the Python plain loop gives; "python" runs the loop below;
    "auto" (the default) takes the compiled one when it is built and no
    trace is asked for.  Rotation counts, collisions and state ticks are the
    same whichever runs.
    """
    if engine not in ("auto", "compiled", "python"):
        raise ValueError(f"engine must be 'auto', 'compiled' or 'python', not {engine!r}")
    if engine == "compiled" and _plainstep is None:
        raise RuntimeError("the compiled maze stepper (sim_fallback.maze._plainstep) is not built; reinstall with a C compiler")
    if engine == "compiled" or (engine == "auto" and _plainstep is not None and trace is None):
        if trace is not None:
            raise ValueError("the compiled engine keeps no trace; use engine='python'")
        return _compiled_plain_run(world, table, start_pose, duration_s, motor_gains, progress, check_start, path)
    if path is not None:  # the Python loop: sampled from its trace, stepped plainly so every tick is in it (jumps would skip poses)
        steps: list = []
        result = run_controller(world, table, start_pose, duration_s, motor_gains, progress, steps, check_start, False, "python")
        if trace is not None:
            trace.extend(steps)
        path.extend(_sampled_path(start_pose, steps, int(round(duration_s / rb.TICK_S))))
        return result
    G = _groups_for(world.cell_cm)
    cells, W = world.cells, world.grid_w
    ih = 1.0 / world.cell_cm
    gx0, gy0 = world.grid_x0, world.grid_y0
    # With shortcuts off every budget comes out -inf, so every group is re-measured.
    slack = world.lookup_slack if shortcuts else math.inf
    points, reach, thr = G.points, G.reach, G.threshold
    dt = rb.TICK_S

    rows = _rows(table)
    motion = _motion_table(motor_gains)
    max_hold = max(max(r[1], r[3]) for r in rows)
    arcs = [[rb.arc_step(m[0], m[1], k * dt) for k in range(max_hold + 1)] for m in motion]

    x, y, th = start_pose
    c, s = math.cos(th), math.sin(th)
    lin = ang = 0.0  # accumulated bounds on translation and rotation
    n_groups = len(points)
    lin0 = [0.0] * n_groups
    ang0 = [0.0] * n_groups
    clear = [-1.0] * n_groups  # start with every budget spent

    def group_min(g: int, xb: float, yb: float, c: float, s: float) -> float:
        return min([cells[int(yb + s * px + c * py) * W + int(xb + c * px - s * py)] for px, py in points[g]])

    def remaining(g: int) -> float:
        return clear[g] - (lin - lin0[g]) - (ang - ang0[g]) * reach[g]

    def refresh(g: int, xb: float, yb: float) -> float:
        m = group_min(g, xb, yb, c, s)
        lin0[g], ang0[g], clear[g] = lin, ang, m - thr[g] - slack
        return m

    def antenna_bend(k: int, xb: float, yb: float) -> int:
        """0 no contact, 1 bent to the robot's left (CCW), 2 to its right."""
        g = G.ANTENNAS[k]
        if clear[g] - (lin - lin0[g]) - (ang - ang0[g]) * reach[g] > 0:
            return 0
        pts = points[g]
        vals = [cells[int(yb + s * px + c * py) * W + int(xb + c * px - s * py)] for px, py in pts]
        m = min(vals)
        lin0[g], ang0[g], clear[g] = lin, ang, m - thr[g] - slack
        if m >= thr[g]:
            return 0
        px, py = pts[vals.index(m)]
        ix, iy = int(xb + c * px - s * py), int(yb + s * px + c * py)
        ngx = cells[iy * W + ix + 1] - cells[iy * W + ix - 1]  # contact normal ~ grad sdf
        ngy = cells[(iy + 1) * W + ix] - cells[(iy - 1) * W + ix]
        ux, uy = G.antenna_dir[k]
        wx, wy = c * ux - s * uy, s * ux + c * uy
        # torque of the wall force about the root, (p - root) x n, p - root || u
        return 1 if wx * ngy - wy * ngx >= 0 else 2

    def bumper_pressed(g: int, xb: float, yb: float) -> bool:
        if clear[g] - (lin - lin0[g]) - (ang - ang0[g]) * reach[g] > 0:
            return False
        return refresh(g, xb, yb) < thr[g]

    def sense() -> int:
        xb, yb = (x - gx0) * ih, (y - gy0) * ih
        centre = bumper_pressed(G.BUMPER_CENTRE, xb, yb)
        bits = (centre or bumper_pressed(G.BUMPER_LEFT, xb, yb)) | (centre or bumper_pressed(G.BUMPER_RIGHT, xb, yb)) << 1
        if _ANTENNAS_MATTER[bits]:
            left = antenna_bend(0, xb, yb)  # CCW bends the left antenna outwards
            right = antenna_bend(1, xb, yb)  # CCW bends the right antenna inwards
            bits |= (left == 2) << 2 | (left == 1) << 3 | (right == 1) << 4 | (right == 2) << 5
        return _CLASSIFY[bits]

    if check_start:
        _check_start_pose(world, G, start_pose)

    n_ticks = int(round(duration_s / dt))
    tick = 0
    tl = tr = 0
    dl = dr = rb.FWD
    state = 1
    moved_since_sense = True
    stalled = False
    tail_cm = path_cm = 0.0
    collisions = stalled_ticks = 0
    fixed_point_tick = None
    cycle_skipped_ticks = 0
    state_ticks = [0] * 10
    next_progress = TICKS_PER_PROGRESS
    ff = motion[rb.FWD * 3 + rb.FWD]
    ff_step = [ff[5] + ff[6] * reach[g] for g in G.ALL]
    jump_limiter = 0  # the group that cut the last S1 jump attempt short
    # decision snapshots for cycle detection: key -> (tick, tail, path, collisions, stalled, state_ticks)
    seen: dict | None = {} if shortcuts else None

    while tick < n_ticks:
        if tl == 0 or tr == 0:
            state = sense()
            moved_since_sense = False
            row = rows[state]
            if tl == 0:
                dl, tl = row[0], row[1]
            if tr == 0:
                dr, tr = row[2], row[3]
            # A limit cycle cannot consist of S1 decisions only (straight driving
            # never returns to a pose), so recording the others is enough.
            if seen is not None and state != 1:
                key = (round(x, 6), round(y, 6), round(th, 8), dl, dr, tl, tr, state, stalled)
                prev = seen.get(key)
                if prev is None:
                    seen[key] = (tick, tail_cm, path_cm, collisions, stalled_ticks, state_ticks[:])
                else:
                    # The same decision at the same pose (to float noise): a limit
                    # cycle.  Repeat it as often as it fits, then finish normally.
                    period = tick - prev[0]
                    reps = (n_ticks - tick) // period
                    tick += reps * period
                    tail_cm += reps * (tail_cm - prev[1])
                    path_cm += reps * (path_cm - prev[2])
                    collisions += reps * (collisions - prev[3])
                    stalled_ticks += reps * (stalled_ticks - prev[4])
                    for i in range(10):
                        state_ticks[i] += reps * (state_ticks[i] - prev[5][i])
                    cycle_skipped_ticks = reps * period
                    seen = None
                    if tick >= n_ticks:
                        break
            if (
                shortcuts
                and state == 1
                and tl == 1
                and tr == 1
                and dl == rb.FWD
                and dr == rb.FWD
                and remaining(jump_limiter) >= 2 * ff_step[jump_limiter]
            ):
                # Free driving: jump to the first tick at which anything could touch.
                n = n_ticks - tick
                xb, yb = (x - gx0) * ih, (y - gy0) * ih
                for g in G.ALL:
                    step = ff_step[g]
                    rem = remaining(g)
                    if (
                        rem < _JUMP_REFRESH_TICKS * step
                        and ((lin - lin0[g]) + (ang - ang0[g]) * reach[g] >= _JUMP_REFRESH_USED_CM or rem < 2 * step)
                        and (lin0[g] != lin or ang0[g] != ang)
                    ):
                        refresh(g, xb, yb)
                        rem = remaining(g)
                    k = int(rem / step) if rem > 0 else 0
                    if k * step >= rem:
                        k -= 1
                    if k < n:
                        n = k
                        jump_limiter = g
                if n >= 2:
                    jdx, jdy, jdth = rb.arc_step(ff[0], ff[1], n * dt)
                    x += c * jdx - s * jdy
                    y += s * jdx + c * jdy
                    th += jdth
                    c, s = math.cos(th), math.sin(th)
                    lin += n * ff[5]
                    ang += n * ff[6]
                    tail_cm += n * ff[0] * dt
                    path_cm += n * ff[5]
                    stalled = False
                    tl = tr = 0
                    tick += n
                    state_ticks[1] += n
                    if trace is not None:
                        trace.append((tick, x, y, th, 1))
                    if progress is not None and tick >= next_progress:
                        progress(tick * dt, rb.rotation_count(tail_cm))
                        next_progress = (tick // TICKS_PER_PROGRESS + 1) * TICKS_PER_PROGRESS
                    continue

        code = dl * 3 + dr
        v, om, mdx, mdy, mdth, mlin, mang = motion[code]
        # Hold both commands until the first one runs out, in one arc if no
        # outline group can reach an obstacle meanwhile.
        k = min(tl, tr, n_ticks - tick)
        if k > 1:
            klin, kang = lin + k * mlin, ang + k * mang
            for g in G.OUTLINE:
                if (klin - lin0[g]) + (kang - ang0[g]) * reach[g] >= clear[g]:
                    k = 1
                    break
        if k > 1:
            mdx, mdy, mdth = arcs[code][k]
            x += c * mdx - s * mdy
            y += s * mdx + c * mdy
            th += mdth
            c, s = math.cos(th), math.sin(th)
            lin, ang = klin, kang
            tail_cm += k * v * dt
            path_cm += k * mlin
            moved_since_sense = True
            stalled = False
        else:
            k = 1
            nx = x + c * mdx - s * mdy
            ny = y + s * mdx + c * mdy
            nth = th + mdth
            nc, ns = math.cos(nth), math.sin(nth)
            nlin, nang = lin + mlin, ang + mang
            blocked = False
            checked = []
            xb, yb = (nx - gx0) * ih, (ny - gy0) * ih
            for g in G.OUTLINE:
                if (nlin - lin0[g]) + (nang - ang0[g]) * reach[g] < clear[g]:
                    continue
                m = group_min(g, xb, yb, nc, ns)
                if m < 0.0:
                    blocked = True
                    break
                checked.append((g, m))
            if not blocked:
                x, y, th, c, s, lin, ang = nx, ny, nth, nc, ns, nlin, nang
                for g, m in checked:
                    lin0[g], ang0[g], clear[g] = lin, ang, m - thr[g] - slack
                tail_cm += v * dt  # the tail wheel rolls with the longitudinal speed only
                path_cm += mlin
                moved_since_sense = True
                stalled = False
            else:
                if not stalled:
                    collisions += 1
                stalled = True
                stalled_ticks += 1
                row = rows[state]
                if shortcuts and not moved_since_sense and dl == row[0] and dr == row[2]:
                    # Same pose, same perception, same commands: frozen for good.
                    fixed_point_tick = tick
                    rest = n_ticks - tick
                    state_ticks[state] += rest
                    stalled_ticks += rest - 1
                    tick = n_ticks
                    break
        tl -= k
        tr -= k
        tick += k
        state_ticks[state] += k
        if trace is not None:
            trace.append((tick, x, y, th, state))
        if progress is not None and tick >= next_progress:
            progress(tick * dt, rb.rotation_count(tail_cm))
            next_progress = (tick // TICKS_PER_PROGRESS + 1) * TICKS_PER_PROGRESS

    count = rb.rotation_count(tail_cm)
    if progress is not None and next_progress - TICKS_PER_PROGRESS < n_ticks:
        progress(n_ticks * dt, count)
    return MazeTrialResult(
        genome=None,
        seed=None,
        rotation_count=count,
        sim_seconds=n_ticks * dt,
        distance_m=count * rb.CM_PER_COUNT / 100.0,
        path_m=path_cm / 100.0,
        collisions=collisions,
        stalled_seconds=stalled_ticks * dt,
        start_pose=tuple(start_pose),
        end_pose=(x, y, th),
        motor_gains=tuple(motor_gains),
        state_ticks={f"S{i}": state_ticks[i] for i in range(1, 10)},
        fixed_point_at_s=None if fixed_point_tick is None else fixed_point_tick * dt,
        cycle_skipped_s=cycle_skipped_ticks * dt,
        world=world.name,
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
