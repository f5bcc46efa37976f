"""Backend ``sim-maze``: the simulated tactile robot of sim_fallback/maze, run in-process.

Options (``-o key=value`` on the command line):

* ``realtime_factor`` — 0 (default) runs as fast as the CPU allows; 10 runs a
  50 s trial in 5 s of wall time, which lets tests and demos watch trials in
  flight, kill servers mid-trial, and exercise heartbeats.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from evohil.kinds import rcx_wallfollower
from robot_clients.backend import ProgressCallback, RobotBackend, TrialAborted, TrialOutcome, TrialSpec


class SimMazeBackend(RobotBackend):
    name = "sim-maze"
    kinds = (rcx_wallfollower.KIND_NAME,)

    def __init__(self, realtime_factor: float | str = 0.0) -> None:
        self.realtime_factor = float(realtime_factor)
        if self.realtime_factor < 0:
            raise ValueError("realtime_factor must be >= 0")

    def connect(self) -> dict[str, Any]:
        from sim_fallback.maze import MazeWorld  # noqa: F401  (fail at connect, not mid-trial)

        return {"backend": self.name, "realtime_factor": self.realtime_factor}

    def run_trial(self, trial: TrialSpec, progress: ProgressCallback, abort: threading.Event) -> TrialOutcome:
        from sim_fallback.maze import simulate_trial

        started = time.monotonic()

        def on_progress(sim_seconds: float, rotation_count: int) -> None:
            if abort.is_set():
                raise TrialAborted("trial aborted on request")
            if self.realtime_factor > 0:
                # Pace the simulation: sim time may not run ahead of wall time * factor.
                ahead = sim_seconds / self.realtime_factor - (time.monotonic() - started)
                if ahead > 0 and abort.wait(ahead):
                    raise TrialAborted("trial aborted on request")
            progress(sim_seconds, {"rotation_count": rotation_count})

        result = simulate_trial(trial.genome, seed=trial.trial_seed, duration_s=trial.trial_seconds, progress=on_progress)
        raw = result.as_dict()
        raw["backend"] = self.name
        return TrialOutcome(fitness=float(result.rotation_count), raw=raw)
