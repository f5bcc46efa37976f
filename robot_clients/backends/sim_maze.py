"""Backend ``sim-maze``: the simulated tactile robot of sim_fallback/maze, run in-process.

Options (``-o key=value`` on the command line):

* ``realtime_factor`` — 0 (default) runs as fast as the CPU allows; 10 runs a
  50 s trial in 5 s of wall time, which lets tests and demos watch trials in
  flight, kill servers mid-trial, and exercise heartbeats.
* ``fail_probability`` — fault injection: this fraction of trials fails
  half-way, as a robot that tips over or loses its cable would (default 0).
* ``fault_seed`` — seed of the fault draws, so a faulty run is repeatable.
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
from typing import Any

from robot_kinds import rcx_wallfollower
from robot_clients.backend import ProgressCallback, RobotBackend, TrialAborted, TrialFailed, TrialOutcome, TrialSpec


class SimMazeBackend(RobotBackend):
    simulated = True  # a simulator: only a robot registered as simulated may use it
    name = "sim-maze"
    kinds = (rcx_wallfollower.KIND_NAME,)

    def __init__(
        self,
        realtime_factor: float = 0.0,
        fail_probability: float = 0.0,
        fault_seed: int = 0,
        wheel_speed: float = 1.0,
        battery_sag: float = 0.0,
        battery_trials: int = 100,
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

    def connect(self) -> dict[str, Any]:
        from sim_fallback.maze import default_maze

        default_maze()  # build the maze now (about 0.5 s), not inside the first trial

        return {
            "backend": self.name,
            "realtime_factor": self.realtime_factor,
            "fail_probability": self.fail_probability,
            "wheel_speed": self.drift.wheel_speed,
            "battery_sag": self.drift.battery_sag,
        }

    def run_trial(self, trial: TrialSpec, progress: ProgressCallback, abort: threading.Event) -> TrialOutcome:
        from sim_fallback.maze import simulate_trial

        started = time.monotonic()
        fail_at = trial.trial_seconds / 2 if self._faults.random() < self.fail_probability else None

        def on_progress(sim_seconds: float, rotation_count: int) -> None:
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
        result = simulate_trial(trial.genome, seed=trial.trial_seed, duration_s=trial.trial_seconds, progress=on_progress, motor_scale=motor_scale)
        raw = result.as_dict()
        raw["motor_scale"] = motor_scale
        raw["backend"] = self.name
        return TrialOutcome(fitness=float(result.rotation_count), raw=raw)
