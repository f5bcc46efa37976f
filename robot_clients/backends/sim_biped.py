"""Backend ``sim-biped``: a trial of the simulated five-link biped (MuJoCo), for kinds ``biped-walk`` and ``biped-balance``.

The FSM genome of the lease drives the biped of ``sim_fallback/biped/``
through the controller defined once in ``robot_kinds/biped.py``.  The
simulated trial is deterministic; the trial runs as fast as the physics
allows unless ``realtime_factor`` slows it to a real robot's pace (1 = the
trial's own length), which the end-to-end tests use to make robots finish
at different times.

Options (``-o key=value``):

* ``realtime_factor`` — 0 (default) answers at once; 1 takes the full trial length;
* ``record`` — send the trial's replay (link angles over time) with every
  result (default true); the server keeps it only for a new best;
* ``start_jitter_rad`` — start each trial from a pose moved by up to this
  much per link, drawn from the trial's seed (default 0: the one nominal
  pose); evolves gaits that must cope with a robot never placed twice alike;
* ``fail_probability`` / ``fault_seed`` — this fraction of trials fails (fault injection).
"""

from __future__ import annotations

import random
import threading
import time
from typing import Any

from robot_clients.backend import ProgressCallback, RobotBackend, TrialAborted, TrialFailed, TrialOutcome, TrialSpec
from robot_kinds import GenomeError, biped
from sim_fallback.biped.trial import MAX_START_JITTER_RAD, TrialInterrupted, simulate_trial


class SimBipedBackend(RobotBackend):
    simulated = True  # a simulator: only a robot registered as simulated may use it
    name = "sim-biped"
    kinds = (biped.WALK_KIND, biped.BALANCE_KIND)

    def __init__(
        self, realtime_factor: float = 0.0, record: bool = True, start_jitter_rad: float = 0.0, fail_probability: float = 0.0, fault_seed: int = 0
    ) -> None:
        if realtime_factor < 0:
            raise ValueError("realtime_factor must be >= 0")
        if not 0.0 <= start_jitter_rad <= MAX_START_JITTER_RAD:
            raise ValueError(f"start_jitter_rad must be in [0, {MAX_START_JITTER_RAD}]")
        self.start_jitter_rad = start_jitter_rad
        if not 0.0 <= fail_probability <= 1.0:
            raise ValueError("fail_probability must be in [0, 1]")
        self.realtime_factor, self.record, self.fail_probability = realtime_factor, record, fail_probability
        self._faults = random.Random(fault_seed)

    def connect(self) -> dict[str, Any]:
        return {"backend": self.name, "realtime_factor": self.realtime_factor, "start_jitter_rad": self.start_jitter_rad, "kinds": list(self.kinds)}

    def run_trial(self, trial: TrialSpec, progress: ProgressCallback, abort: threading.Event) -> TrialOutcome:
        if trial.robot_kind not in self.kinds:
            raise TrialFailed(f"sim-biped runs {', '.join(self.kinds)} trials, not {trial.robot_kind}")
        started = time.monotonic()

        def paced_progress(sim_seconds: float) -> None:
            if self.realtime_factor > 0:  # keep the wall clock at sim_seconds / realtime_factor
                ahead = sim_seconds / self.realtime_factor - (time.monotonic() - started)
                if ahead > 0 and abort.wait(ahead):
                    raise TrialInterrupted("aborted")
            progress(sim_seconds, {})

        try:
            result = simulate_trial(
                trial.robot_kind, trial.genome, trial.trial_seconds, seed=trial.trial_seed, record=self.record,
                progress=paced_progress, abort=abort, start_jitter_rad=self.start_jitter_rad,
                energy_weight=float((trial.kind_options or {}).get("energy_weight", 0.0)),  # the server validated it (biped-balance's kind_options)
            )
        except TrialInterrupted:
            raise TrialAborted("trial aborted on request") from None
        except GenomeError as exc:  # the server checked it; a bad one here is a corrupted lease
            raise TrialFailed(f"the lease's FSM is not valid for {trial.robot_kind}: {exc}") from exc
        if self._faults.random() < self.fail_probability:
            raise TrialFailed(f"injected fault (sim-biped fail_probability={self.fail_probability})")
        raw = {"backend": self.name, **result.raw}
        if result.replay is not None:
            raw["replay"] = _rounded(result.replay)
        return TrialOutcome(fitness=result.fitness, raw=raw)


REPLAY_DECIMALS = 4  # 0.1 mrad and 0.1 mm: finer than a plot shows, and a 6 s replay stays well inside the server's 64 KB raw limit


def _rounded(value: Any) -> Any:
    if isinstance(value, float):
        return round(value, REPLAY_DECIMALS)
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_rounded(v) for v in value]
    return value
