"""Backend ``sim-maze``: the simulated tactile robot of sim_fallback/maze, run in-process.

Options (``-o key=value`` on the command line):

* ``realtime_factor`` — 0 (default) runs as fast as the CPU allows; 10 runs a
  50 s trial in 5 s of wall time, which lets tests and demos watch trials in
  flight, kill servers mid-trial, and exercise heartbeats.
* ``fail_probability`` — fault injection: this fraction of trials fails
  half-way, as a robot that tips over or loses its cable would (default 0).
* ``fault_seed`` — seed of the fault draws, so a faulty run is repeatable.
* ``placement`` — ``kept`` (default): the robot stays where its last trial
  left it, as a real robot does, so a trial that ends wedged in a corner
  leaves the next one wedged unless the run's start-pose policy moves it;
  ``seeded``: every trial starts from the random pose drawn from its trial
  seed, as if an ideal operator placed the robot afresh right before each
  trial without being asked (what ``simulate_trial`` does, and the maze
  benchmarks assume); the run's random walk is then skipped (raw says so).
* ``pose_seed`` — where a ``kept`` robot stands before its first trial: the
  random pose drawn from this seed (default 0).
* ``record`` — send the trial's path (the robot's pose every 0.25 s) and the
  maze's walls with every result (default true); the server keeps it for a
  new best only, and the page replays the best trial from it.
* ``wheel_speed``, ``battery_sag``, ``battery_trials`` — a robot that drifts
  (sim_fallback/maze/drift.py): this robot's motor speed (1 = nominal), the
  share of it a battery loses by its end, and the trials a battery lasts.
  For trying drift calibration (``noise.reference_genome``) with a fleet of
  unlike robots.
"""

from __future__ import annotations

import random
import threading
import time
from functools import lru_cache
from typing import Any

from robot_kinds import rcx_wallfollower
from robot_kinds.base import START_POSE_OPERATOR, START_POSE_RANDOM_WALK, PoseMark
from robot_clients.backend import ProgressCallback, RobotBackend, TrialAborted, TrialFailed, TrialOutcome, TrialSpec
from protocols.rcx.bridge_map import BridgeMap, load_bridge_map

PLACEMENTS = ("kept", "seeded")


def walk_plan_of(bridge: BridgeMap):
    """The random walk's numbers from bridge.nqc, for the maze simulator's copy of the brick's walk."""
    from sim_fallback.maze import WalkPlan

    minimum, spread, clear_move, clear_max = (bridge.number(name) for name in ("WALK_MOVE_MIN", "WALK_MOVE_SPREAD", "WALK_CLEAR_MOVE", "WALK_CLEAR_MAX"))
    return WalkPlan(bridge.duration_unit_ms // bridge.control_tick_ms, (minimum, minimum + spread), clear_move, clear_max)


REPLAY_MAX_POSES = 401  # a 50 s trial's every 0.25 s; a longer one is thinned to this, so its raw data stays far inside the server's 64 KiB


@lru_cache(maxsize=1)
def _maze_description() -> dict[str, Any]:
    # The same walls for every trial (about 1 KB of lists): built once; only ever serialised, never changed.
    from sim_fallback.maze.world import default_maze

    return default_maze().description()


def maze_replay(path: list[tuple[float, float, float, float]]) -> dict[str, Any]:
    """What the page draws a maze trial from: the walls, and the pose over time (cm, rad; 0.1 mm and 0.1 mrad)."""
    from sim_fallback.maze.robot import BODY_LENGTH_CM, BODY_WIDTH_CM

    if len(path) > REPLAY_MAX_POSES:
        stride = -(-(len(path) - 1) // (REPLAY_MAX_POSES - 1))
        path = path[::stride] + ([path[-1]] if (len(path) - 1) % stride else [])

    return {
        "kind": "maze-path",
        "maze": _maze_description(),
        "body_cm": [BODY_LENGTH_CM, BODY_WIDTH_CM],
        "t": [round(p[0], 2) for p in path],
        "x": [round(p[1], 2) for p in path],
        "y": [round(p[2], 2) for p in path],
        "heading": [round(p[3], 4) for p in path],
    }


class SimMazeBackend(RobotBackend):
    simulated = True  # a simulator: only a robot registered as simulated may use it
    name = "sim-maze"
    kinds = (rcx_wallfollower.KIND_NAME,)
    can_random_walk = True  # simulated with the NQC bridge's own walk numbers

    def __init__(
        self,
        realtime_factor: float = 0.0,
        fail_probability: float = 0.0,
        fault_seed: int = 0,
        wheel_speed: float = 1.0,
        battery_sag: float = 0.0,
        battery_trials: int = 100,
        placement: str = "kept",
        pose_seed: int = 0,
        record: bool = True,
    ) -> None:
        from sim_fallback.maze.drift import DriftingRobot

        self.drift = DriftingRobot(wheel_speed, battery_sag, battery_trials)  # checks its own ranges
        self.realtime_factor = realtime_factor
        self.fail_probability = fail_probability
        if self.realtime_factor < 0:
            raise ValueError("realtime_factor must be >= 0")
        if not 0.0 <= self.fail_probability <= 1.0:
            raise ValueError("fail_probability must be in [0, 1]")
        self._faults = random.Random(fault_seed)
        if placement not in PLACEMENTS:
            raise ValueError(f"placement must be one of {', '.join(PLACEMENTS)}, not {placement!r}")
        self.placement = placement
        self.pose_seed = pose_seed
        self.record = record
        self._pose: tuple[float, float, float] | None = None  # where the robot stands now (placement kept)
        self._walk_plan = walk_plan_of(load_bridge_map())

    def connect(self) -> dict[str, Any]:
        from sim_fallback.maze import default_maze

        default_maze()  # build the maze now (about 0.5 s), not inside the first trial

        return {
            "backend": self.name,
            "realtime_factor": self.realtime_factor,
            "fail_probability": self.fail_probability,
            "wheel_speed": self.drift.wheel_speed,
            "battery_sag": self.drift.battery_sag,
            "placement": self.placement,
        }

    def _start_pose(
        self, trial: TrialSpec, progress: ProgressCallback, abort: threading.Event, motor_scale: float
    ) -> tuple[tuple[float, float, float] | None, dict[str, Any]]:
        """Where this trial starts (None: the pose drawn from its seed), after the run's start-pose policy; and what to tell raw about it."""
        from sim_fallback.maze import default_maze, random_walk, trial_conditions

        world = default_maze()
        policy = trial.start_pose.policy
        report: dict[str, Any] = {"placement": self.placement, "start_pose_policy": policy}
        mark = trial.start_pose.mark if policy == START_POSE_OPERATOR else None
        if mark is not None:  # the run's pose card: the operator puts the robot on this trial's mark, whatever the placement
            placed = PoseMark.from_dict(mark)
            report["start_mark"] = placed.number
            return placed.pose, report
        if self.placement == "seeded":
            # The ideal operator places the robot last, right before the trial: a walk would change nothing it keeps.
            report["random_walk_skipped"] = policy == START_POSE_RANDOM_WALK
            return None, report
        if policy == START_POSE_OPERATOR:
            pose = None  # placed afresh: the operator's random pose is the one the trial seed draws
        else:
            if self._pose is None:
                self._pose = trial_conditions(world, self.pose_seed)[0]
            pose = self._pose
        if policy == START_POSE_RANDOM_WALK:
            seconds = trial.start_pose.walk_seconds
            progress(0.0, {"random_walk_s": seconds})
            if self.realtime_factor > 0 and abort.wait(seconds / self.realtime_factor):
                raise TrialAborted("trial aborted on request, during the random walk")
            from_pose = pose if pose is not None else trial_conditions(world, trial.trial_seed)[0]
            gains = tuple(g * motor_scale for g in trial_conditions(world, trial.trial_seed)[1])  # this trial's motors, as drifted
            pose, moves, driven_s = random_walk(world, from_pose, seconds, random.Random(trial.trial_seed), self._walk_plan, gains)
            report.update(timing={"random_walk_s": round(driven_s, 2)}, random_walk_moves=moves)
        return pose, report


    def run_trial(self, trial: TrialSpec, progress: ProgressCallback, abort: threading.Event) -> TrialOutcome:
        from sim_fallback.maze import simulate_trial

        started = time.monotonic()
        fail_at = trial.trial_seconds / 2 if self._faults.random() < self.fail_probability else None
        farthest = [0]  # the largest |count| seen, sampled each simulated second as the brick's poll does
        reached = [0.0]  # simulated seconds done: where a trial that stops early left the robot

        def on_progress(sim_seconds: float, rotation_count: int) -> None:
            farthest[0] = max(farthest[0], abs(rotation_count))
            reached[0] = sim_seconds
            if abort.is_set():
                raise TrialAborted("trial aborted on request")
            if fail_at is not None and sim_seconds >= fail_at:
                raise TrialFailed(f"injected fault at {sim_seconds:.1f} s (sim-maze fail_probability={self.fail_probability})")
            if self.realtime_factor > 0:
                # Pace the simulation: sim time may not run ahead of wall time * factor.
                ahead = sim_seconds / self.realtime_factor - (time.monotonic() - started)
                if ahead > 0 and abort.wait(ahead):
                    raise TrialAborted("trial aborted on request")
            progress(sim_seconds, {"rotation_count": rotation_count})

        motor_scale = self.drift.speed
        self.drift.trials_run += 1
        pose, report = self._start_pose(trial, progress, abort, motor_scale)
        started = time.monotonic()  # the walk is not paced as part of the trial
        path: list | None = [] if self.record else None
        try:
            result = simulate_trial(
                trial.genome, seed=trial.trial_seed, duration_s=trial.trial_seconds, progress=on_progress, motor_scale=motor_scale, start_pose=pose,
                path=path,
            )
        except TrialFailed:
            # A real robot stays where it stopped: the same trial, replayed up to that second, says where.
            if self.placement == "kept" and reached[0] > 0:
                self._pose = simulate_trial(
                    trial.genome, seed=trial.trial_seed, duration_s=reached[0], motor_scale=motor_scale, start_pose=pose
                ).end_pose
            elif self.placement == "kept" and pose is not None:
                self._pose = pose  # stopped before the first simulated second: where the walk left it
            raise
        self._pose = result.end_pose  # the next trial starts here (placement kept)
        raw = result.as_dict()
        raw["motor_scale"] = motor_scale
        raw["backend"] = self.name
        raw.update(report)
        raw.update(rcx_wallfollower.wedge_report(max(farthest[0], abs(result.rotation_count)), trial.trial_seconds))
        if path is not None:
            raw["replay"] = maze_replay(path)
        return TrialOutcome(fitness=float(result.rotation_count), raw=raw)
