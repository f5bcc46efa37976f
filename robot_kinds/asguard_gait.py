"""Robot kind ``asguard-gait``: the hybrid leg-wheel rover of the AsGuard seed
(asguard-hybrid-leg-wheel-gaits-cmaes.txt, sections 2.1.5-2.2.4).

This module is the single definition of the kind.  The server, the robot
daemon's CAN backend, the CAN contract (firmware/asguard/), the board
emulator and the MuJoCo rover import it; none keeps a copy.

**The gait** (seed eq. 2.2) is seven numbers in [0, 1]:

    index  name       meaning
      0    omega_1    wheel speed at phi_1, as a fraction of omega_max
      1    omega_2    wheel speed at phi_2, as a fraction of omega_max
      2    phi_1      first breakpoint, as a fraction of one leg segment (2*pi/5)
      3    phi_2      second breakpoint, same units
      4    phase_fr   relative phase of the front-right wheel (front-left is 0)
      5    phase_hl   relative phase of the hind-left wheel
      6    phase_hr   relative phase of the hind-right wheel

**The controller** (seed section 2.1.6, Fig. 2.2) gives each wheel's speed as
a function of its own angle within the current fifth of a revolution: a
periodic piecewise-linear curve through (phi_1, omega_1) and (phi_2,
omega_2), wrapping from phi_2 back to phi_1 + 1.  mode_n of Table 2.1
(0.5 at 0, 1.0 at 0.5) then averages 0.75, which is the seed's own "1/0.75"
scaling of section 2.2.4: the wrap is what the seed meant.  Each wheel's
reference angle starts at its relative phase times one segment and follows
d(theta)/dt = omega(theta); the four reference angles are time shifts of one
another, so the relative phases hold for the whole trial (seed 2.2.2).

**omega_max** is 4*pi rad/s for the distance experiment (seed 2.2.3), or
comes from a target Froude number by seed eq. 2.8.

**Experiments** (``kind_options``):

* ``{"experiment": "distance"}`` — N = 7, all of the gait evolves; fitness is
  the distance travelled in metres, maximised (the seed minimised 1/ds, eq.
  2.4: the same order).
* ``{"experiment": "vertical", "mode": "c"|"n", "froude": Fr}`` — N = 3, only
  the relative phases evolve; omega/phi are fixed at Table 2.1's mode_c or
  mode_n; fitness is the vertical COM deviation of eq. 2.5, minimised.

**Vertical deviation units.**  Eq. 2.5 sums |z_mean - z_i| in metres over
the seed's 1000 iterations of 10 ms; that sum equals the mean absolute
deviation in millimetres, which is what we report (``vertical_deviation_mm``),
so our figures read directly against Table 3.1 at any sample rate.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

from robot_kinds.base import Options, RobotKind
from evolution.direction import Direction
from evolution.genomes import GenomeError, RealVectors
from evolution.surrogate import Distance, ScaledEuclideanDistance

KIND_NAME = "asguard-gait"
TRIAL_SECONDS_DEFAULT = 10.0  # seed 2.2.2: "a time frame of 10000 ms was chosen for all experiments"

GAIT_PARAMETERS = ("omega_1", "omega_2", "phi_1", "phi_2", "phase_fr", "phase_hl", "phase_hr")
PHASE_PARAMETERS = GAIT_PARAMETERS[4:]
WHEELS = ("fl", "fr", "hl", "hr")  # front-left is the phase reference (seed 2.1.5)

LEGS_PER_WHEEL = 5
SEGMENT_RAD = 2 * math.pi / LEGS_PER_WHEEL  # gamma, the angle between neighbouring legs (seed Table 1.1)
GRAVITY = 9.81
# The seed does not print its leg length h.  Table 2.2's columns give
# sqrt(g h) / (5 kappa) = 1.2241 for every row; with kappa the chord between
# neighbouring feet, 2 h sin(gamma / 2), that is h = 0.1896 m: every nu of
# the table to its printed digits, every omega within 0.001 rad/s
# (tests/test_asguard_kind.py; the table's own rounding is no finer).
LEG_LENGTH_M = 0.1896
STEP_LENGTH_M = 2 * LEG_LENGTH_M * math.sin(SEGMENT_RAD / 2)  # kappa
DISTANCE_OMEGA_MAX = 4 * math.pi  # seed 2.2.3: "two revolutions per second"
# A wheel told 0 rad/s at an angle would stop there for good; the seed's
# mapping is 0 < omega <= omega_max, so the profile's floor is 2 % of it.
OMEGA_FLOOR_FRACTION = 0.02

# Table 2.1: the fixed controller of the vertical-deviation experiments.
MODES: dict[str, tuple[float, float, float, float]] = {
    "c": (1.0, 1.0, 0.0, 0.5),  # continuous: both speeds at the maximum
    "n": (0.5, 1.0, 0.0, 0.5),  # non-continuous: fastest at phi = pi/5
}
# Table 2.2's Froude numbers.
SEED_FROUDE_NUMBERS = (0.08, 0.24, 0.40, 0.56, 0.80, 1.20, 1.60, 2.00)
MAX_FROUDE = 4.0  # beyond this the 10 s trial is a sprint the seed never ran

# Classic gaits of seed Fig. 3.7/3.8, as (phase_fr, phase_hl, phase_hr).
PRONK = (0.0, 0.0, 0.0)  # every wheel aligned
TROT = (0.5, 0.5, 0.0)  # diagonal pairs half a step apart: FL+HR, FR+HL

# TRIAL_START carries the length in 16-bit milliseconds; the IMU chain drops its first
# second (asguard_imu.SETTLE_SECONDS), so a vertical trial needs a couple more to measure.
MAX_TRIAL_SECONDS = 65.535
MIN_VERTICAL_TRIAL_SECONDS = 3.0
MIN_DISTANCE_TRIAL_SECONDS = 0.5
DISTANCE_RANGE_M = 100.0  # 10 s at any omega_max this kind allows covers far less
VERTICAL_RANGE_MM = 1000.0  # a mean deviation of a metre means the report is corrupt


class Experiment:
    DISTANCE = "distance"
    VERTICAL = "vertical"


DEFAULT_OPTIONS = {"experiment": Experiment.DISTANCE}

# kind_options.trial_variation: how much a simulated rover's trials of one gait differ (issue 27).
# "none": only the IMU's noise (a gait's distance is the same every trial); "lab": start heading,
# ground friction, motor gains and encoder zeros drawn per trial, sized in sim_fallback/asguard/rover.py.
# A real rover varies by itself: the option tells the simulators, and says what the run's trials are like.
TRIAL_VARIATIONS = ("none", "lab")


def revolution_frequency(froude: float) -> float:
    """nu, wheel revolutions per second for a target Froude number (seed eq. 2.7)."""
    return math.sqrt(froude * GRAVITY * LEG_LENGTH_M) / (LEGS_PER_WHEEL * STEP_LENGTH_M)


def omega_max_for_froude(froude: float, mode: str = "c") -> float:
    """omega_max in rad/s (seed eq. 2.8); mode_n is divided by its mean speed 0.75 (seed 2.2.4)."""
    omega = 2 * math.pi * revolution_frequency(froude)
    return omega / mean_speed_fraction(MODES[mode]) if mode == "n" else omega


@dataclass(frozen=True)
class GaitProfile:
    """The controller of seed Fig. 2.2: speed (fraction of omega_max) over one leg segment."""

    omega_1: float
    omega_2: float
    phi_1: float
    phi_2: float

    def speed_fraction(self, segment_position: float) -> float:
        """omega / omega_max at a position in [0, 1) within the segment (wraps for any real input)."""
        x = segment_position % 1.0
        (pa, wa), (pb, wb) = sorted([(self.phi_1, self.omega_1), (self.phi_2, self.omega_2)])
        if pa == pb:  # one point: a constant speed, the larger of the two (the later one wins a tie)
            value = wb
        elif pa <= x <= pb:
            value = wa + (wb - wa) * (x - pa) / (pb - pa)
        else:  # the wrap from the later point round to the earlier one of the next segment
            span = 1.0 - (pb - pa)
            offset = (x - pb) % 1.0
            value = wb + (wa - wb) * offset / span
        return max(value, OMEGA_FLOOR_FRACTION)


@functools.lru_cache(maxsize=64)  # omega_max_for_froude asks for mode_n's on every lease it decodes
def mean_speed_fraction(params: tuple[float, float, float, float]) -> float:
    """The segment-averaged speed fraction of a profile (for mode_n: 0.75)."""
    profile = GaitProfile(*params)
    samples = 4000
    return sum(profile.speed_fraction((i + 0.5) / samples) for i in range(samples)) / samples


@dataclass(frozen=True)
class Gait:
    """All seven parameters of a trial, plus omega_max: what a board needs to drive its wheels."""

    params: tuple[float, ...]  # the 7 values of GAIT_PARAMETERS, each in [0, 1]
    omega_max: float  # rad/s

    @functools.cached_property  # read every simulation step: build it once
    def profile(self) -> GaitProfile:
        return GaitProfile(*self.params[:4])

    @property
    def phases(self) -> dict[str, float]:
        return dict(zip(WHEELS, (0.0, *self.params[4:])))

    def wheel_speed(self, wheel_angle: float) -> float:
        """omega(phi) in rad/s at a wheel's reference angle (radians, any real)."""
        return self.omega_max * self.profile.speed_fraction(wheel_angle / SEGMENT_RAD)

    def initial_angles(self) -> dict[str, float]:
        """Each wheel's reference angle at t = 0: its relative phase times one segment."""
        return {wheel: phase * SEGMENT_RAD for wheel, phase in self.phases.items()}


class ReferenceAngles:
    """The four wheels' reference angles, integrated step by step (what a board's controller does).

    Midpoint (RK2) steps: the profile is piecewise linear, so the error per
    step is tiny at 2 ms and the same code runs on a microcontroller.
    """

    def __init__(self, gait: Gait) -> None:
        self.gait = gait
        self.angles = gait.initial_angles()

    def step(self, dt: float) -> dict[str, float]:
        """Advance by dt seconds; returns each wheel's commanded speed over the step (rad/s)."""
        speeds = {}
        for wheel, angle in self.angles.items():
            half = angle + 0.5 * dt * self.gait.wheel_speed(angle)
            speeds[wheel] = self.gait.wheel_speed(half)
            self.angles[wheel] = angle + dt * speeds[wheel]
        return speeds


class AsguardGait(RobotKind):
    name = KIND_NAME
    description = "AsGuard-like leg-wheel rover on CAN: CMA-ES gaits for distance (N=7) or vertical COM deviation (N=3)"
    trial_seconds_default = TRIAL_SECONDS_DEFAULT
    display_columns = (("parameter", "parameter"), ("genome", "value"), ("physical", "physical"), ("unit", "unit"))

    def parse_options(self, raw: Options | None) -> dict[str, Any]:
        raw = dict(raw or {})
        experiment = raw.get("experiment", Experiment.DISTANCE)
        if experiment == Experiment.DISTANCE:
            allowed = {"experiment", "omega_max", "trial_variation"}
        elif experiment == Experiment.VERTICAL:
            allowed = {"experiment", "mode", "froude", "trial_variation"}
        else:
            raise ValueError(f"kind_options.experiment must be 'distance' or 'vertical', got {experiment!r}")
        unknown = sorted(set(raw) - allowed)
        if unknown:
            raise ValueError(f"unknown kind_options {unknown} for {KIND_NAME} experiment {experiment}; known: {sorted(allowed)}")
        variation = raw.get("trial_variation", "none")
        if variation not in TRIAL_VARIATIONS:
            raise ValueError(f"kind_options.trial_variation must be one of {list(TRIAL_VARIATIONS)}, got {variation!r}")
        if experiment == Experiment.DISTANCE:
            omega_max = _number(raw.get("omega_max", DISTANCE_OMEGA_MAX), "omega_max")
            if not 0.1 <= omega_max <= 30.0:
                raise ValueError(f"kind_options.omega_max must be in [0.1, 30] rad/s, got {omega_max}")
            return {"experiment": experiment, "omega_max": omega_max, "trial_variation": variation}
        mode = raw.get("mode", "c")
        if not isinstance(mode, str) or mode not in MODES:
            raise ValueError(f"kind_options.mode must be 'c' (continuous) or 'n' (non-continuous), got {mode!r}")
        froude = _number(raw.get("froude", SEED_FROUDE_NUMBERS[0]), "froude")
        if not 0.01 <= froude <= MAX_FROUDE:
            raise ValueError(f"kind_options.froude must be in [0.01, {MAX_FROUDE}], got {froude}")
        return {"experiment": experiment, "mode": mode, "froude": froude, "trial_variation": variation}

    def genome_space(self, options: Options) -> RealVectors:
        return RealVectors(len(self.evolved_parameters(options)), 0.0, 1.0)

    def evolved_parameters(self, options: Options) -> tuple[str, ...]:
        return GAIT_PARAMETERS if options["experiment"] == Experiment.DISTANCE else PHASE_PARAMETERS

    def direction(self, options: Options) -> Direction:
        return Direction.MAXIMIZE if options["experiment"] == Experiment.DISTANCE else Direction.MINIMIZE

    def fitness_range(self, options: Options) -> tuple[float, float]:
        if options["experiment"] == Experiment.DISTANCE:
            return -DISTANCE_RANGE_M, DISTANCE_RANGE_M  # backwards is possible, if poor
        return 0.0, VERTICAL_RANGE_MM

    def fitness_unit(self, options: Options) -> str:
        return "m" if options["experiment"] == Experiment.DISTANCE else "mm"

    def trial_seconds_range(self, options: Options) -> tuple[float, float]:
        low = MIN_DISTANCE_TRIAL_SECONDS if options["experiment"] == Experiment.DISTANCE else MIN_VERTICAL_TRIAL_SECONDS
        return low, MAX_TRIAL_SECONDS

    def fitness_name(self, options: Options) -> str:
        """The key of a trial's raw report that is its fitness."""
        return "distance_m" if options["experiment"] == Experiment.DISTANCE else "vertical_deviation_mm"

    def surrogate_distance(self, options: Options) -> Distance:
        # Every coordinate spans [0, 1].  A phase of 0.99 is really next to 0.01;
        # the scaled Euclidean distance the issue asks for ignores that.
        return ScaledEuclideanDistance([1.0] * len(self.evolved_parameters(options)))

    def omega_max(self, options: Options) -> float:
        if options["experiment"] == Experiment.DISTANCE:
            return options["omega_max"]
        return omega_max_for_froude(options["froude"], options["mode"])

    def gait(self, genome: Any, options: Options) -> Gait:
        """The full gait a board runs: the genome, completed by the experiment's fixed values."""
        values = self.validate_genome(genome, options)
        params = tuple(values) if options["experiment"] == Experiment.DISTANCE else (*MODES[options["mode"]], *values)
        return Gait(tuple(float(v) for v in params), self.omega_max(options))

    def decode(self, genome: Any, options: Options) -> list[dict[str, Any]]:
        gait = self.gait(genome, options)
        rows = []
        for name, value in zip(GAIT_PARAMETERS, gait.params):
            if name.startswith("omega"):
                physical, unit = max(value, OMEGA_FLOOR_FRACTION) * gait.omega_max, "rad/s"
            elif name.startswith("phi"):
                physical, unit = value * SEGMENT_RAD, "rad"
            else:
                physical, unit = value, "of a step"
            rows.append({"parameter": name, "genome": value, "physical": physical, "unit": unit})
        return rows

    def details(self, options: Options) -> dict[str, Any]:
        return {"omega_max": self.omega_max(options), "evolved_parameters": list(self.evolved_parameters(options)),
                "fitness": self.fitness_name(options), "leg_length_m": LEG_LENGTH_M}


def _number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"kind_options.{name} must be a finite number, got {value!r}")
    return float(value)


def validate_gait_params(params: Any) -> tuple[float, ...]:
    """Seven numbers in [0, 1], as a board receives them; GenomeError otherwise."""
    return tuple(RealVectors(len(GAIT_PARAMETERS), 0.0, 1.0).validate(params, "gait"))


KIND = AsguardGait()

__all__ = ["KIND", "KIND_NAME", "TRIAL_VARIATIONS", "Gait", "GaitProfile", "GenomeError", "ReferenceAngles", "omega_max_for_froude"]
