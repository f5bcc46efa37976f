"""A steppable maze robot: one 10 ms tick at a time, driven from outside.

``run_controller`` (sim.py) owns its control loop.  Hardware stand-ins such as
the RCX emulator (sim_fallback/rcx) need the opposite: something else decides
the motor commands every tick and reads the six touch switches and the tail
wheel.  ``MazeRobot`` is that body.  It uses the very same geometry and drive
model as sim.py (robot.py's side_speeds / body_twist / arc_step, sim.py's
sample-point groups and contact rules) and steps exactly as
``run_controller(..., shortcuts=False)`` does: a tick whose motion would put an
outline point into a wall is refused whole, and the tail wheel accumulates
``v * dt`` per executed tick.  Driven with the commands a controller table
gives, it reproduces that plain run bit for bit (tests/test_rcx_emulator.py).

Two drive states go beyond the seed's forward/reverse/float:

* ``BRAKE`` (the RCX's ``Off``): the side is held still.  A braked side is not
  dragged by the other one, so "left forward, right braked" pivots about the
  right track.
* ``power`` (RCX power level 0-7) scales a driven side's speed by
  (power + 1) / 8, so full power 7 is the seed's speed.  Real LEGO motors are
  not linear in the power level; this is an approximation, and the bridge
  drives at full power anyway.
"""

from __future__ import annotations

import math

from robot_kinds.rcx_wallfollower import TouchReadings

from . import robot as rb
from .sim import _Groups, _groups_for, trial_conditions
from .world import MazeWorld

FWD, REV, FLT = rb.FWD, rb.REV, rb.FLT
BRAKE = 3
FULL_POWER = 7


class MazeRobot:
    """The tactile robot in a world, at a pose, advanced tick by tick."""

    def __init__(
        self,
        world: MazeWorld,
        pose: tuple[float, float, float],
        motor_gains: tuple[float, float] = (1.0, 1.0),
    ) -> None:
        self.world = world
        self.motor_gains = motor_gains
        self._groups = _groups_for(world.cell_cm)
        self._cells, self._w = world.cells, world.grid_w
        self._ih = 1.0 / world.cell_cm
        self._motion: dict[tuple[int, int, int, int], tuple[float, float, float, float, float]] = {}
        self.x, self.y, self.heading = pose
        self.tail_cm = 0.0  # signed travel of the tail wheel
        self.path_cm = 0.0
        self.ticks = 0
        self.stalled = False
        self.collisions = 0
        self._touch: TouchReadings | None = None

    @classmethod
    def for_trial(cls, world: MazeWorld, seed: int) -> "MazeRobot":
        """Placed as ``simulate_trial(genome, seed)`` places it: same start pose, same motor gains."""
        pose, gains = trial_conditions(world, seed)
        return cls(world, pose, gains)

    @property
    def pose(self) -> tuple[float, float, float]:
        return self.x, self.y, self.heading

    def place(self, pose: tuple[float, float, float]) -> None:
        """Lifted and put down at ``pose`` (an operator's hands): no contact carried over; the tail wheel did not roll."""
        self.x, self.y, self.heading = (float(v) for v in pose)
        self.stalled, self._touch = False, None

    # -- drive ---------------------------------------------------------------
    def _twist(self, left: int, right: int, pl: int, pr: int) -> tuple[float, float, float, float, float]:
        key = (left, right, pl, pr)
        cached = self._motion.get(key)
        if cached is not None:
            return cached
        gl, gr = self.motor_gains
        if pl != FULL_POWER:
            gl *= (pl + 1) / 8
        if pr != FULL_POWER:
            gr *= (pr + 1) / 8
        if BRAKE in (left, right):
            vl = 0.0 if left in (BRAKE, FLT) else rb.WHEEL_SPEED_CM_S * gl * (1.0 if left == FWD else -1.0)
            vr = 0.0 if right in (BRAKE, FLT) else rb.WHEEL_SPEED_CM_S * gr * (1.0 if right == FWD else -1.0)
        else:
            vl, vr = rb.side_speeds(left, right, gl, gr)
        v, om = rb.body_twist(vl, vr)
        dx, dy, dth = rb.arc_step(v, om, rb.TICK_S)
        self._motion[key] = cached = (v, om, dx, dy, dth)
        return cached

    def _group_min(self, g: int, x: float, y: float, c: float, s: float) -> float:
        cells, w = self._cells, self._w
        xb, yb = (x - self.world.grid_x0) * self._ih, (y - self.world.grid_y0) * self._ih
        return min([cells[int(yb + s * px + c * py) * w + int(xb + c * px - s * py)] for px, py in self._groups.points[g]])

    def step(self, left: int, right: int, left_power: int = FULL_POWER, right_power: int = FULL_POWER) -> bool:
        """Advance one 10 ms tick with drive codes FWD/REV/FLT/BRAKE per side;
        returns False if the motion was refused (stalled against a wall)."""
        self.ticks += 1
        v, om, mdx, mdy, mdth = self._twist(left, right, left_power, right_power)
        if v == 0.0 and om == 0.0:
            return True
        c, s = math.cos(self.heading), math.sin(self.heading)
        nx = self.x + c * mdx - s * mdy
        ny = self.y + s * mdx + c * mdy
        nth = self.heading + mdth
        nc, ns = math.cos(nth), math.sin(nth)
        for g in _Groups.OUTLINE:
            if self._group_min(g, nx, ny, nc, ns) < 0.0:
                if not self.stalled:
                    self.collisions += 1
                self.stalled = True
                return False
        self.x, self.y, self.heading = nx, ny, nth
        self.tail_cm += v * rb.TICK_S  # the tail wheel rolls with the longitudinal speed only
        self.path_cm += abs(v) * rb.TICK_S
        self.stalled = False
        self._touch = None
        return True

    # -- sensing -------------------------------------------------------------
    def _antenna_bend(self, k: int, c: float, s: float) -> int:
        """0 no contact, 1 bent to the robot's left (CCW), 2 to its right (as sim.py)."""
        G = self._groups
        g = _Groups.ANTENNAS[k]
        cells, w = self._cells, self._w
        xb, yb = (self.x - self.world.grid_x0) * self._ih, (self.y - self.world.grid_y0) * self._ih
        pts = G.points[g]
        vals = [cells[int(yb + s * px + c * py) * w + int(xb + c * px - s * py)] for px, py in pts]
        m = min(vals)
        if m >= G.threshold[g]:
            return 0
        px, py = pts[vals.index(m)]
        ix, iy = int(xb + c * px - s * py), int(yb + s * px + c * py)
        ngx = cells[iy * w + ix + 1] - cells[iy * w + ix - 1]
        ngy = cells[(iy + 1) * w + ix] - cells[(iy - 1) * w + ix]
        ux, uy = G.antenna_dir[k]
        wx, wy = c * ux - s * uy, s * ux + c * uy
        return 1 if wx * ngy - wy * ngx >= 0 else 2

    def touch(self) -> TouchReadings:
        """The six touch switches at the current pose (cached until the robot moves)."""
        if self._touch is not None:
            return self._touch
        G = self._groups
        c, s = math.cos(self.heading), math.sin(self.heading)
        thr = G.threshold

        def pressed(g: int) -> bool:
            return self._group_min(g, self.x, self.y, c, s) < thr[g]

        centre = pressed(_Groups.BUMPER_CENTRE)
        left = self._antenna_bend(0, c, s)  # CCW bends the left antenna outwards
        right = self._antenna_bend(1, c, s)  # CCW bends the right antenna inwards
        self._touch = TouchReadings(
            bumper_left=centre or pressed(_Groups.BUMPER_LEFT),
            bumper_right=centre or pressed(_Groups.BUMPER_RIGHT),
            left_antenna_in=left == 2,
            left_antenna_out=left == 1,
            right_antenna_in=right == 1,
            right_antenna_out=right == 2,
        )
        return self._touch

    def rotation_count(self) -> int:
        """The maze simulator's reading of the tail wheel (5.9 mm a count)."""
        return rb.rotation_count(self.tail_cm)
