"""Start-pose policies on the simulated maze: what each gives a user, and what it costs in robot time.

A real robot stays where its last trial left it.  Every run here goes through
the real run service and trial queue on a SQLite file, with one simulated
robot that keeps its pose between trials (as the RCX emulator and hardware
do), for the seed's budget of 200 real trials and the kind's default noise
handling.  Only what happens between trials differs:

* ``seeded``      — an ideal operator puts the robot at a fresh random pose before every trial
                    (what the other maze benchmarks assume; not a policy a lab can run unattended);
* ``none``        — nothing: the next trial starts where the last one ended, wedged or not;
* ``walk-5s``     — random-walk for 5 s (the default walk_seconds), the NQC bridge's walk;
* ``walk-10s``    — random-walk for 10 s.

Figures per policy, over the seeds: the reported genome's mean count over 20
fresh start poses (what the user gets, bench/surrogate.py's poses), the
share of trials that got nowhere (raw ``wedged``), and the robot time a trial
costs (trial plus walk, in seconds of robot time).

    python bench/start_pose.py --seeds 6 --json out/start_pose.json
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine  # noqa: E402
from surrogate import quartiles, score  # noqa: E402

from robot_clients.backends.sim_maze import walk_plan_of  # noqa: E402
from protocols.rcx.bridge_map import load_bridge_map  # noqa: E402
from robot_kinds.rcx_wallfollower import looks_wedged  # noqa: E402
from server.schemas import parse_run_config  # noqa: E402
from server.service import run_rows, runs, views  # noqa: E402
from server.service.local_robot import measure_queued_trials  # noqa: E402
from server.service.robots import register_robot  # noqa: E402
from server.store.db import Database  # noqa: E402
from server.store.migrate import upgrade  # noqa: E402
from sim_fallback.maze import default_maze, random_walk, simulate_trial, trial_conditions  # noqa: E402

BUDGET = 200  # the seed's 10 x 20 real trials
POLICIES = {"seeded": None, "none": 0.0, "walk-5s": 5.0, "walk-10s": 10.0}
WALK_PLAN = walk_plan_of(load_bridge_map())


class KeptPoseRobot:
    """The simulated robot of the sim-maze backend (placement kept), measuring in-process."""

    def __init__(self, walk_seconds: float | None, pose_seed: int) -> None:
        self.world = default_maze()
        self.walk_seconds = walk_seconds
        self.pose = trial_conditions(self.world, pose_seed)[0]
        self.trials = self.wedged = 0
        self.robot_seconds = 0.0

    def measure(self, genome: str, trial_seed: int, seconds: float) -> float:
        farthest = [0]

        def seen(_t: float, count: int) -> None:
            farthest[0] = max(farthest[0], abs(count))

        if self.walk_seconds is None:
            result = simulate_trial(genome, seed=trial_seed, duration_s=seconds, progress=seen)
        else:
            pose = self.pose
            if self.walk_seconds:
                gains = trial_conditions(self.world, trial_seed)[1]
                pose, _moves, walked = random_walk(self.world, pose, self.walk_seconds, random.Random(trial_seed), WALK_PLAN, gains)
                self.robot_seconds += walked
            result = simulate_trial(genome, seed=trial_seed, duration_s=seconds, progress=seen, start_pose=pose)
            self.pose = result.end_pose
        self.trials += 1
        self.robot_seconds += seconds
        self.wedged += looks_wedged(max(farthest[0], abs(result.rotation_count)), seconds)
        return float(result.rotation_count)


def run_once(job: tuple[str, int]) -> dict:
    policy, seed = job
    robot = KeptPoseRobot(POLICIES[policy], pose_seed=seed)
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{tmp}/bench.db"
        upgrade(url)
        db = Database(url)
        config = {"seed": seed, "ga": {"population_size": 10, "generations": 100_000}, "max_real_trials": BUDGET}
        with db.write() as s:
            run_id = runs.create_run(s, parse_run_config(config), default_max_attempts=3).id
            robot_id = register_robot(s, "bench-sim", "rcx-wallfollower")[0].id
        measure_queued_trials(db, robot_id, robot.measure)
        with db.read() as s:
            shown = views.run_view(s, run_rows.get_run(s, run_id))
        db.dispose()
    return {
        "policy": policy,
        "seed": seed,
        "state": shown.state,
        "real_trials": shown.real_trials,
        "reported_score": score(shown.best.genome),
        "wedged_share": robot.wedged / robot.trials,
        "robot_seconds_per_trial": robot.robot_seconds / robot.trials,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=6)
    parser.add_argument("--json", metavar="OUT", help="write the figures as JSON")
    args = parser.parse_args(argv)

    started = time.monotonic()
    jobs = [(policy, seed) for policy in POLICIES for seed in range(args.seeds)]
    with multiprocessing.Pool(2) as pool:
        runs = pool.map(run_once, jobs)
    summary = {}
    for policy in POLICIES:
        mine = [r for r in runs if r["policy"] == policy]
        summary[policy] = {
            "reported_score": quartiles([r["reported_score"] for r in mine]),
            "reported_score_mean": round(statistics.mean(r["reported_score"] for r in mine), 1),
            "wedged_share": round(statistics.mean(r["wedged_share"] for r in mine), 3),
            "robot_seconds_per_trial": round(statistics.mean(r["robot_seconds_per_trial"] for r in mine), 2),
        }
    baseline = summary["none"]["reported_score_mean"]
    for policy in POLICIES:
        summary[policy]["score_vs_none"] = round(summary[policy]["reported_score_mean"] / baseline, 2) if baseline else None
    figures = {
        "bench": "start_pose",
        "command": "python bench/start_pose.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": machine(),
        "budget": BUDGET,
        "seeds": args.seeds,
        "summary": summary,
        "runs": runs,
        "wall_seconds": round(time.monotonic() - started, 1),
    }
    for policy, row in summary.items():
        print(f"{policy:<9} reported genome, 20 fresh poses: median {row['reported_score']['median']:>6} (mean {row['reported_score_mean']:>6}, "
              f"{row['score_vs_none']}x none)   wedged trials {row['wedged_share']:.1%}   robot s/trial {row['robot_seconds_per_trial']}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
