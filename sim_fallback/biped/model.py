"""The MJCF of the five-link planar biped (seed section 2, Fig. 1), built from named constants.

Bodies: the torso (head, arms and trunk: "HAT") on three root joints that
keep the robot in the sagittal x-z plane (slide x, slide z, hinge about y);
two thighs on hip hinges; two shanks on knee hinges, each ending in a small
sphere, the point foot.  Only the feet touch the ground; the legs pass
through each other (the robot is planar: its two legs are side by side).

Angles (robot_kinds/biped.py): every hinge turns about -y, so a positive
angle is counter-clockwise seen with x to the right and z up.  At qpos = 0
the torso points up and both legs hang straight down; the torso's root
hinge *is* its absolute angle phi_5, and hip = thigh - torso, knee = shank -
thigh.  The knee's range stops at 0: it bends (negative) but cannot
hyper-extend.

Actuators, in the kinds' order (seed eq. 3): knee 1, hip 1, hip 2, knee 2 as
motors on those hinges (reacted by the neighbouring link), and the posture
actuator as a motor on the torso's root hinge: a torque on the torso that
nothing on the robot reacts (eq. 3's T5 on the torso's row alone).

**Numbers (ours; the seed prints only "based on a 1.5 m tall human").**
Winter's anthropometry (Biomechanics and Motor Control of Human Movement,
Table 4.1) for a 1.5 m, 50 kg human:

=========== ======================= ======== ================== =============
link        length                  mass     COM from proximal  I about COM
=========== ======================= ======== ================== =============
torso (HAT) hip-shoulder 0.432 m    33.9 kg  0.270 m above hip  1.56 kg m^2
thigh       0.245 H = 0.3675 m      5.00 kg  0.159 m below hip  0.070 kg m^2
shank+foot  0.285 H = 0.4275 m      3.05 kg  0.216 m below knee 0.060 kg m^2
=========== ======================= ======== ================== =============

(HAT 0.678 M, COM at 0.626 and radius of gyration 0.496 of the
trochanter-shoulder length 0.288 H; thigh 0.100 M, COM 0.433 L, gyration
0.323 L; shank 0.0465 M over 0.246 H, COM 0.433, gyration 0.302, with the
foot's 0.0145 M lumped at mid foot height, 0.2655 H below the knee.)  The
shank+foot length runs knee to sole, so standing straight the hip is
0.795 m high.  Total 50 kg.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import mujoco

from robot_kinds.biped import ACTUATORS, TIME_STEP_S, TORQUE_LIMIT_NM

# --- The human the robot is modelled on (ours, see the docstring) ------------
HEIGHT_M = 1.5
TOTAL_MASS_KG = 50.0
GRAVITY = 9.81

THIGH_LENGTH_M = 0.245 * HEIGHT_M
SHANK_LENGTH_M = 0.285 * HEIGHT_M  # knee to sole: Winter's leg plus foot height
SHOULDER_HEIGHT_M = 0.288 * HEIGHT_M  # above the hip (greater trochanter to glenohumeral joint)
HEAD_TOP_M = HEIGHT_M - THIGH_LENGTH_M - SHANK_LENGTH_M  # the vertex above the hip, for drawing

TORSO_MASS_KG = 0.678 * TOTAL_MASS_KG
TORSO_COM_M = 0.626 * SHOULDER_HEIGHT_M
TORSO_INERTIA = TORSO_MASS_KG * (0.496 * SHOULDER_HEIGHT_M) ** 2

THIGH_MASS_KG = 0.100 * TOTAL_MASS_KG
THIGH_COM_M = 0.433 * THIGH_LENGTH_M
THIGH_INERTIA = THIGH_MASS_KG * (0.323 * THIGH_LENGTH_M) ** 2


def _shank_and_foot() -> tuple[float, float, float]:
    """Mass, COM below the knee and inertia about that COM of Winter's leg segment with the foot lumped at mid foot height."""
    leg_length = 0.246 * HEIGHT_M
    leg_mass, leg_com, leg_gyration = 0.0465 * TOTAL_MASS_KG, 0.433 * leg_length, 0.302 * leg_length
    foot_mass, foot_at = 0.0145 * TOTAL_MASS_KG, (0.246 + 0.039 / 2) * HEIGHT_M
    mass = leg_mass + foot_mass
    com = (leg_mass * leg_com + foot_mass * foot_at) / mass
    inertia = leg_mass * (leg_gyration**2 + (leg_com - com) ** 2) + foot_mass * (foot_at - com) ** 2
    return mass, com, inertia


SHANK_MASS_KG, SHANK_COM_M, SHANK_INERTIA = _shank_and_foot()
STANDING_HIP_HEIGHT_M = THIGH_LENGTH_M + SHANK_LENGTH_M

# --- Contact and integration (ours) --------------------------------------------
FOOT_RADIUS_M = 0.02  # "point-ish" feet; the sphere's bottom is the sole
FOOT_FRICTION = 0.8  # Coulomb mu, dry shoe on a hard floor
# Physics substeps inside each 5 ms control step (seed 4.1's step; the
# controller still acts every 5 ms and holds its torques in between).
# Integrating contacts at 5 ms itself is too coarse for point feet: of four
# evolved walkers, one walked 0.5 m instead of 1.5 m.  At 1 ms their
# distances agree with 0.5 ms and 0.25 ms within 3 cm, at 2.5 ms within 8 cm.
PHYSICS_SUBSTEPS = 5
PHYSICS_TIMESTEP_S = TIME_STEP_S / PHYSICS_SUBSTEPS
KNEE_RANGE_RAD = (-2.6, 0.0)  # bends to ~150 degrees, never hyper-extends
GROUND_BIT, FOOT_BIT = 1, 2  # feet collide with the ground, never with each other

# --- Names ------------------------------------------------------------------------
TORSO_BODY = "torso"
ROOT_X_JOINT, ROOT_Z_JOINT, ROOT_PITCH_JOINT = "root_x", "root_z", "root_pitch"
LEGS = (1, 2)


def thigh_body(leg: int) -> str:
    return f"thigh_{leg}"


def shank_body(leg: int) -> str:
    return f"shank_{leg}"


def hip_joint(leg: int) -> str:
    return f"hip_{leg}"


def knee_joint(leg: int) -> str:
    return f"knee_{leg}"


def foot_geom(leg: int) -> str:
    return f"foot_{leg}"


# The joint each actuator (robot_kinds.biped.ACTUATORS order) drives.
ACTUATED_JOINTS = {"knee_1": knee_joint(1), "hip_1": hip_joint(1), "hip_2": hip_joint(2), "knee_2": knee_joint(2), "torso": ROOT_PITCH_JOINT}


def _fmt(*values: float) -> str:
    return " ".join(repr(float(v)) for v in values)


def _inertial(com_z: float, mass: float, inertia: float) -> str:
    # Planar: only the inertia about y acts; x and z get the same value so the tensor is valid.
    return f'<inertial pos="{_fmt(0, 0, com_z)}" mass="{_fmt(mass)}" diaginertia="{_fmt(inertia, inertia, inertia)}"/>'


def _leg_xml(leg: int) -> str:
    sole_to_centre = SHANK_LENGTH_M - FOOT_RADIUS_M
    return f"""      <body name="{thigh_body(leg)}">
        <joint name="{hip_joint(leg)}" type="hinge" axis="0 -1 0"/>
        {_inertial(-THIGH_COM_M, THIGH_MASS_KG, THIGH_INERTIA)}
        <geom type="capsule" fromto="{_fmt(0, 0, 0, 0, 0, -THIGH_LENGTH_M)}" size="0.05" class="visual"/>
        <body name="{shank_body(leg)}" pos="{_fmt(0, 0, -THIGH_LENGTH_M)}">
          <joint name="{knee_joint(leg)}" type="hinge" axis="0 -1 0" range="{_fmt(*KNEE_RANGE_RAD)}"/>
          {_inertial(-SHANK_COM_M, SHANK_MASS_KG, SHANK_INERTIA)}
          <geom type="capsule" fromto="{_fmt(0, 0, 0, 0, 0, -sole_to_centre)}" size="0.035" class="visual"/>
          <geom name="{foot_geom(leg)}" type="sphere" pos="{_fmt(0, 0, -sole_to_centre)}" size="{_fmt(FOOT_RADIUS_M)}" class="foot"/>
        </body>
      </body>"""


def biped_mjcf(gravity: bool = True, integrator: str = "implicitfast") -> str:
    """The biped and a flat floor as MJCF text; ``gravity=False`` and ``integrator="RK4"`` are for tests of the energy accounting."""
    g = GRAVITY if gravity else 0.0
    actuators = "\n".join(
        f'    <motor name="{name}" joint="{ACTUATED_JOINTS[name]}" ctrlrange="{_fmt(-TORQUE_LIMIT_NM, TORQUE_LIMIT_NM)}"/>' for name in ACTUATORS
    )
    return f"""<mujoco model="five_link_planar_biped">
  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>
  <option timestep="{_fmt(PHYSICS_TIMESTEP_S)}" gravity="0 0 {_fmt(-g)}" integrator="{integrator}" cone="pyramidal"/>
  <default>
    <geom contype="0" conaffinity="0" friction="{_fmt(FOOT_FRICTION)} 0.005 0.0001"/>
    <default class="visual"><geom contype="0" conaffinity="0" rgba="0.6 0.6 0.7 1"/></default>
    <default class="foot"><geom contype="{FOOT_BIT}" conaffinity="{GROUND_BIT}" rgba="0.2 0.2 0.2 1"/></default>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1" contype="{GROUND_BIT}" conaffinity="{GROUND_BIT}"/>
    <body name="{TORSO_BODY}">
      <joint name="{ROOT_X_JOINT}" type="slide" axis="1 0 0"/>
      <joint name="{ROOT_Z_JOINT}" type="slide" axis="0 0 1"/>
      <joint name="{ROOT_PITCH_JOINT}" type="hinge" axis="0 -1 0"/>
      {_inertial(TORSO_COM_M, TORSO_MASS_KG, TORSO_INERTIA)}
      <geom type="capsule" fromto="{_fmt(0, 0, 0, 0, 0, HEAD_TOP_M - 0.1)}" size="0.1" class="visual"/>
{_leg_xml(1)}
{_leg_xml(2)}
    </body>
  </worldbody>
  <actuator>
{actuators}
  </actuator>
</mujoco>
"""


@functools.lru_cache(maxsize=2)
def biped_model(gravity: bool = True) -> mujoco.MjModel:
    """The compiled model, built once per process; treat it as read-only."""
    return mujoco.MjModel.from_xml_string(biped_mjcf(gravity))


@dataclass(frozen=True)
class Layout:
    """Where the biped's quantities sit in MjData's arrays (looked up once per model).

    The root joints are the torso's; with the torso body at the world's
    origin, qpos of root_x / root_z *is* the hip's x / z.
    """

    root_x: int
    root_z: int
    torso: int  # qpos/qvel index of the torso's absolute angle
    hip: tuple[int, int]  # legs 1, 2
    knee: tuple[int, int]
    actuated: tuple[int, ...]  # qpos index of the joint each actuator drives (ACTUATORS order)
    actuators: tuple[int, ...]  # ctrl index of each actuator (ACTUATORS order)

    @classmethod
    def of(cls, model: mujoco.MjModel) -> "Layout":
        def qpos(joint: str) -> int:
            return int(model.jnt_qposadr[model.joint(joint).id])

        # Every joint here is 1-dof, so the qpos and dof indices agree; checked, not assumed.
        if model.nq != model.nv:
            raise ValueError("the biped's joints are all slides and hinges")
        return cls(
            root_x=qpos(ROOT_X_JOINT),
            root_z=qpos(ROOT_Z_JOINT),
            torso=qpos(ROOT_PITCH_JOINT),
            hip=(qpos(hip_joint(1)), qpos(hip_joint(2))),
            knee=(qpos(knee_joint(1)), qpos(knee_joint(2))),
            actuated=tuple(qpos(ACTUATED_JOINTS[name]) for name in ACTUATORS),
            actuators=tuple(model.actuator(name).id for name in ACTUATORS),
        )


def joint_angles(link_angles: tuple[float, ...] | list[float]) -> dict[str, float]:
    """Hinge angles of a posture given as absolute link angles (robot_kinds.biped.LINKS order)."""
    shank_1, thigh_1, thigh_2, shank_2, torso = link_angles
    return {
        ROOT_PITCH_JOINT: torso,
        hip_joint(1): thigh_1 - torso,
        knee_joint(1): shank_1 - thigh_1,
        hip_joint(2): thigh_2 - torso,
        knee_joint(2): shank_2 - thigh_2,
    }


def foot_below_hip(thigh: float, shank: float) -> tuple[float, float]:
    """(forward, down) of a leg's lowest point (the foot sphere's bottom) from the hip, for absolute thigh and shank angles."""
    reach = SHANK_LENGTH_M - FOOT_RADIUS_M  # knee to the sphere's centre
    forward = THIGH_LENGTH_M * math.sin(thigh) + reach * math.sin(shank)
    down = THIGH_LENGTH_M * math.cos(thigh) + reach * math.cos(shank) + FOOT_RADIUS_M
    return forward, down


__all__ = [
    "ACTUATED_JOINTS",
    "FOOT_RADIUS_M",
    "Layout",
    "PHYSICS_SUBSTEPS",
    "SHANK_LENGTH_M",
    "STANDING_HIP_HEIGHT_M",
    "THIGH_LENGTH_M",
    "TOTAL_MASS_KG",
    "biped_mjcf",
    "biped_model",
    "foot_below_hip",
    "joint_angles",
]
