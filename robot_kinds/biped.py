"""Robot kinds ``biped-walk`` and ``biped-balance``: the five-link planar biped of the FSM seed
(biped-fsm-evolution.txt), whose brain is a generalized finite-state machine.

This module is the single definition of both kinds: the FSM layout, the
controller of seed eqs. 6-9, the two test cases' fitness rules and the rough
reference states.  The server, the ``sim-biped`` backend, the MuJoCo biped
(``sim_fallback/biped/``) and the benchmark import it; none keeps a copy.

**Angles.**  The robot walks towards +x; seen from its left side (x to the
right, z up), every angle is counter-clockwise positive.  The five link
angles phi_i are absolute, from the vertical: the legs' from the downward
vertical (positive swings the foot forward), the torso's from the upward
vertical (positive leans it back).  So hip = thigh - torso and knee = shank
- thigh (a bent knee is negative).

**Actuators** (seed eq. 3's order): i = 1 knee of leg 1, 2 hip of leg 1, 3
hip of leg 2, 4 knee of leg 2, 5 the torso posture actuator.  Actuator i
controls link i: shank 1, thigh 1, thigh 2, shank 2, torso.  The posture
actuator is a torque on the torso that nothing reacts (eq. 3 puts T5 on the
torso's row alone), like a reaction wheel.

**A state** holds 4 variables per actuator, 20 in all, in the order
``K_p, phi_ref, K_d, tau_0`` per actuator (index 4*(i-1) + j).  The
requested torque is (seed eq. 6, signs as the seed's gains imply: K_p and
K_d are negative, "centered on -250 Nm" and "-15 Nms")

    tau_i = K_p,i (phi_i - phi_ref,i) + K_d,i dphi_i/dt + tau_0,i

**Condition variables** (eqs. 8-9): z_i = phi_i - phi_ref,i (i = 1..5) of
the active state, and z_6 = sqrt(sum_i z_i^2), the total posture deviation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

from robot_kinds.base import FsmLegend, Options, RobotKind
from evolution.direction import Direction
from evolution.fsm import ConditionVariable, Fsm, FsmInterpreter, FsmSpace, Variable, reachable_states
from evolution.surrogate import Distance

WALK_KIND = "biped-walk"
BALANCE_KIND = "biped-balance"

ACTUATORS = ("knee_1", "hip_1", "hip_2", "knee_2", "torso")
LINKS = ("shank_1", "thigh_1", "thigh_2", "shank_2", "torso")  # link i is controlled by actuator i
STATE_VARIABLES_PER_ACTUATOR = ("Kp", "phi_ref", "Kd", "tau0")

# Seed section 4.1: 200 Nm, 3000 Nm/s, 5 ms steps, 500 J; test case 1's 6 s limit.
TORQUE_LIMIT_NM = 200.0
TORQUE_RATE_LIMIT_NM_S = 3000.0
TIME_STEP_S = 0.005
ENERGY_BUDGET_J = 500.0
WALK_TIME_LIMIT_S = 6.0
# Seed section 4.2: 3.6 s, perturbations at 0.8, 1.4 and 2.0 s, fitness from 0.6 s.
BALANCE_SECONDS = 3.6
BALANCE_PERTURBATION_TIMES_S = (0.8, 1.4, 2.0)
BALANCE_SCORING_FROM_S = 0.6
# Fitness of test case 2 is 1 / (integrated deviation); this keeps a perfect
# stand finite (1 / (rad s)).
BALANCE_DEVIATION_FLOOR = 1e-3
# kind_options.energy_weight (ours, issue 30): rad s of deviation each joule the actuators spend counts as.  The seed
# prices no energy, so one stiff posture state can meet every push; priced, a quiet stance wants soft gains and a
# recovery wants stiff ones, which a second state can give.  At 5e-4 a balancing FSM's ~160 J weigh about its deviation.
# The joules are the whole trial's (from 0 s, up to the budget's cut), the deviation is scored from 0.6 s, as the seed's.
BALANCE_ENERGY_WEIGHT_MAX = 0.01


def balance_fitness(integrated_deviation_rad_s: float, energy_j: float, energy_weight: float = 0.0) -> float:
    """Test case 2's fitness: seed 4.2's inverse of the integrated deviation, with each joule counted as ``energy_weight`` rad s of it."""
    return 1.0 / (BALANCE_DEVIATION_FLOOR + integrated_deviation_rad_s + energy_weight * energy_j)

# Ranges of the state variables (the seed names none but the initial ones).
KP_RANGE = (-800.0, 0.0)
PHI_RANGE = (-1.6, 1.6)  # rad; no link of a walking human leaves +-90 degrees
KD_RANGE = (-60.0, 0.0)
TAU0_RANGE = (-20.0, 20.0)
# Spread of the initial population around the reference states (section 4.1:
# K_p and K_d "random values centered on -250 Nm ... and -15 Nms", tau_0
# random in a range).  phi_ref keeps the rough references.
KP_REFERENCE, KP_SPREAD = -250.0, 100.0
KD_REFERENCE, KD_SPREAD = -15.0, 7.5
TAU0_SPREAD = 20.0

JOINT_DEVIATION_RANGE = (-1.0, 1.0)  # rad, the constants of conditions on z_1..z_5
TOTAL_DEVIATION_RANGE = (0.0, 1.0)  # rad, the constants of conditions on z_6

MAX_STATES = 24
MAX_TRANSITIONS = 6


def state_variables() -> tuple[Variable, ...]:
    out = []
    for link in LINKS:
        out += [
            Variable(f"Kp_{link}", *KP_RANGE, initial_spread=KP_SPREAD),
            Variable(f"phi_ref_{link}", *PHI_RANGE),
            Variable(f"Kd_{link}", *KD_RANGE, initial_spread=KD_SPREAD),
            Variable(f"tau0_{link}", *TAU0_RANGE, initial_spread=TAU0_SPREAD),
        ]
    return tuple(out)


CONDITIONS = tuple(ConditionVariable(f"z{i + 1}", *JOINT_DEVIATION_RANGE) for i in range(len(LINKS))) + (
    ConditionVariable("z6", *TOTAL_DEVIATION_RANGE),
)

# What the numbers are, for people (the FSM view, the decoded table, the page's graph): the core's
# ConditionVariable and Variable carry a name and a range only.  Condition name -> (meaning, unit).
CONDITION_MEANINGS: dict[str, tuple[str, str]] = {
    **{f"z{i + 1}": (f"{link}'s angle minus the state's phi_ref_{link} (phi_{i + 1} - phi_ref_{i + 1})", "rad") for i, link in enumerate(LINKS)},
    "z6": ("the total posture deviation, sqrt(z1^2 + ... + z5^2)", "rad"),
}
CONDITION_LEGEND = (
    "z1–z5: each link's angle minus the state's reference (" + ", ".join(link.replace("_", " ") for link in LINKS) + "), "
    "z6: the total posture deviation, all in rad"
)
# Seed eq. 6, tau = Kp (phi - phi_ref) + Kd dphi/dt + tau0: Kp and Kd are negative, restoring gains.
STATE_VARIABLE_UNITS = {"Kp": "Nm/rad", "phi_ref": "rad", "Kd": "Nm s/rad", "tau0": "Nm"}
STATE_VARIABLE_UNITS_BY_NAME = {f"{v}_{link}": STATE_VARIABLE_UNITS[v] for link in LINKS for v in STATE_VARIABLES_PER_ACTUATOR}


def reference_state(phi_ref: Sequence[float], kp: float = KP_REFERENCE, kd: float = KD_REFERENCE, tau0: float = 0.0) -> tuple[float, ...]:
    """A state's 20 variables from its five reference angles (link order), the gains the seed centres on."""
    if len(phi_ref) != len(LINKS):
        raise ValueError(f"a reference state has {len(LINKS)} angles ({', '.join(LINKS)})")
    out: list[float] = []
    for phi in phi_ref:
        out += [kp, float(phi), kd, tau0]
    return tuple(out)


# ---- the rough reference states (seed section 4.1: "8 reference states, 4 for the step
# with the left foot, and 4 for the right step"; section 4.2: one state lifting the front leg).
# Link order: shank_1, thigh_1, thigh_2, shank_2, torso.

WALK_REFERENCE_ANGLES: tuple[tuple[float, ...], ...] = (
    # leg 1 swings: lift, swing forward, reach, take the weight
    (-0.30, 0.35, -0.15, -0.15, 0.0),
    (0.05, 0.45, -0.25, -0.25, 0.0),
    (0.30, 0.30, -0.30, -0.30, 0.0),
    (0.10, 0.10, -0.35, -0.55, 0.0),
    # leg 2 swings: the mirror image
    (-0.15, -0.15, 0.35, -0.30, 0.0),
    (-0.25, -0.25, 0.45, 0.05, 0.0),
    (-0.30, -0.30, 0.30, 0.30, 0.0),
    (-0.55, -0.35, 0.10, 0.10, 0.0),
)
# Test case 2 (Fig. 7): stand on leg 2, the front leg 1 lifted, thigh forward and knee bent.
BALANCE_DESIRED_ANGLES: tuple[float, ...] = (-0.30, 0.60, 0.0, 0.0, 0.0)
BALANCE_REFERENCE_ANGLES: tuple[tuple[float, ...], ...] = (BALANCE_DESIRED_ANGLES,)
# Test case 2's three pushes (Fig. 7: the supporting leg's thigh, the upper
# body, the lifted leg's lower part; the seed prints no numbers, these are
# ours): the link hit, how far along it from its proximal joint (m; up the
# torso from the hip, down a leg link), and the impulse (N s; world x =
# forward, z = up), applied by eq. 5 at BALANCE_PERTURBATION_TIMES_S.
BALANCE_PUSH_LINKS: tuple[str, ...] = ("thigh_2", "torso", "shank_1")
BALANCE_PUSH_OFFSETS_M: tuple[float, ...] = (0.18, 0.40, 0.30)
BALANCE_PUSH_IMPULSES_NS: tuple[tuple[float, float], ...] = ((-18.0, 0.0), (15.0, 0.0), (-12.0, 0.0))


def fsm_space(reference_angles: Sequence[Sequence[float]]) -> FsmSpace:
    return FsmSpace(
        state_variables(),
        CONDITIONS,
        reference_states=[reference_state(angles) for angles in reference_angles],
        linear_condition=("z6", "<"),  # a linear FSM moves on once the posture of its state is reached
        max_states=MAX_STATES,
        max_transitions=MAX_TRANSITIONS,
    )


# ---- the controller (eqs. 6, 8, 9) ---------------------------------------------------------------


@dataclass(frozen=True)
class Torques:
    requested: tuple[float, ...]  # eq. 6, per actuator, before the robot's torque and rate limits
    state: int  # 0-based index of the FSM state that produced them


class BipedController:
    """The FSM brain of one trial: link angles and rates in, requested torques out, one call per time step."""

    def __init__(self, fsm: Fsm) -> None:
        self.interpreter = FsmInterpreter(fsm)

    @staticmethod
    def condition_values(angles: Sequence[float], variables: Sequence[float]) -> list[float]:
        deviations = [phi - variables[4 * i + 1] for i, phi in enumerate(angles)]  # eq. 8
        return deviations + [math.sqrt(sum(d * d for d in deviations))]  # eq. 9

    def step(self, angles: Sequence[float], rates: Sequence[float]) -> Torques:
        state = self.interpreter.step(self.condition_values(angles, self.interpreter.variables))
        v = self.interpreter.variables
        requested = tuple(v[4 * i] * (phi - v[4 * i + 1]) + v[4 * i + 2] * rate + v[4 * i + 3] for i, (phi, rate) in enumerate(zip(angles, rates)))
        return Torques(requested, state)


def condition_text(variable: str, op: str, constant: float) -> str:
    """A transition's condition with its unit, as the decoded table writes it: 'z6 < 0.120 rad'."""
    unit = CONDITION_MEANINGS.get(variable, ("", ""))[1]
    return f"{variable} {op} {constant:.3f}" + (f" {unit}" if unit else "")


def posture_deviation(angles: Sequence[float], desired: Sequence[float]) -> float:
    """Test case 2's total deviation: the root mean square of the link angles' deviations (rad)."""
    return math.sqrt(sum((a - d) ** 2 for a, d in zip(angles, desired)) / len(desired))


# ---- the kinds ----------------------------------------------------------------------------------


class BipedKind(RobotKind):
    display_columns = (
        ("state", "state"),
        ("reachable", "reachable from state 1"),
        ("angles", "phi_ref (rad)"),
        ("gains", "Kp / Kd mean (Nm/rad, Nm s/rad; negative restores)"),
        ("transitions", "transitions by priority (z1-z5: link angle - phi_ref, z6: total deviation)"),
    )
    reference_angles: tuple[tuple[float, ...], ...]
    fitness_name: str

    def genome_space(self, options: Options) -> FsmSpace:
        return fsm_space(self.reference_angles)

    def direction(self, options: Options) -> Direction:
        return Direction.MAXIMIZE

    def surrogate_distance(self, options: Options) -> Distance | None:
        # None: no distance between FSMs of different structure has been shown to
        # predict a gait's fitness, so biped runs use no LWR model (refused up front).
        return None

    def fsm(self, genome: Any, options: Options) -> Fsm:
        return self.genome_space(options).parse(genome)

    def decode(self, genome: Any, options: Options) -> list[dict[str, Any]]:
        space = self.genome_space(options)
        fsm = space.parse(genome)
        reachable = reachable_states(fsm)
        # The states a trial can enter come first; the unreachable ones (dead code that a mutated transition may revive) after them.
        order = reachable + [k for k in range(len(fsm.states)) if k not in reachable]
        rows = []
        for k in order:
            v = fsm.states[k].variables
            rows.append(
                {
                    "state": k + 1,
                    "reachable": "yes" if k in reachable else "no",
                    "angles": " ".join(f"{v[4 * i + 1]:+.2f}" for i in range(len(LINKS))),
                    "gains": f"{sum(v[0::4]) / len(LINKS):.0f} / {sum(v[2::4]) / len(LINKS):.1f}",
                    "transitions": "; ".join(f"{condition_text(space.conditions[t.variable].name, t.op, t.constant)} -> {t.target + 1}" for t in fsm.states[k].transitions)
                    or "(stays)",
                }
            )
        return rows

    def details(self, options: Options) -> dict[str, Any]:
        return {
            "actuators": list(ACTUATORS),
            "links": list(LINKS),
            "state_variables": [v.name for v in state_variables()],
            "condition_variables": [c.name for c in CONDITIONS],
            "condition_meanings": {name: {"meaning": meaning, "unit": unit} for name, (meaning, unit) in CONDITION_MEANINGS.items()},
            "condition_legend": CONDITION_LEGEND,
            "state_variable_units": dict(STATE_VARIABLE_UNITS),
            "reference_states": [list(a) for a in self.reference_angles],
            "torque_limit_nm": TORQUE_LIMIT_NM,
            "torque_rate_limit_nm_s": TORQUE_RATE_LIMIT_NM_S,
            "time_step_s": TIME_STEP_S,
            "energy_budget_j": ENERGY_BUDGET_J,
            "fitness_name": self.fitness_name,
        }

    def fsm_legend(self, options: Options) -> FsmLegend:
        return FsmLegend(CONDITION_MEANINGS, CONDITION_LEGEND, STATE_VARIABLE_UNITS_BY_NAME)


class BipedWalk(BipedKind):
    name = WALK_KIND
    description = "five-link planar biped, FSM brain: distance walked on 500 J within 6 s (seed test case 1), maximised"
    trial_seconds_default = WALK_TIME_LIMIT_S
    reference_angles = WALK_REFERENCE_ANGLES
    fitness_name = "distance_m"

    def fitness_unit(self, options: Options) -> str:
        return "m"  # distance walked

    def fitness_range(self, options: Options) -> tuple[float, float]:
        return -20.0, 100.0  # metres: a fall backwards to a sprint no 1.5 m biped makes in a minute

    def trial_seconds_range(self, options: Options) -> tuple[float, float]:
        return 0.5, 60.0


class BipedBalance(BipedKind):
    name = BALANCE_KIND
    description = "five-link planar biped, FSM brain: one leg lifted under three pushes (seed test case 2), 1 / integrated deviation, maximised"
    trial_seconds_default = BALANCE_SECONDS
    reference_angles = BALANCE_REFERENCE_ANGLES
    fitness_name = "inverse_deviation"

    def fitness_unit(self, options: Options) -> str:
        return "1/(rad s)"  # 1 / the integrated RMS posture deviation

    def parse_options(self, raw: Options | None) -> dict[str, Any]:
        unknown = sorted(set(raw or {}) - {"energy_weight"})
        if unknown:
            raise ValueError(f"unknown kind_options {unknown} for {BALANCE_KIND}; known: ['energy_weight']")
        if not raw:
            return {}  # the seed's fitness
        weight = raw["energy_weight"]
        if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not 0.0 <= weight <= BALANCE_ENERGY_WEIGHT_MAX:
            raise ValueError(f"kind_options.energy_weight must be a number in [0, {BALANCE_ENERGY_WEIGHT_MAX}] (rad s a joule), got {weight!r}")
        return {"energy_weight": float(weight)}

    def fitness_range(self, options: Options) -> tuple[float, float]:
        return 0.0, 1.0 / BALANCE_DEVIATION_FLOOR

    def trial_seconds_range(self, options: Options) -> tuple[float, float]:
        return BALANCE_PERTURBATION_TIMES_S[-1] + 0.1, 60.0  # every push must happen within the trial


WALK = BipedWalk()
BALANCE = BipedBalance()
