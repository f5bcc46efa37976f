"""A simulated trial of the AsGuard-like rover: the gait controller, the IMU and the ground truth.

    sim = RoverSimulation(gait, RoverSettings(), seed=3)   # the board emulator's view: in steps
    while not sim.finished:
        for sample_index, vertical_acceleration, roll_angle in sim.advance(0.02):
            ...                                            # stream IMU_TELEMETRY
    trial = sim.result()

    trial = simulate_trial(gait, seconds=10.0)             # the same in one call

Timeline: wheels are placed at their initial reference angles
(``gait.initial_angles()``) with the robot just clear of the ground, and
the servos hold those angles for ``DROP_SETTLE_SECONDS`` while it lands.
(The seed drove the wheels there slowly, eq. 2.3, because it could not place
them; we can, before the drop.)  Then the timed trial starts at t = 0.

Each 2 ms step: ``ReferenceAngles`` gives every wheel its commanded speed
and reference angle (seed 2.1.6), the wheel servos track them (model.py),
MuJoCo steps, and the IMU is sampled.  After ``mj_step`` the derived
quantities (sensors, positions, COM) describe the state at the step's start,
so sample n is the robot at t = n * timestep.

What is measured:
* ground truth: the whole-robot COM height and the IMU point's height every
  10 ms (the seed's iteration), eq. 2.5 over t >= ``SETTLE_SECONDS``;
* what a board would report: the IMU point's vertical acceleration, gravity
  removed, averaged over each IMU period (its world-z velocity change divided
  by the period: an IMU's averaging decimation, rotated to the world frame
  with a perfect attitude), plus white noise and bias from
  ``numpy.random.default_rng(seed)``, through ``VerticalDeviationFilter``
  (robot_kinds/asguard_imu.py).  Point samples of MuJoCo's acceleration
  alias the legs' impact chatter (10-250 Hz, 4-5 m/s^2 rms even in a slow
  trot): sampled every other 1 ms step they read a trot 46 % high.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from robot_kinds.asguard_gait import TRIAL_SECONDS_DEFAULT, TRIAL_VARIATIONS, WHEELS, Gait, ReferenceAngles
from robot_kinds.asguard_imu import RECORD_PERIOD_S, SETTLE_SECONDS, VerticalDeviationFilter, mean_absolute_deviation_mm

from . import model as rover

DROP_SETTLE_SECONDS = 0.5  # landing and holding the initial angles; not part of the timed trial
DROP_CLEARANCE_M = 0.003  # the lowest foot starts this far above the ground


@dataclass(frozen=True)
class TrialVariation:
    """What differs from one trial to the next on a real rover, drawn from the trial's seed (issue 27).

    The simulator is otherwise deterministic per gait, which flatters every
    model-based optimizer.  Each source is one draw per trial, from a stream
    of its own (the IMU's noise keeps its stream), so ``seed`` alone decides
    a trial:

    * ``heading_sd_deg``: the operator sets the rover down by eye; distance is
      measured along the course (+x), so a heading error both shortens it and
      lets a curving gait drift;
    * ``friction_range``: the ground's Coulomb friction, uniform in the range
      (a lab floor, dust, a worn foot: the seed's 0.3 give or take a fifth);
    * ``motor_gain_sd``: each wheel servo's stiffness and damping (KP, KV),
      scaled by one normal factor per wheel: motors and their drivers differ;
    * ``motor_gain_mean``: that factor's mean, 1 but for a rover whose motors
      are not the model's (bench/sim_informed.py's reality gap);
    * ``start_angle_sd_rad``: each wheel's starting angle off its reference,
      as an encoder zeroed by hand is.
    """

    heading_sd_deg: float = 0.0
    friction_range: tuple[float, float] = (rover.FOOT_FRICTION, rover.FOOT_FRICTION)
    motor_gain_sd: float = 0.0
    motor_gain_mean: float = 1.0
    start_angle_sd_rad: float = 0.0


# kind_options.trial_variation -> the magnitudes (robot_kinds/asguard_gait.py names them; the sizes are the simulator's)
VARIATIONS: dict[str, TrialVariation | None] = {
    "none": None,
    "lab": TrialVariation(heading_sd_deg=3.0, friction_range=(0.24, 0.36), motor_gain_sd=0.10, start_angle_sd_rad=0.05),
}
assert set(VARIATIONS) == set(TRIAL_VARIATIONS)


@dataclass(frozen=True)
class RoverSettings:
    timestep: float = rover.TIMESTEP_S
    imu_rate_hz: float = 500.0  # the board's IMU sampling
    imu_noise_sd: float = 0.02  # m/s^2, white, on vertical acceleration
    imu_bias: float = 0.0  # m/s^2
    imu_mount: str = "com"  # where the IMU sits (model.IMU_MOUNTS): at the robot's COM, or mid main body
    telemetry_rate_hz: float = 250.0  # IMU_TELEMETRY frames
    fall_roll_rad: float = 1.2  # the main body tilted beyond this: FALLEN
    variation: TrialVariation | None = None  # None: every trial of a gait the same but for the IMU's noise

    @classmethod
    def for_variation(cls, name: str) -> "RoverSettings":
        """The settings for a kind_options.trial_variation name ("none", "lab")."""
        return cls(variation=VARIATIONS[name])


@dataclass
class RoverTrial:
    distance_m: float  # forward displacement of the main body along +x over the timed trial
    com_deviation_mm: float  # ground truth, eq. 2.5 on the whole-robot COM height (10 ms samples, t >= SETTLE_SECONDS)
    imu_point_deviation_mm: float  # ground truth at the IMU's mounting point (main body)
    imu_deviation_mm: float  # what the board reports: the simulated IMU through VerticalDeviationFilter
    fallen: bool
    seconds: float  # timed seconds simulated (less than asked if the robot fell)
    com_heights: list[tuple[float, float]] | None  # (t, z) every 10 ms if record=True
    # (sample_index, vertical_acceleration, roll_angle) if record=True: the IMU sample's index from the
    # trial's start (t = index / imu_rate_hz), the board's noisy reading (m/s^2, g removed), the roll joint (rad)
    telemetry: list[tuple[int, float, float]] | None


@dataclass(frozen=True)
class StepSchedule:
    """The settings as whole numbers of simulation steps (pure: no MuJoCo)."""

    steps_per_imu_sample: int
    imu_samples_per_telemetry: int
    steps_per_record: int  # the seed's 10 ms
    settle_steps: int  # DROP_SETTLE_SECONDS

    @classmethod
    def from_settings(cls, settings: RoverSettings) -> "StepSchedule":
        dt = settings.timestep
        if not (0 < dt <= RECORD_PERIOD_S):
            raise ValueError(f"timestep must be in (0, {RECORD_PERIOD_S}] s, got {dt}")
        return cls(
            steps_per_imu_sample=_whole(1.0 / (settings.imu_rate_hz * dt), "IMU period / timestep"),
            imu_samples_per_telemetry=_whole(settings.imu_rate_hz / settings.telemetry_rate_hz, "IMU rate / telemetry rate"),
            steps_per_record=_whole(RECORD_PERIOD_S / dt, "10 ms / timestep"),
            settle_steps=round(DROP_SETTLE_SECONDS / dt),
        )


def _whole(ratio: float, what: str) -> int:
    count = round(ratio)
    if count < 1 or abs(ratio - count) > 1e-6 * max(1.0, ratio):
        raise ValueError(f"{what} must be a whole number >= 1, got {ratio:g}")
    return count


@dataclass(frozen=True)
class _Indices:
    """Where the rover's quantities sit in MjData's arrays (looked up once per model)."""

    wheel_qpos: tuple[int, ...]
    wheel_actuators: tuple[int, ...]
    main_body: int
    imu_site: int
    imu_vertical_velocity: int  # sensordata index of the IMU point's world-z velocity
    roll_angle: int  # sensordata index

    @classmethod
    def of(cls, model: mujoco.MjModel) -> "_Indices":
        def sensor(name: str) -> int:
            return int(model.sensor_adr[model.sensor(name).id])

        return cls(
            wheel_qpos=tuple(int(model.jnt_qposadr[model.joint(rover.wheel_joint(w)).id]) for w in WHEELS),
            wheel_actuators=tuple(model.actuator(rover.wheel_actuator(w)).id for w in WHEELS),
            main_body=model.body(rover.ROBOT_BODY).id,
            imu_site=model.site(rover.IMU_SITE).id,
            imu_vertical_velocity=sensor(rover.IMU_VELOCITY_SENSOR) + 2,
            roll_angle=sensor(rover.ROLL_ANGLE_SENSOR),
        )


class RoverSimulation:
    """A trial in steps, for the board emulator: it can stream telemetry and stop on an abort.

    ``advance`` runs whole steps up to the requested time (fractions carry
    over), stops early when the duration is reached or the robot falls, and
    returns the telemetry produced meanwhile.  ``result()`` may be called at
    any time (an aborted trial reports what it has); it does not change the
    simulation.
    """

    def __init__(
        self,
        gait: Gait,
        settings: RoverSettings = RoverSettings(),
        seed: int = 0,
        seconds: float = TRIAL_SECONDS_DEFAULT,
        record: bool = False,
    ) -> None:
        self.gait = gait
        self.settings = settings
        self.schedule = StepSchedule.from_settings(settings)
        self.record = record
        self._model = rover.rover_model(settings.timestep, settings.imu_mount)
        self._start_heading, self._start_offsets = 0.0, dict.fromkeys(WHEELS, 0.0)
        if settings.variation is not None:
            self._model = self._varied_model(settings.variation, seed)
        self._data = mujoco.MjData(self._model)
        self._at = _Indices.of(self._model)
        self._dt = settings.timestep
        self._total_steps = round(seconds / self._dt)
        self._steps = 0
        self._requested_seconds = 0.0
        self._reference = ReferenceAngles(gait)
        self._filter = VerticalDeviationFilter.for_gait(gait, settings.imu_rate_hz)
        imu_samples = self._total_steps // self.schedule.steps_per_imu_sample + 1
        rng = np.random.default_rng(seed)
        # Drawn up front (one array, the seed alone decides it); bias added once here.
        self._imu_error = (rng.normal(0.0, settings.imu_noise_sd, imu_samples) + settings.imu_bias).tolist()
        self._imu_samples = 0
        self._telemetry_sum = 0.0  # IMU samples of the telemetry frame being filled
        self._cos_fall = math.cos(settings.fall_roll_rad)
        self.fallen = False
        self._com_heights: list[tuple[float, float]] = []
        self._imu_heights: list[float] = []
        self._telemetry: list[tuple[int, float, float]] = []
        self._land()
        self._start_x = float(self._data.qpos[0])
        self._imu_previous_velocity = float(self._data.sensordata[self._at.imu_vertical_velocity])

    def _varied_model(self, variation: TrialVariation, seed: int) -> mujoco.MjModel:
        """A copy of the cached model with this trial's ground and motors; also draws its start heading and wheel angles."""
        rng = np.random.default_rng(np.random.SeedSequence([seed & 0xFFFFFFFF, 0xA56]))
        model = copy.deepcopy(self._model)  # 0.5 ms; the cached one is every other trial's
        model.geom_friction[:, 0] = rng.uniform(*variation.friction_range)  # MuJoCo takes the larger of a pair: all alike
        for actuator in _Indices.of(model).wheel_actuators:
            gain = max(0.5, variation.motor_gain_mean + variation.motor_gain_sd * rng.standard_normal())
            model.actuator_gainprm[actuator, 0] *= gain
            model.actuator_biasprm[actuator, 1:3] *= gain
        self._start_heading = math.radians(variation.heading_sd_deg) * rng.standard_normal()
        self._start_offsets = {wheel: variation.start_angle_sd_rad * rng.standard_normal() for wheel in WHEELS}
        return model

    @property
    def elapsed(self) -> float:
        """Timed seconds simulated so far."""
        return self._steps * self._dt

    @property
    def finished(self) -> bool:
        """The trial is over: its duration is reached or the robot fell."""
        return self.fallen or self._steps >= self._total_steps

    def _land(self) -> None:
        """Place the wheels at their initial angles just above the ground and hold them while the robot lands."""
        data, angles = self._data, self.gait.initial_angles()
        for wheel, qpos, actuator in zip(WHEELS, self._at.wheel_qpos, self._at.wheel_actuators):
            # An encoder zeroed off true: the wheel holds (and later tracks) its reference plus that offset.
            data.qpos[qpos] = data.ctrl[actuator] = angles[wheel] + self._start_offsets[wheel]  # zero commanded speed: hold
        data.qpos[2] = max(rover.lowest_foot_depth(data.qpos[q]) for q in self._at.wheel_qpos) + DROP_CLEARANCE_M
        if self._start_heading:
            data.qpos[3:7] = (math.cos(self._start_heading / 2), 0.0, 0.0, math.sin(self._start_heading / 2))  # a yaw about z
        mujoco.mj_forward(self._model, data)
        for _ in range(self.schedule.settle_steps):
            mujoco.mj_step(self._model, data)

    def advance(self, seconds: float) -> list[tuple[int, float, float]]:
        """Simulate up to ``seconds`` more; returns the telemetry samples produced meanwhile."""
        self._requested_seconds += seconds
        target = min(self._total_steps, round(self._requested_seconds / self._dt))
        produced: list[tuple[int, float, float]] = []
        if target > self._steps and not self.finished:
            self._run_steps(target, produced)
        if self.record:
            self._telemetry.extend(produced)
        return produced

    def _run_steps(self, target: int, produced: list[tuple[int, float, float]]) -> None:
        # The hot loop: locals only, no per-step allocation beyond what ReferenceAngles does.
        model, data, at, schedule = self._model, self._data, self._at, self.schedule
        ctrl, sensordata, subtree_com, site_xpos, xmat = data.ctrl, data.sensordata, data.subtree_com, data.site_xpos, data.xmat
        angles, step_reference, dt = self._reference.angles, self._reference.step, self._dt
        feedforward = rover.feedforward_ratio()
        offsets = self._start_offsets
        off_fl, off_fr, off_hl, off_hr = offsets["fl"], offsets["fr"], offsets["hl"], offsets["hr"]  # 0.0 unless varied: x + 0.0 is x
        actuator_fl, actuator_fr, actuator_hl, actuator_hr = at.wheel_actuators
        imu_every, telemetry_every, record_every = schedule.steps_per_imu_sample, schedule.imu_samples_per_telemetry, schedule.steps_per_record
        add_sample, imu_error, imu_velocity, roll_index = self._filter.add, self._imu_error, at.imu_vertical_velocity, at.roll_angle
        imu_rate, previous_velocity = self.settings.imu_rate_hz, self._imu_previous_velocity
        telemetry_sum = self._telemetry_sum
        main, imu_site, cos_fall = at.main_body, at.imu_site, self._cos_fall
        step = self._steps
        while step < target:
            fl, fr, hl, hr = angles["fl"], angles["fr"], angles["hl"], angles["hr"]
            speeds = step_reference(dt)
            # The servo targets the reference at the step's start plus the speed feed-forward.
            ctrl[actuator_fl] = fl + off_fl + feedforward * speeds["fl"]
            ctrl[actuator_fr] = fr + off_fr + feedforward * speeds["fr"]
            ctrl[actuator_hl] = hl + off_hl + feedforward * speeds["hl"]
            ctrl[actuator_hr] = hr + off_hr + feedforward * speeds["hr"]
            mujoco.mj_step(model, data)
            if step % imu_every == 0:
                index = self._imu_samples
                velocity = float(sensordata[imu_velocity])
                vertical = (velocity - previous_velocity) * imu_rate + imu_error[index]
                previous_velocity = velocity
                add_sample(vertical)
                # A telemetry frame carries the mean of its period's IMU samples (a box
                # decimation): point samples at 250 Hz alias the feet's impacts and
                # make the recomputed deviation several times too large for a trot.
                telemetry_sum += vertical
                if index % telemetry_every == telemetry_every - 1:
                    produced.append((index - telemetry_every + 1, telemetry_sum / telemetry_every, float(sensordata[roll_index])))
                    telemetry_sum = 0.0
                self._imu_samples = index + 1
            if step % record_every == 0:
                self._com_heights.append((step * dt, float(subtree_com[main, 2])))
                self._imu_heights.append(float(site_xpos[imu_site, 2]))
                if xmat[main, 8] < cos_fall:  # the body's up axis tilted beyond fall_roll_rad
                    self.fallen = True
                    step += 1
                    break
            step += 1
        self._steps = step
        self._imu_previous_velocity = previous_velocity
        self._telemetry_sum = telemetry_sum

    def result(self) -> RoverTrial:
        kept = _settled_count(self._com_heights)
        return RoverTrial(
            distance_m=float(self._data.qpos[0]) - self._start_x,
            com_deviation_mm=mean_absolute_deviation_mm([z for _, z in self._com_heights[-kept:]] if kept else []),
            imu_point_deviation_mm=mean_absolute_deviation_mm(self._imu_heights[-kept:] if kept else []),
            imu_deviation_mm=self._filter.deviation_mm(),
            fallen=self.fallen,
            seconds=self.elapsed,
            com_heights=list(self._com_heights) if self.record else None,
            telemetry=list(self._telemetry) if self.record else None,
        )


def _settled_count(samples: list[tuple[float, float]]) -> int:
    """How many trailing samples lie at t >= SETTLE_SECONDS (eq. 2.5 ignores the start from rest)."""
    return sum(1 for t, _ in samples if t >= SETTLE_SECONDS - 1e-9)


def simulate_trial(
    gait: Gait,
    seconds: float = TRIAL_SECONDS_DEFAULT,
    settings: RoverSettings = RoverSettings(),
    seed: int = 0,
    record: bool = False,
) -> RoverTrial:
    """One whole trial (seed 2.2.2: 10 s), landing excluded."""
    simulation = RoverSimulation(gait, settings, seed, seconds=seconds, record=record)
    simulation.advance(seconds)
    return simulation.result()


__all__ = ["VARIATIONS", "RoverSettings", "RoverSimulation", "RoverTrial", "StepSchedule", "TrialVariation", "simulate_trial"]
