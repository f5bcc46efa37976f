"""Backend ``sim-function``: a robot kind ``function-nd`` trial, evaluated in-process.

The fitness is the kind's test function at the genome's point, plus optional
Gaussian measurement noise drawn from the trial's seed (so a noisy run is
repeatable).  The trial takes the run's trial length divided by
``realtime_factor`` of wall time, reporting progress as a real trial would.

Options (``-o key=value``):

* ``noise_sd`` — standard deviation of the additive Gaussian noise (default 0),
  declared in every result's ``raw`` (a run with noise handling off does not
  take a noisy single trial as reaching its target);
* ``realtime_factor`` — 0 (default) answers at once; 1 takes the full trial length;
* ``fail_probability`` — this fraction of trials fails half-way (fault injection);
* ``fault_seed`` — seed of the fault draws.
"""

from __future__ import annotations

import random
import threading
from typing import Any

import numpy as np

from robot_clients.backend import ProgressCallback, RobotBackend, TrialAborted, TrialFailed, TrialOutcome, TrialSpec
from robot_kinds import function_nd
from sim_fallback.functions import evaluate

PROGRESS_STEPS = 10


class SimFunctionBackend(RobotBackend):
    simulated = True  # a simulator: only a robot registered as simulated may use it
    name = "sim-function"
    kinds = (function_nd.KIND_NAME,)

    def __init__(self, noise_sd: float = 0.0, realtime_factor: float = 0.0, fail_probability: float = 0.0, fault_seed: int = 0) -> None:
        if noise_sd < 0:
            raise ValueError("noise_sd must be >= 0")
        if realtime_factor < 0:
            raise ValueError("realtime_factor must be >= 0")
        if not 0.0 <= fail_probability <= 1.0:
            raise ValueError("fail_probability must be in [0, 1]")
        self.noise_sd, self.realtime_factor, self.fail_probability = noise_sd, realtime_factor, fail_probability
        self._faults = random.Random(fault_seed)

    def connect(self) -> dict[str, Any]:
        return {"backend": self.name, "noise_sd": self.noise_sd, "realtime_factor": self.realtime_factor}

    def run_trial(self, trial: TrialSpec, progress: ProgressCallback, abort: threading.Event) -> TrialOutcome:
        options = function_nd.KIND.parse_options(trial.kind_options)
        genome = function_nd.KIND.validate_genome(trial.genome, options)
        point = function_nd.to_point(genome, options["function"])
        fail = self._faults.random() < self.fail_probability
        wall = trial.trial_seconds / self.realtime_factor if self.realtime_factor > 0 else 0.0
        for step in range(1, PROGRESS_STEPS + 1):
            if abort.wait(wall / PROGRESS_STEPS) if wall else abort.is_set():
                raise TrialAborted("trial aborted on request")
            if fail and step > PROGRESS_STEPS // 2:
                raise TrialFailed(f"injected fault half-way (sim-function fail_probability={self.fail_probability})")
            progress(trial.trial_seconds * step / PROGRESS_STEPS, {})
        value = evaluate(options["function"], point)
        noise = float(np.random.default_rng(trial.trial_seed).normal(0.0, self.noise_sd)) if self.noise_sd else 0.0
        # noise_sd declares the noise this trial carries, 0 included: the server shows no interval on declared noise-free
        # trials, and with noise handling off a noisy single trial does not reach a target (issue 28).
        raw = {"backend": self.name, "function": options["function"], "noise_free": value, "noise": noise, "noise_sd": self.noise_sd}
        return TrialOutcome(fitness=value + noise, raw=raw)
