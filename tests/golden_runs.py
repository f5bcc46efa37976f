"""Drive a run through the real run service and queue on a SQLite file, with the simulated maze as the robot.

Used to record and check the golden RCX figures: the same run config and seed
must give exactly the same generations, best individual and trial count.
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path

from server.schemas import parse_run_config
from server.service import tables, views
from server.service import run_rows, runs
from server.service.local_robot import measure_queued_trials
from server.service.robots import register_robot
from server.store.db import Database
from server.store.migrate import upgrade
from server.store.models import Individual
from sim_fallback.maze import simulate_trial

GOLDEN_DIR = Path(__file__).parent / "golden"

# name -> run config.  "demo-seed1" is `evohil demo`'s run; the others are the surrogate bench's variants for two seeds.
_SURROGATE_COMMON = {"full_real_every": 5, "warmup_samples": 20, "on_duplicate": "reuse"}
GOLDEN_CONFIGS: dict[str, dict] = {
    "demo-seed1": {"seed": 1, "ga": {"population_size": 10, "generations": 20}, "noise": "off"},
    **{
        f"surrogate-{variant}-seed{seed}": {"seed": seed, "surrogate": surrogate, "noise": "off"}
        for seed in (0, 1)
        for variant, surrogate in {
            "plain": {},
            "fixed_k": {"enabled": True, "real_per_generation": 3, **_SURROGATE_COMMON},
            "adaptive_k": {"enabled": True, "adaptive": True, "adaptive_initial": 2, "adaptive_batch": 1, "tau_target": 0.85, **_SURROGATE_COMMON},
        }.items()
    },
}


def run_golden(config: dict) -> dict:
    """One run, one simulated robot, trials in queue order; returns the figures a golden file holds."""
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{tmp}/golden.db"
        upgrade(url)
        db = Database(url)
        with db.write() as s:
            run_id = runs.create_run(s, parse_run_config({"robot_kind": "rcx-wallfollower", **config}), default_max_attempts=3).id
            robot_id = register_robot(s, "golden-sim", "rcx-wallfollower")[0].id
        figures = finish_golden(db, run_id, robot_id)
        db.dispose()
    return figures


def finish_golden(db: Database, run_id: int, robot_id: int) -> dict:
    """Measure every trial the run queues until it ends; the figures a golden file holds."""
    measure_queued_trials(db, robot_id, lambda genome, trial_seed, _seconds: simulate_trial(genome, seed=trial_seed).rotation_count)
    with db.read() as s:
        run = views.run_view(s, run_rows.get_run(s, run_id))
        generations = tables.generation_stats(s, run_id)
        rows = [
            (i.generation, i.index_in_generation, i.genome, i.fitness, i.fitness_source.value if i.fitness_source else None, i.status.value)
            for i in s.query(Individual).filter(Individual.run_id == run_id).order_by(Individual.generation, Individual.index_in_generation)
        ]
    return {
        "state": run.state,
        "real_trials": run.real_trials,
        "best": {"generation": run.best.generation, "genome": run.best.genome, "fitness": run.best.fitness},
        "generations": [
            {"generation": g.generation, "max": g.max, "mean": g.mean, "min": g.min, "evaluated": g.evaluated, "predicted": g.predicted, "real_trials": g.real_trials}
            for g in generations
        ],
        "individuals_sha256": hashlib.sha256(json.dumps(rows).encode()).hexdigest(),
    }


if __name__ == "__main__":  # python tests/golden_runs.py NAME...: (re)write golden files; only before a deliberate change
    for name in sys.argv[1:] or GOLDEN_CONFIGS:
        figures = run_golden(GOLDEN_CONFIGS[name])
        (GOLDEN_DIR / f"{name}.json").write_text(json.dumps(figures, indent=1) + "\n")
        print(name, figures["state"], figures["real_trials"], figures["best"]["fitness"])
