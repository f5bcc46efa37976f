"""Body, sensors and drive of the simulated tactile RCX robot (seed section 4).

Robot frame: origin at the body centre (the centre of rotation of the
skid-steered four-wheel base), x forwards, y to the left, centimetres.

Body: a 15 x 12 cm rectangle.  Its outline is sampled every 0.75 cm; those
points must never enter a wall or can (grid value >= 0).  The front face is
the bumper plate: the left bumper covers y > 2 cm, the centre bumper
|y| <= 2 cm, the right bumper y < -2 cm (seed Fig. 1; left -> ``bumper_left``,
right -> ``bumper_right``, centre -> both, as in TouchReadings).  A bumper is
pressed when one of its points reads less than ``BUMPER_TRIGGER_CM`` = 0.5 cm
on the distance grid (a true gap of 0.5-0.85 cm: the plate's spring travel).
A forward step that is blocked therefore always leaves a bumper pressed: one
tick moves no outline point by more than 0.13 cm and the grid under-reports by
at most 0.35 cm.

Antennas: flexible whiskers, 14 cm long, rooted at (6, +-4.5) and splayed 25
degrees outwards, so the tips are 11 cm ahead of the bumper and 3.9 cm beside
the body.  They are sensing probes only: they bend instead of stopping the
robot.  A whisker is "in contact" when its undeflected line reaches 2-5 mm
into an obstacle (grid value < ``ANTENNA_TRIGGER_CM`` = -0.5 cm); the
touch switch that closes is the one the whisker bends towards.  The bend
direction is the sign of the torque the contact force exerts about the root:
the wall pushes along its normal (the distance-field gradient, pointing into
free space) at the deepest point p, torque_z = (p - root) x n.  Counter-clockwise
bends the whisker to the robot's left, which is outwards for the left antenna
and inwards for the right one.  Consequences: a wall ahead, head-on, bends both
antennas outwards (S9); a wall alongside on the left bends the left antenna
inwards (S6); an oblique wall ahead that is closer on the left bends only the
left antenna outwards (S5).

Drive: each side runs forward, reverse or floats (seed section 4).  Driven
sides run at +-``WHEEL_SPEED_CM_S`` times the trial's motor gain.  A floating
side is passively dragged along by the driven side through the body and the
skidding tyres: it rolls at ``FLOAT_DRAG`` (40 %) of the driven side's speed,
in the same direction.  So "left forward, right float" is a forward arc to the
right about a point 15 cm to the right of the centre, slower than driving
straight.  Skid steering needs the tyres to scrub sideways, which makes the
effective track wider than the 12 cm body: ``EFFECTIVE_TRACK_CM`` = 18 cm,
giving 75 deg/s when spinning on the spot.

Rotation sensor (seed 5.2): a free tail wheel on the centre line, 5.9 mm per
count.  It only rolls with the longitudinal velocity at the tail, which for a
point on the centre line of a rigid body is exactly the forward speed of the
centre; sideways sliding (turning on the spot) does not turn it.  The wheel
speed is calibrated so that 50 s of straight driving gives 1000 counts.
"""

from __future__ import annotations

import math

from robot_kinds.rcx_wallfollower import MotorDirection, TRIAL_SECONDS_DEFAULT

BODY_LENGTH_CM = 15.0
BODY_WIDTH_CM = 12.0
OUTLINE_STEP_CM = 0.75

BUMPER_SPLIT_CM = 2.0  # |y| <= 2 cm is the centre bumper
BUMPER_TRIGGER_CM = 0.5

ANTENNA_ROOT = (6.0, 4.5)  # left antenna; the right one is mirrored
ANTENNA_SPLAY_DEG = 25.0
ANTENNA_LENGTH_CM = 14.0
ANTENNA_SAMPLE_FROM_CM = 2.0  # the first 2 cm lie over the body
ANTENNA_STEP_CM = 1.5
ANTENNA_TRIGGER_CM = -0.5

CM_PER_COUNT = 0.59  # seed 5.2: ~1000 counts for 50 s, 589 counts ~ 3.5 m
STRAIGHT_COUNTS_50S = 1000
WHEEL_SPEED_CM_S = STRAIGHT_COUNTS_50S * CM_PER_COUNT / TRIAL_SECONDS_DEFAULT  # 11.8 cm/s
EFFECTIVE_TRACK_CM = 18.0
FLOAT_DRAG = 0.4

TICK_S = 0.01  # the 10 ms grid of the delays (seed eq. 5)

# Drive codes used inside the simulator.
FWD, REV, FLT = 0, 1, 2
DRIVE_CODE = {MotorDirection.FORWARD: FWD, MotorDirection.REVERSE: REV, MotorDirection.FLOAT: FLT}


def rotation_count(tail_cm: float) -> int:
    """The rotation sensor's count for a signed tail-wheel travel (whole counts;
    the 1e-6 keeps a travel of exactly n counts from reading n - 1 by float noise)."""
    return math.floor(tail_cm / CM_PER_COUNT + 1e-6)


def _steps(a: float, b: float, step: float) -> list[float]:
    n = int(math.ceil(round((b - a) / step, 9)))
    return [a + (b - a) * i / n for i in range(n + 1)]


def outline_groups() -> dict[str, list[tuple[float, float]]]:
    """Outline sample points split into the three bumpers and six short
    stretches of rear and sides (short groups are cheap to re-measure)."""
    hx, hy = BODY_LENGTH_CM / 2, BODY_WIDTH_CM / 2
    front = [(hx, y) for y in _steps(-hy, hy, OUTLINE_STEP_CM)]
    inner_x = _steps(-hx, hx, OUTLINE_STEP_CM)[1:-1]
    return {
        "bumper_left": [p for p in front if p[1] > BUMPER_SPLIT_CM],
        "bumper_centre": [p for p in front if abs(p[1]) <= BUMPER_SPLIT_CM],
        "bumper_right": [p for p in front if p[1] < -BUMPER_SPLIT_CM],
        "rear_left": [(-hx, y) for y in _steps(-hy, hy, OUTLINE_STEP_CM) if y >= 0],
        "rear_right": [(-hx, y) for y in _steps(-hy, hy, OUTLINE_STEP_CM) if y < 0],
        "side_left_front": [(x, hy) for x in inner_x if x >= 0],
        "side_left_back": [(x, hy) for x in inner_x if x < 0],
        "side_right_front": [(x, -hy) for x in inner_x if x >= 0],
        "side_right_back": [(x, -hy) for x in inner_x if x < 0],
    }


def antenna_geometry(side: str) -> tuple[tuple[float, float], tuple[float, float], list[tuple[float, float]]]:
    """(root, unit direction, sample points) of the 'left' or 'right' antenna."""
    sign = 1.0 if side == "left" else -1.0
    root = (ANTENNA_ROOT[0], sign * ANTENNA_ROOT[1])
    a = math.radians(sign * ANTENNA_SPLAY_DEG)
    u = (math.cos(a), math.sin(a))
    ts = _steps(ANTENNA_SAMPLE_FROM_CM, ANTENNA_LENGTH_CM, ANTENNA_STEP_CM)
    return root, u, [(root[0] + t * u[0], root[1] + t * u[1]) for t in ts]


def side_speeds(left: int, right: int, gain_left: float = 1.0, gain_right: float = 1.0) -> tuple[float, float]:
    """Track speeds (cm/s) for drive codes; a floating side is dragged at
    FLOAT_DRAG of the driven side's speed."""

    def driven(code: int, gain: float) -> float:
        return WHEEL_SPEED_CM_S * gain * (1.0 if code == FWD else -1.0)

    vl = driven(left, gain_left) if left != FLT else None
    vr = driven(right, gain_right) if right != FLT else None
    if vl is None and vr is None:
        return 0.0, 0.0
    if vl is None:
        vl = FLOAT_DRAG * vr
    if vr is None:
        vr = FLOAT_DRAG * vl
    return vl, vr


def body_twist(vl: float, vr: float) -> tuple[float, float]:
    """(forward speed of the centre cm/s, yaw rate rad/s) of the skid-steer base."""
    return (vl + vr) / 2, (vr - vl) / EFFECTIVE_TRACK_CM


def arc_step(v: float, omega: float, seconds: float) -> tuple[float, float, float]:
    """Displacement (dx, dy in the frame at the start, dtheta) of a constant
    twist held for ``seconds``: exact circular arc."""
    dth = omega * seconds
    if abs(dth) < 1e-12:
        return v * seconds, 0.0, dth
    half = dth / 2
    chord = v * seconds * math.sin(half) / half
    return chord * math.cos(half), chord * math.sin(half), dth


def outline_in_world(pose: tuple[float, float, float], step_cm: float = 0.1) -> list[tuple[float, float]]:
    """The body outline, densely sampled, placed at ``pose`` (for checks and plots)."""
    hx, hy = BODY_LENGTH_CM / 2, BODY_WIDTH_CM / 2
    local = [(hx, y) for y in _steps(-hy, hy, step_cm)] + [(-hx, y) for y in _steps(-hy, hy, step_cm)]
    local += [(x, hy) for x in _steps(-hx, hx, step_cm)] + [(x, -hy) for x in _steps(-hx, hx, step_cm)]
    x0, y0, th = pose
    c, s = math.cos(th), math.sin(th)
    return [(x0 + c * x - s * y, y0 + s * x + c * y) for x, y in local]
