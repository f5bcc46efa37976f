"""The MJCF of the AsGuard-like rover (seed 2.1.3-2.1.4), built from named constants.

Bodies: a main body on a free joint; a rear body on a passive, low-friction
roll hinge about the long (x) axis; four five-legged star wheels on hinges
about y (FL, FR on the main body, HL, HR on the rear body).  Legs are
capsules ending in sphere feet (seed: "the robot's feet are represented by
spheres").  Only the feet and the two body boxes touch the ground; the robot
does not collide with itself.

Wheel angle convention (seed 2.1.6): at hinge angle 0 a wheel is in double
stance, its leg 0 the front one, 36 degrees ahead of vertical; a positive
angle turns the wheel's bottom backwards, so positive speeds drive the robot
forward (+x).  The hinge angle is therefore the controller's reference angle.

The seed prints only the total mass, the leg count and (implicitly, via
Table 2.2) the leg length; every dimension and mass split below is ours,
chosen to resemble an AsGuard V2, not the seed's.
"""

from __future__ import annotations

import functools
import math

import mujoco

from robot_kinds.asguard_gait import GRAVITY, LEG_LENGTH_M, LEGS_PER_WHEEL, SEGMENT_RAD, WHEELS

# --- Seed values -------------------------------------------------------------
TOTAL_MASS_KG = 9.6  # seed 2.1.3: the body parts "now summing up to 9,6 kg"
FOOT_FRICTION = 0.3  # seed 2.1.4: Coulomb mu between ground and feet
TIMESTEP_S = 0.002  # ours (shared reference: 2 ms; 5 ms changes distances by tens of %)

# --- Our dimensions (plausible AsGuard V2, NOT from the seed) -----------------
WHEELBASE_M = 0.50  # front axle to rear axle
TRACK_WIDTH_M = 0.45  # between the left and right wheel planes
FOOT_RADIUS_M = 0.02
LEG_RADIUS_M = 0.012
HUB_RADIUS_M = 0.035
HUB_HALF_WIDTH_M = 0.02
# Hub centre to foot centre: LEG_LENGTH_M is hub to ground contact (the h of eq. 2.8).
LEG_REACH_M = LEG_LENGTH_M - FOOT_RADIUS_M

MAIN_BOX_HALF = (0.16, 0.15, 0.05)  # x, y, z half sizes
MAIN_BOX_CENTRE_X = 0.10  # the main body carries the front axle and the electronics
REAR_BOX_HALF = (0.13, 0.15, 0.04)
REAR_BOX_CENTRE_X = -0.19
ROLL_JOINT_X = -0.06  # where the two bodies meet (main box's rear face)

# Mass split (ours); the sum is the seed's 9.6 kg.
MAIN_BOX_MASS_KG = 4.6  # batteries and electronics
HUB_MASS_KG = 0.2  # hub and motor flange
LEG_MASS_KG = 0.06
FOOT_MASS_KG = 0.02
WHEEL_MASS_KG = HUB_MASS_KG + LEGS_PER_WHEEL * (LEG_MASS_KG + FOOT_MASS_KG)
REAR_BOX_MASS_KG = TOTAL_MASS_KG - MAIN_BOX_MASS_KG - len(WHEELS) * WHEEL_MASS_KG  # the rest: 2.6 kg

# --- Joints and motors (ours) ------------------------------------------------
ROLL_DAMPING = 0.02  # N m s/rad: "passive, low friction" (seed 2.1.3), a touch of damping for numerics
WHEEL_ARMATURE = 0.005  # kg m^2: the gearbox's reflected rotor inertia
# Stiff angle servo with speed feed-forward: torque = KP (theta_ref - q) + KV (omega_ref - dq).
# The seed's ODE motors reach the commanded speed within one step (2.1.3).
# At KP = 1000 a slow trot tracks within 0.5 degrees; the wheel alone
# (0.011 kg m^2 with armature) has sqrt(KP/I) * 2 ms = 0.6, well inside
# the explicit step's stability limit.  Stiffer servos (KP 2000, 150 N m)
# change the hopping gaits above Fr ~ 1 by tens of percent: there the
# motor model matters, and the seed's had no torque model either.
WHEEL_KP = 1000.0  # N m/rad
WHEEL_KV = 10.0  # N m s/rad (damping is integrated implicitly: integrator="implicitfast")
WHEEL_TORQUE_LIMIT = 100.0  # N m: generous; a 2.4 kg share of the robot at 0.11 m lever is ~2.6 N m,
# the rest is for impacts in hopping gaits, which the seed's motors rode through at full speed

# --- Contact (ours) ----------------------------------------------------------
# A slightly soft ground (seed 2.1.3: "a small degree of 'softness'"):
# MuJoCo's default 20 ms contact time constant, critically damped.  At rest
# the feet sink only micrometres; the softness shows in impacts.  With 10 ms
# the feet chattered more (airborne 4 % of a slow pronk) and 10 s distances
# at 4 pi differed by up to 20 m between 2 ms and 1 ms steps (robots that
# turned round); with 20 ms they agree within 0.8 m.  The vertical deviation
# of hopping gaits (Fr > 1) still differs by up to 50 % between those steps.
CONTACT_SOLREF = (0.02, 1.0)
GROUND_BIT, ROBOT_BIT = 1, 2  # robot geoms collide with the ground, never with each other

ROBOT_BODY = "main"
REAR_BODY = "rear"
ROLL_JOINT = "body_roll"
IMU_SITE = "imu"
IMU_VELOCITY_SENSOR = "imu_world_velocity"  # the IMU point's linear velocity in the world frame
ROLL_ANGLE_SENSOR = "body_roll_angle"
FREE_JOINT = "root"


def wheel_body(wheel: str) -> str:
    return f"wheel_{wheel}"


def wheel_joint(wheel: str) -> str:
    return f"{wheel}_axle"


def wheel_actuator(wheel: str) -> str:
    return f"{wheel}_motor"


def axle_position(wheel: str) -> tuple[float, float]:
    """(x, y) of a wheel's axle in the robot frame (origin midway between the axles)."""
    x = WHEELBASE_M / 2 if wheel[0] == "f" else -WHEELBASE_M / 2
    y = TRACK_WIDTH_M / 2 if wheel[1] == "l" else -TRACK_WIDTH_M / 2
    return x, y


def lowest_foot_depth(angle: float) -> float:
    """How far below its hub a wheel's lowest foot reaches at a hinge angle (m, to the ground contact)."""
    # Leg k points at (sin b, -cos b) in x-z with b = SEGMENT_RAD/2 + k SEGMENT_RAD - angle.
    return max(LEG_REACH_M * math.cos(SEGMENT_RAD / 2 + k * SEGMENT_RAD - angle) for k in range(LEGS_PER_WHEEL)) + FOOT_RADIUS_M


def _fmt(*values: float) -> str:
    return " ".join(repr(float(v)) for v in values)  # full precision: the leg length must survive the text


def _wheel_xml(wheel: str, parent_x: float) -> str:
    x, y = axle_position(wheel)
    parts = [
        f'<body name="{wheel_body(wheel)}" pos="{_fmt(x - parent_x, y, 0)}">',
        f'  <joint name="{wheel_joint(wheel)}" type="hinge" axis="0 1 0" armature="{WHEEL_ARMATURE}"/>',
        f'  <geom type="cylinder" size="{_fmt(HUB_RADIUS_M, HUB_HALF_WIDTH_M)}" zaxis="0 1 0" mass="{HUB_MASS_KG}" class="visual"/>',
    ]
    for k in range(LEGS_PER_WHEEL):
        beta = SEGMENT_RAD / 2 + k * SEGMENT_RAD  # leg 0 is the front leg of a double stance at angle 0
        fx, fz = LEG_REACH_M * math.sin(beta), -LEG_REACH_M * math.cos(beta)
        parts.append(f'  <geom type="capsule" fromto="0 0 0 {_fmt(fx, 0, fz)}" size="{LEG_RADIUS_M}" mass="{LEG_MASS_KG}" class="visual"/>')
        parts.append(f'  <geom name="{wheel}_foot{k}" type="sphere" pos="{_fmt(fx, 0, fz)}" size="{FOOT_RADIUS_M}" mass="{FOOT_MASS_KG}" class="ground_contact"/>')
    parts.append("</body>")
    return "\n".join(parts)


def _actuator_xml(wheel: str) -> str:
    # One affine actuator: force = KP*ctrl - KP*q - KV*dq.  With
    # ctrl = theta_ref + (KV/KP) omega_ref this is KP (theta_ref - q) + KV (omega_ref - dq).
    return (
        f'<general name="{wheel_actuator(wheel)}" joint="{wheel_joint(wheel)}" gainprm="{WHEEL_KP}" '
        f'biastype="affine" biasprm="0 {-WHEEL_KP} {-WHEEL_KV}" forcelimited="true" '
        f'forcerange="{_fmt(-WHEEL_TORQUE_LIMIT, WHEEL_TORQUE_LIMIT)}"/>'
    )


def rover_mjcf(timestep: float = TIMESTEP_S, imu_position: tuple[float, float, float] = (MAIN_BOX_CENTRE_X, 0.0, 0.0)) -> str:
    """The rover and a flat ground as MJCF text; the IMU at ``imu_position`` in the main body's frame."""
    front = "\n".join(_wheel_xml(w, 0.0) for w in WHEELS if w[0] == "f")
    rear = "\n".join(_wheel_xml(w, ROLL_JOINT_X) for w in WHEELS if w[0] == "h")
    actuators = "\n".join(_actuator_xml(w) for w in WHEELS)
    return f"""<mujoco model="asguard_like_rover">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" gravity="0 0 {-GRAVITY}" integrator="implicitfast" cone="pyramidal"/>
  <default>
    <geom contype="0" conaffinity="0" solref="{_fmt(*CONTACT_SOLREF)}" friction="{FOOT_FRICTION} 0.005 0.0001"/>
    <default class="visual"><geom contype="0" conaffinity="0"/></default>
    <default class="ground_contact"><geom contype="{ROBOT_BIT}" conaffinity="{GROUND_BIT}"/></default>
  </default>
  <worldbody>
    <geom name="ground" type="plane" size="0 0 1" contype="{GROUND_BIT}" conaffinity="{GROUND_BIT}"/>
    <body name="{ROBOT_BODY}">
      <freejoint name="{FREE_JOINT}"/>
      <geom name="main_box" type="box" pos="{_fmt(MAIN_BOX_CENTRE_X, 0, 0)}" size="{_fmt(*MAIN_BOX_HALF)}" mass="{MAIN_BOX_MASS_KG}" class="ground_contact"/>
      <site name="{IMU_SITE}" pos="{_fmt(*imu_position)}"/>
{front}
      <body name="{REAR_BODY}" pos="{_fmt(ROLL_JOINT_X, 0, 0)}">
        <joint name="{ROLL_JOINT}" type="hinge" axis="1 0 0" damping="{ROLL_DAMPING}"/>
        <geom name="rear_box" type="box" pos="{_fmt(REAR_BOX_CENTRE_X - ROLL_JOINT_X, 0, 0)}" size="{_fmt(*REAR_BOX_HALF)}" mass="{REAR_BOX_MASS_KG}" class="ground_contact"/>
{rear}
      </body>
    </body>
  </worldbody>
  <actuator>
{actuators}
  </actuator>
  <sensor>
    <!-- rover.py differences this over each IMU period: the realised mean acceleration -->
    <framelinvel name="{IMU_VELOCITY_SENSOR}" objtype="site" objname="{IMU_SITE}"/>
    <jointpos name="{ROLL_ANGLE_SENSOR}" joint="{ROLL_JOINT}"/>
  </sensor>
</mujoco>
"""


# Where the board's IMU sits.  "com": on the main body at the whole robot's
# centre of mass.  The wheels are balanced about their hubs and the rear body
# can only roll about an axis through its own centre of mass, so that point
# is fixed in the main body's frame: an IMU there sees the COM's vertical
# motion, which is the seed's eq. 2.5.  "main_centre": the middle of the
# main box, where electronics usually go; pitching moves it, and its
# deviation misses the COM's by -59 % to +353 % (docs/benchmarks.md).
IMU_MOUNTS = ("com", "main_centre")


@functools.lru_cache(maxsize=8)
def rover_model(timestep: float = TIMESTEP_S, imu_mount: str = "com") -> mujoco.MjModel:
    """The compiled model, built once per process, timestep and IMU mount; treat it as read-only."""
    if imu_mount not in IMU_MOUNTS:
        raise ValueError(f"imu_mount must be one of {IMU_MOUNTS}, got {imu_mount!r}")
    position = (MAIN_BOX_CENTRE_X, 0.0, 0.0) if imu_mount == "main_centre" else robot_com_in_main_frame()
    return mujoco.MjModel.from_xml_string(rover_mjcf(timestep, position))


@functools.lru_cache(maxsize=1)
def robot_com_in_main_frame() -> tuple[float, float, float]:
    """The whole robot's centre of mass in the main body's frame, from the compiled model at rest."""
    model = mujoco.MjModel.from_xml_string(rover_mjcf())
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    main = model.body(ROBOT_BODY).id
    offset = data.subtree_com[main] - data.xpos[main]
    local = data.xmat[main].reshape(3, 3).T @ offset
    return tuple(float(v) for v in local)


def feedforward_ratio() -> float:
    """KV/KP: what the actuator's single control adds per rad/s of commanded speed (see _actuator_xml)."""
    return WHEEL_KV / WHEEL_KP


__all__ = [
    "FOOT_FRICTION",
    "LEG_REACH_M",
    "TIMESTEP_S",
    "TOTAL_MASS_KG",
    "TRACK_WIDTH_M",
    "WHEELBASE_M",
    "axle_position",
    "lowest_foot_depth",
    "rover_mjcf",
    "rover_model",
    "wheel_actuator",
    "wheel_body",
    "wheel_joint",
]
