"""Sim-informed trials (issue 27): does a run that starts from a simulated run's best gait need fewer real trials?

The simulator is a cheap, biased model of the robot.  Here the "real" rover
is the noisy simulated one (``trial_variation: lab``) with a **reality gap**:
its floor slippier and its wheel servos weaker than the model's
(``REALITY_GAP``).  For each seed:

1. **The simulated run**: evohil's plain CMA-ES on the model itself
   (deterministic, no gap), ``--sim-trials`` trials; a simulator's trials
   cost no robot time.  Its best gait is ``sim_best``.
2. **The real runs**, on the gapped rover, every one given the same trial
   seeds (paired):

   * ``cold_cmaes_lwr``: the kind's default for distance (CMA-ES with the
     LWR surrogate), from the seed's random start, as in bench/gait_peers.py;
   * ``cold_cmaes``: plain CMA-ES from the random start;
   * ``warm_cmaes``: plain CMA-ES from ``sim_best`` (``cmaes.x0``), sigma0 0.5
     as the cold start;
   * ``warm_cmaes_s02``: the same with sigma0 0.2, trusting the prior more;
   * ``warm_cmaes_lwr_s02``: CMA-ES with LWR from ``sim_best``, sigma0 0.2;
   * ``warm_cmaes_lwr_est_s02``: the same reporting the best LWR estimate, not
     the luckiest trial (``"noise": {"estimate": "lwr"}``);
   * ``sim_best``: the simulated run's gait itself, no real trial.

A reported gait's honest value is its mean over 10 fresh trials of the gapped
rover, on seeds no search used (as bench/gait_peers.py).  Budgets are
prefixes of one run.  ``trials_to_target`` is the smallest budget whose median
honest value reaches the best median the cold default reaches at any budget
(not its last: under noise a report by the luckiest trial can fall with more
trials, and a target lowered so would flatter every other method).

    python bench/sim_informed.py --json docs/sim_informed.json
    python bench/sim_informed.py --quick --json out/sim_informed_quick.json   # 2 seeds, about 2 minutes
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, write_json  # noqa: E402
from gait_peers import HONEST_STREAM, HONEST_TRIALS, KIND, Rover, evohil_run, quartiles, trial_seed, warm_up  # noqa: E402

from sim_fallback.asguard.rover import VARIATIONS, RoverSettings  # noqa: E402

# The gap between the model and the "real" rover: the lab's trial-to-trial variation, on a floor a quarter
# slippier (friction 0.18-0.27 about 0.225, against the model's fixed 0.3) and with wheel servos a fifth
# weaker (stiffness and damping x 0.8, each wheel's factor spread by a standard deviation of 0.10).
REALITY_GAP = dataclasses.replace(VARIATIONS["lab"], friction_range=(0.18, 0.27), motor_gain_mean=0.8)
SIM_SEED_OFFSET = 5000  # the simulated run's own seed: its start is not the cold runs' start
WARM = {  # name -> (evohil method, CMA-ES settings over the method's, besides x0 = sim_best)
    "warm_cmaes": ("cmaes", {}),
    "warm_cmaes_s02": ("cmaes", {"sigma0": 0.2}),
    "warm_cmaes_lwr_s02": ("cmaes_lwr", {"sigma0": 0.2}),
    "warm_cmaes_lwr_est_s02": ("cmaes_lwr_est", {"sigma0": 0.2}),
}
COLD = {"cold_cmaes_lwr": "cmaes_lwr", "cold_cmaes": "cmaes"}
COLD_DEFAULT = "cold_cmaes_lwr"
METHODS = [*COLD, *WARM, "sim_best"]


class GappedRover(Rover):
    """The "real" rover: noisy, and off the model by REALITY_GAP."""

    def __init__(self) -> None:
        super().__init__("distance", noisy=True)
        self.settings = RoverSettings(variation=REALITY_GAP)


def honest(rover: Rover, genome: list[float], seed: int) -> float:
    return statistics.fmean(rover.fitness(genome, trial_seed(seed, HONEST_STREAM, j)) for j in range(HONEST_TRIALS))


def simulated_run(job: tuple[int, int]) -> dict:
    """The simulated run of a seed: its best gait, its distance in the model, and on the gapped rover."""
    seed, sim_trials = job
    model = Rover("distance", noisy=False)
    # Rounded as recorded, and measured so: the warm starts start from this very gait.
    best = [round(x, 5) for x in evohil_run("cmaes", model, seed + SIM_SEED_OFFSET, [sim_trials])[sim_trials]]
    return {"seed": seed, "sim_best": best, "in_the_model_m": round(model.fitness(best, 0), 4),
            "on_the_gapped_rover_m": round(honest(GappedRover(), best, seed), 4)}


def real_run(job: tuple[str, int, tuple[int, ...], list[float]]) -> dict:
    method, seed, budgets, sim_best = job
    rover = GappedRover()
    started = time.perf_counter()
    if method in COLD:
        reported = evohil_run(COLD[method], rover, seed, list(budgets))
    else:
        evohil_method, overrides = WARM[method]
        reported = evohil_run(evohil_method, rover, seed, list(budgets), {**overrides, "x0": sim_best})
    return {"method": method, "seed": seed, "honest": {str(b): round(honest(rover, g, seed), 4) for b, g in sorted(reported.items())},
            "reported_genome": {str(b): [round(x, 5) for x in g] for b, g in sorted(reported.items())},
            "wall_s": round(time.perf_counter() - started, 1)}


def summarise(runs: list[dict], simulated: list[dict], budgets: list[int]) -> tuple[list[dict], dict]:
    rows = []
    for method in METHODS:
        for budget in ([0] if method == "sim_best" else budgets):
            if method == "sim_best":
                values = [s["on_the_gapped_rover_m"] for s in simulated]
            else:
                values = [r["honest"][str(budget)] for r in runs if r["method"] == method and str(budget) in r["honest"]]
            if values:
                q1, median, q3 = quartiles(values)
                rows.append({"name": method, "budget": budget, "honest_median": round(median, 3), "honest_q1": round(q1, 3),
                             "honest_q3": round(q3, 3), "seeds": len(values), "evohil_default": method == COLD_DEFAULT})
    median = {(r["name"], r["budget"]): r["honest_median"] for r in rows}
    target = max((median[(COLD_DEFAULT, b)] for b in budgets if (COLD_DEFAULT, b) in median), default=None)
    reach = {}
    for method in METHODS:
        reached = [b for b in ([0] if method == "sim_best" else budgets) if target is not None and median.get((method, b), -1) >= target]
        reach[method] = min(reached) if reached else None
    return rows, {"target_m": target, "what": "the best median honest distance the cold default reaches at any budget", "trials": reach}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--quick", action="store_true", help="2 seeds, budgets 10 and 25, 100 simulated trials")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--first-seed", type=int, default=101, help="seeds FIRST .. FIRST+SEEDS-1 (101-110: apart from LWR's setting's seeds 1-20; the warm starts' sigma0 were tried on them)")
    parser.add_argument("--budgets", default="10,25,50,100,200")
    parser.add_argument("--sim-trials", type=int, default=200, help="the simulated run's trials (no robot time)")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    args = parser.parse_args()
    if args.quick:
        args.seeds, args.budgets, args.sim_trials = 2, "10,25", 100
    budgets = sorted(int(b) for b in args.budgets.split(","))
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    started = time.perf_counter()
    with multiprocessing.get_context("spawn").Pool(args.workers, initializer=warm_up) as pool:
        simulated = sorted(pool.map(simulated_run, [(s, args.sim_trials) for s in seeds]), key=lambda s: s["seed"])
        for s in simulated:
            print(f"seed {s['seed']}: sim_best {s['in_the_model_m']} m in the model, {s['on_the_gapped_rover_m']} m on the gapped rover", file=sys.stderr)
        best_of = {s["seed"]: s["sim_best"] for s in simulated}
        jobs = [(m, s, tuple(budgets), best_of[s]) for m in METHODS if m != "sim_best" for s in seeds]
        runs = []
        for done, r in enumerate(pool.imap_unordered(real_run, jobs), 1):
            runs.append(r)
            print(f"[{done}/{len(jobs)}] {r['method']:20s} seed {r['seed']}: honest {r['honest']} in {r['wall_s']} s", file=sys.stderr, flush=True)
    rows, reach = summarise(runs, simulated, budgets)
    gap = dataclasses.asdict(REALITY_GAP)
    write_json(args.json, {
        "benchmark": "sim_informed",
        "command": "python bench/sim_informed.py " + " ".join(sys.argv[1:]),
        "machine": machine(),
        "seeds": seeds,
        "budgets": budgets,
        "sim_trials": args.sim_trials,
        "honest_trials": HONEST_TRIALS,
        "reality_gap": {"gapped_rover": gap, "model_trial_variation": dataclasses.asdict(VARIATIONS["lab"]),
                        "sim_best_in_the_model_m_median": statistics.median(s["in_the_model_m"] for s in simulated),
                        "sim_best_on_the_gapped_rover_m_median": statistics.median(s["on_the_gapped_rover_m"] for s in simulated)},
        "unit": KIND.fitness_unit(GappedRover().options),
        "wall_s": round(time.perf_counter() - started, 1),
        "trials_to_target": reach,
        "methods": rows,
        "simulated_runs": simulated,
        "runs": runs,
    })
    for r in rows:
        print(f"{r['name']:20s} {r['budget']:>4} {r['honest_median']:7.3f} [{r['honest_q1']:.3f}, {r['honest_q3']:.3f}] m", file=sys.stderr)
    print(f"trials to reach {reach['target_m']} m: {reach['trials']}", file=sys.stderr)


if __name__ == "__main__":
    main()
