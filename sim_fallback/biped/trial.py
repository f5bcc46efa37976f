"""A simulated trial of the five-link biped under its FSM brain (seed sections 3.3, 4.1, 4.2).

    result = simulate_trial(WALK_KIND, genome, 6.0)       # test case 1: metres walked on 500 J
    result = simulate_trial(BALANCE_KIND, genome, 3.6)    # test case 2: 1 / integrated deviation
    result.fitness, result.raw["end"], result.replay      # replay only with record=True

Each 5 ms control step (seed 4.1): read the five absolute link angles and
rates, let ``BipedController`` (the FSM, eq. 6) request torques, pass them
through the robot's limits (200 Nm; 3000 Nm/s, i.e. 15 Nm per step, from
the torque the actuator delivered last step), hold the actual torques for
the step (zero-order hold) while MuJoCo takes ``PHYSICS_SUBSTEPS`` steps.

Energy: E = integral of sum_i |tau_i omega_i| dt, with omega_i the
velocity of the joint actuator i drives (relative hip and knee rates, the
torso's absolute rate for the posture actuator).  The torque is constant
over a step, so each step adds sum_i |tau_i dq_i| with dq_i that joint's
displacement over the step: exactly the work the held torque did (a joint
reversing within one 5 ms step is the only thing this nets out).  With
gravity off it equals the kinetic energy gained to the integrator's
accuracy (0.5 % for implicitfast at 1 ms, 1e-9 for RK4; the tests).

A fall (either test case) is any of: the hip below ``FALL_HIP_HEIGHT_M``
(a deep squat at most; sitting down or collapsing), the torso beyond
``FALL_TORSO_RAD`` from upright, or a knee within ``KNEE_FLOOR_M`` of the
floor (kneeling).  The model lets only the feet touch the floor, so these
stand in for the torso or a knee hitting it; each is checked at every
control step.

Test case 1 ends at a fall, when 500 J are used, or at the time limit; the
fitness is the hip's forward (x) displacement then.  Test case 2 applies
three impulses (eq. 5: dqdot = M^-1 J^T p at the point hit) and scores
1 / (floor + integral from 0.6 s of the RMS deviation from the desired
posture); once 500 J are used the actuators give no torque, and a fall
ends the trial with the time left counted at ``FALL_DEVIATION_RAD``.

The robot starts at rest in a stance with both feet on the floor; the trial
is deterministic, so ``seed`` (part of every backend's trial call) changes
nothing.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import mujoco
import numpy as np

from robot_kinds import biped as kinds
from robot_kinds.biped import (
    ACTUATORS,
    BALANCE_DESIRED_ANGLES,
    balance_fitness,
    BALANCE_KIND,
    BALANCE_PERTURBATION_TIMES_S,
    BALANCE_PUSH_IMPULSES_NS,
    BALANCE_PUSH_LINKS,
    BALANCE_PUSH_OFFSETS_M,
    BALANCE_SCORING_FROM_S,
    ENERGY_BUDGET_J,
    LINKS,
    TIME_STEP_S,
    TORQUE_LIMIT_NM,
    TORQUE_RATE_LIMIT_NM_S,
    WALK_KIND,
    BipedController,
    Fsm,
    posture_deviation,
)

from . import model as biped

# --- Starting stances (ours): link angles in robot_kinds.biped.LINKS order -------------------
# Test case 1: a short step, leg 2 in front, so the reference sequence
# (leg 1 swings first) starts by vaulting over leg 2.  Knees bent 0.05 rad.
WALK_START_ANGLES = (-0.15, -0.10, 0.15, 0.10, 0.0)
# Test case 2 (Fig. 7, left): both feet down, leg 1 (to be lifted) a little ahead.
BALANCE_START_ANGLES = (0.05, 0.08, -0.05, -0.08, 0.0)

# --- Falls and the balance penalty (ours) ------------------------------------------------------
FALL_HIP_HEIGHT_M = 0.5  # standing straight the hip is at 0.795 m
FALL_TORSO_RAD = 1.0
KNEE_FLOOR_M = 0.05  # the thigh's drawn radius
FALL_DEVIATION_RAD = math.pi / 2  # balance: each second after a fall counts as this deviation

PROGRESS_EVERY_S = 0.5
RECORD_EVERY_STEPS = 4  # 20 ms: a 50 Hz replay
ABORT_CHECK_EVERY_STEPS = 20  # 0.1 simulated s, a few ms of wall time
MAX_TORQUE_CHANGE_NM = TORQUE_RATE_LIMIT_NM_S * TIME_STEP_S  # 15 Nm per 5 ms step


class TrialInterrupted(Exception):
    """The trial's abort event was set; nothing is measured."""


@dataclass(frozen=True)
class BipedTrialResult:
    fitness: float
    raw: dict[str, Any]  # plain JSON: what the trial measured (see simulate_trial)
    replay: dict[str, Any] | None = None  # ~50 Hz angles, states and hip path when record=True


# ---- the robot in MuJoCo -----------------------------------------------------------------------


class BipedBody:
    """One biped in MuJoCo: placed in a stance, read as link angles, stepped with limited, held torques.

    ``torques`` are the actual torques of the last control step (ACTUATORS
    order), ``energy_j`` the actuators' work so far (see the module doc).
    """

    def __init__(self, model: mujoco.MjModel | None = None) -> None:
        self.model = model if model is not None else biped.biped_model()
        self.data = mujoco.MjData(self.model)
        self.at = biped.Layout.of(self.model)
        if self.at.actuators != tuple(range(len(ACTUATORS))):
            raise ValueError("the MJCF must list the actuators in robot_kinds.biped.ACTUATORS order")
        self.torques = [0.0] * len(ACTUATORS)
        self.energy_j = 0.0
        self.powered = True
        self._nstep = max(1, round(TIME_STEP_S / self.model.opt.timestep))

    def place(self, link_angles: Sequence[float], clearance_m: float = 0.0) -> None:
        """At rest in a posture (absolute link angles), hip at x = 0, the lowest foot ``clearance_m`` above the floor."""
        data, at = self.data, self.at
        mujoco.mj_resetData(self.model, data)
        for joint, angle in biped.joint_angles(tuple(link_angles)).items():
            data.qpos[int(self.model.jnt_qposadr[self.model.joint(joint).id])] = angle
        shank_1, thigh_1, thigh_2, shank_2, _ = link_angles
        lowest = max(biped.foot_below_hip(thigh_1, shank_1)[1], biped.foot_below_hip(thigh_2, shank_2)[1])
        data.qpos[at.root_z] = lowest + clearance_m
        mujoco.mj_forward(self.model, data)

    @property
    def hip(self) -> tuple[float, float]:
        return float(self.data.qpos[self.at.root_x]), float(self.data.qpos[self.at.root_z])

    def link_state(self) -> tuple[list[float], list[float], float, float]:
        """(absolute link angles, their rates, hip x, hip z), angles in LINKS order."""
        q, v, at = self.data.qpos.tolist(), self.data.qvel.tolist(), self.at
        (h1, h2), (k1, k2), t = at.hip, at.knee, at.torso
        thigh_1, thigh_2 = q[t] + q[h1], q[t] + q[h2]
        rate_thigh_1, rate_thigh_2 = v[t] + v[h1], v[t] + v[h2]
        angles = [thigh_1 + q[k1], thigh_1, thigh_2, thigh_2 + q[k2], q[t]]
        rates = [rate_thigh_1 + v[k1], rate_thigh_1, rate_thigh_2, rate_thigh_2 + v[k2], v[t]]
        return angles, rates, q[at.root_x], q[at.root_z]

    def control_step(self, requested: Sequence[float]) -> list[float]:
        """One 5 ms step: limit the requested torques (seed 4.1), hold them while the physics steps; returns the actual torques."""
        torques = self.torques
        if self.powered:
            for i, want in enumerate(requested):
                want = TORQUE_LIMIT_NM if want > TORQUE_LIMIT_NM else (-TORQUE_LIMIT_NM if want < -TORQUE_LIMIT_NM else want)
                change = want - torques[i]
                if change > MAX_TORQUE_CHANGE_NM:
                    change = MAX_TORQUE_CHANGE_NM
                elif change < -MAX_TORQUE_CHANGE_NM:
                    change = -MAX_TORQUE_CHANGE_NM
                torques[i] += change
        data, actuated = self.data, self.at.actuated
        data.ctrl[:] = torques
        before = data.qpos.tolist()
        mujoco.mj_step(self.model, data, nstep=self._nstep)
        after = data.qpos.tolist()
        self.energy_j += sum(abs(tau * (after[j] - before[j])) for tau, j in zip(torques, actuated))
        return list(torques)

    def cut_power(self) -> None:
        """The energy is spent (test case 2): from now on every actuator delivers zero torque."""
        self.powered = False
        self.torques = [0.0] * len(ACTUATORS)

    def link_point(self, link: str, offset_m: float) -> np.ndarray:
        """World position of the point ``offset_m`` along a link from its proximal joint (up the torso, down a leg)."""
        body = self.model.body(_link_body(link)).id
        local = np.array([0.0, 0.0, offset_m if link == "torso" else -offset_m])
        return self.data.xpos[body] + self.data.xmat[body].reshape(3, 3) @ local

    def apply_impulse(self, link: str, offset_m: float, impulse_xz: tuple[float, float]) -> list[float]:
        """Seed eq. 5: dqdot = M^-1 J^T p, the impulse p (N s, world x and z) at a point of a link; returns that point (x, z)."""
        model, data = self.model, self.data
        mujoco.mj_forward(model, data)  # positions, the Jacobian and M's factor for this very instant
        point = self.link_point(link, offset_m)
        jacp = np.zeros((3, model.nv))
        mujoco.mj_jac(model, data, jacp, None, point, model.body(_link_body(link)).id)
        generalized = jacp.T @ np.array([impulse_xz[0], 0.0, impulse_xz[1]])
        change = np.zeros(model.nv)
        mujoco.mj_solveM(model, data, change.reshape(1, -1), generalized.reshape(1, -1))
        data.qvel[:] += change
        return [float(point[0]), float(point[2])]


def _link_body(link: str) -> str:
    if link == "torso":
        return biped.TORSO_BODY
    kind, leg = link.split("_")
    return biped.thigh_body(int(leg)) if kind == "thigh" else biped.shank_body(int(leg))


def fallen(angles: Sequence[float], hip_z: float) -> bool:
    """The module doc's fall rule on one posture (angles in LINKS order)."""
    if hip_z < FALL_HIP_HEIGHT_M or abs(angles[4]) > FALL_TORSO_RAD:
        return True
    return min(math.cos(angles[1]), math.cos(angles[2])) * biped.THIGH_LENGTH_M > hip_z - KNEE_FLOOR_M


# ---- the trial ------------------------------------------------------------------------------


@dataclass
class _Recorder:
    """The 50 Hz replay the web page draws (joint angles over time, a stick figure)."""

    t: list[float] = field(default_factory=list)
    angles: dict[str, list[float]] = field(default_factory=lambda: {link: [] for link in LINKS})
    state: list[int] = field(default_factory=list)
    # With record_state_changes only (the benchmark's; a daemon posts the replay, and a chattering FSM's changes
    # would fill the result's 64 KB): every change of the active state at control-step resolution, [t_s, 1-based
    # state], from [0, 1].  An FSM that switches every 5 ms step (time-sharing its states' gains) looks like one
    # state at 50 Hz.  (The 50 Hz ``state`` column is the state before each sampled step's controller call.)
    state_changes: list[list[float]] | None = None
    hip_x: list[float] = field(default_factory=list)
    hip_z: list[float] = field(default_factory=list)

    def add(self, t: float, angles: Sequence[float], state: int, hip_x: float, hip_z: float) -> None:
        self.t.append(round(t, 6))
        for link, angle in zip(LINKS, angles):
            self.angles[link].append(angle)
        self.state.append(state + 1)
        self.hip_x.append(hip_x)
        self.hip_z.append(hip_z)

    def as_dict(self, pushes: list[dict[str, Any]]) -> dict[str, Any]:
        return {
            "t": self.t,
            "angles": self.angles,
            "state": self.state,
            **({"state_changes": self.state_changes} if self.state_changes is not None else {}),
            "hip_x": self.hip_x,
            "hip_z": self.hip_z,
            "pushes": pushes,
            "lengths_m": {"thigh": biped.THIGH_LENGTH_M, "shank": biped.SHANK_LENGTH_M, "torso": biped.HEAD_TOP_M},
        }


MAX_START_JITTER_RAD = 0.2  # beyond ~11 degrees a start pose is a different experiment


class _Trial:
    """One trial in control steps: the loop of the module doc, and what it measured."""

    def __init__(
        self, kind: str, fsm: Fsm, trial_seconds: float, record: bool, start_angles: Sequence[float] | None = None, push_scale: float = 1.0,
        energy_weight: float = 0.0,
    ) -> None:
        self.kind, self.fsm, self.push_scale, self.energy_weight = kind, fsm, push_scale, energy_weight
        self.balance = kind == BALANCE_KIND
        self.controller = BipedController(fsm)
        self.body = BipedBody()
        self.body.place(start_angles if start_angles is not None else (BALANCE_START_ANGLES if self.balance else WALK_START_ANGLES))
        self.total_steps = round(trial_seconds / TIME_STEP_S)
        self.scoring_from = round(BALANCE_SCORING_FROM_S / TIME_STEP_S)
        self.push_steps = {round(t / TIME_STEP_S): k for k, t in enumerate(BALANCE_PERTURBATION_TIMES_S)} if self.balance else {}
        self.recorder = _Recorder() if record else None
        self.start_x = self.body.hip[0]
        self.hip_x = self.start_x
        self.visited: dict[int, None] = {0: None}  # an insertion-ordered set of 0-based states
        self.pushes: list[dict[str, Any]] = []
        self.deviation_integral = 0.0  # rad s, test case 2
        self.energy_exhausted_s: float | None = None
        self.end, self.step = "time", 0

    def run(self, progress: Callable[[float], None] | None, abort: threading.Event | None) -> None:
        # The hot loop: one state read and one controller call per 5 ms step.
        dt, body, recorder = TIME_STEP_S, self.body, self.recorder
        step_controller, control_step, link_state = self.controller.step, body.control_step, body.link_state
        progress_every = round(PROGRESS_EVERY_S / dt)
        state, step = 0, 0
        while True:
            if abort is not None and step % ABORT_CHECK_EVERY_STEPS == 0 and abort.is_set():
                raise TrialInterrupted(f"{self.kind} trial aborted at {step * dt:.3f} s")
            if step in self.push_steps:
                self._push(step)
            angles, rates, self.hip_x, hip_z = link_state()
            if recorder is not None and step % RECORD_EVERY_STEPS == 0:
                recorder.add(step * dt, angles, state, self.hip_x, hip_z)
            if self._ends(step, angles, hip_z):
                break
            if progress is not None and step and step % progress_every == 0:
                progress(step * dt)
            torques = step_controller(angles, rates)
            if recorder is not None and recorder.state_changes is not None and torques.state != state:
                recorder.state_changes.append([round(step * dt, 6), torques.state + 1])  # active from this step on
            state = torques.state
            self.visited[state] = None
            control_step(torques.requested)
            step += 1
        self.step = step
        if progress is not None:
            progress(step * dt)

    def _push(self, step: int) -> None:
        """Test case 2's k-th impulse (eq. 5), at the start of its step: the controller sees its effect at once."""
        k = self.push_steps[step]
        impulse = (self.push_scale * BALANCE_PUSH_IMPULSES_NS[k][0], self.push_scale * BALANCE_PUSH_IMPULSES_NS[k][1])
        point = self.body.apply_impulse(BALANCE_PUSH_LINKS[k], BALANCE_PUSH_OFFSETS_M[k], impulse)
        self.pushes.append({"t_s": round(step * TIME_STEP_S, 6), "link": BALANCE_PUSH_LINKS[k], "point_xz_m": point, "impulse_ns": list(impulse)})

    def _ends(self, step: int, angles: Sequence[float], hip_z: float) -> bool:
        """Score this instant (test case 2) and say whether the trial ends here, setting ``end``."""
        body = self.body
        if fallen(angles, hip_z):
            self.end = "fall"
            return True
        if self.balance:
            if self.scoring_from <= step < self.total_steps:
                self.deviation_integral += posture_deviation(angles, BALANCE_DESIRED_ANGLES) * TIME_STEP_S
            if body.powered and body.energy_j >= ENERGY_BUDGET_J:
                body.cut_power()  # test case 2 goes on unpowered: the robot should not have spent it
                self.energy_exhausted_s = round(step * TIME_STEP_S, 6)
        elif body.energy_j >= ENERGY_BUDGET_J:
            self.end = "energy"
            return True
        return step >= self.total_steps

    def result(self) -> BipedTrialResult:
        raw: dict[str, Any] = {
            "distance_m": self.hip_x - self.start_x,
            "energy_j": self.body.energy_j,
            "duration_s": self.step * TIME_STEP_S,
            "end": self.end,
            "fallen": self.end == "fall",
            "state_count": len(self.fsm.states),
            "states_visited": [s + 1 for s in self.visited],
            "transitions_taken": self.controller.interpreter.transitions_taken,
        }
        if self.balance:
            integral = self.deviation_integral
            if self.end == "fall":  # the time left counts at a deviation worse than any standing
                integral += FALL_DEVIATION_RAD * (self.total_steps - max(self.step, self.scoring_from)) * TIME_STEP_S
            raw.update(integrated_deviation_rad_s=integral, pushes=self.pushes, energy_exhausted_s=self.energy_exhausted_s)
            fitness = balance_fitness(integral, self.body.energy_j, self.energy_weight)
        else:
            fitness = raw["distance_m"]  # seed 4.1: the length walked on 500 J, within the time limit
        replay = self.recorder.as_dict(self.pushes) if self.recorder is not None else None
        return BipedTrialResult(fitness=float(fitness), raw=raw, replay=replay)


def simulate_trial(
    kind: str,
    genome: dict,
    trial_seconds: float,
    seed: int = 0,
    record: bool = False,
    progress: Callable[[float], None] | None = None,
    abort: threading.Event | None = None,
    start_jitter_rad: float = 0.0,
    push_scale: float = 1.0,
    energy_weight: float = 0.0,
    record_state_changes: bool = False,
) -> BipedTrialResult:
    """One trial of an FSM genome (canonical JSON) on the biped; raises GenomeError for a bad genome, TrialInterrupted on ``abort``.

    ``raw``: distance_m (hip's forward displacement), energy_j, duration_s,
    end ("energy", "time" or "fall"), fallen, state_count, states_visited
    (1-based, in order of first visit), transitions_taken; for balance also
    integrated_deviation_rad_s (the fitness's integral, a fall's penalty
    included), pushes (those applied: t_s, link, point_xz_m, impulse_ns) and
    energy_exhausted_s (None if the budget lasted).  ``progress(seconds)``
    is called every PROGRESS_EVERY_S simulated seconds and at the end.
    The trial is deterministic.  With ``start_jitter_rad`` > 0 each start
    link angle is moved by a uniform draw from [-jitter, jitter], drawn from
    ``seed``: a fresh start pose per seed, to see whether a gait is robust
    or only fits the one start it was evolved from.  ``seed`` changes nothing
    without it.  ``push_scale`` multiplies test case 2's impulses (the
    benchmark's question of whether harder pushes make added states pay);
    the kind's trials use 1.  ``energy_weight``: balance's kind_options.energy_weight
    (robot_kinds.biped.balance_fitness), 0 for the seed's fitness.
    ``record_state_changes`` (with ``record``): the replay also holds
    ``state_changes``, every change of the active state, [t_s, state].
    """
    if kind not in (WALK_KIND, BALANCE_KIND):
        raise ValueError(f"not a biped kind: {kind!r}")
    if not (math.isfinite(trial_seconds) and trial_seconds > 0):
        raise ValueError(f"trial_seconds must be positive, got {trial_seconds!r}")
    if not (math.isfinite(start_jitter_rad) and 0.0 <= start_jitter_rad <= MAX_START_JITTER_RAD):
        raise ValueError(f"start_jitter_rad must be in [0, {MAX_START_JITTER_RAD}], got {start_jitter_rad!r}")
    if not (math.isfinite(push_scale) and push_scale >= 0.0):
        raise ValueError(f"push_scale must be a finite number >= 0, got {push_scale!r}")
    robot_kind = kinds.BALANCE if kind == BALANCE_KIND else kinds.WALK
    start = None
    if start_jitter_rad > 0:
        nominal = BALANCE_START_ANGLES if kind == BALANCE_KIND else WALK_START_ANGLES
        jitter = np.random.default_rng(np.random.SeedSequence([seed & 0xFFFFFFFF, 0xB1]))
        start = tuple(a + float(jitter.uniform(-start_jitter_rad, start_jitter_rad)) for a in nominal)
    robot_kind.parse_options({"energy_weight": energy_weight} if energy_weight else None)  # its range, as a run's
    if record_state_changes and not record:
        raise ValueError("record_state_changes needs record=True: the changes are part of the replay")
    trial = _Trial(kind, robot_kind.genome_space({}).parse(genome), trial_seconds, record, start, push_scale, energy_weight)
    if record_state_changes:
        trial.recorder.state_changes = [[0.0, 1]]
    trial.run(progress, abort)
    return trial.result()


__all__ = ["BipedBody", "BipedTrialResult", "TrialInterrupted", "fallen", "simulate_trial"]
