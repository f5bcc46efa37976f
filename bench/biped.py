"""The biped FSM seed's two test cases on our MuJoCo biped, and the simulated trial's speed.

    python bench/biped.py --json OUT.json [--plot docs/biped.png] [--walk-population 100 --walk-evaluations 12000 --walk-seeds 2
                                            --balance-population 40 --balance-evaluations 2000 --balance-seeds 4]

* ``trial_seconds_median``: wall time of one simulated 6 s walking trial
  (median of 20; goal <= 0.3 s).
* ``walk`` (seed section 4.1, test case 1): steady-state evolution from
  linear FSMs on the kind's 8 rough reference states, fitness the distance
  walked on 500 J within 6 s.  Reported: the distance of the first walker
  (the first evaluated individual whose trial did not end in a fall and
  went at least ``WALKER_MIN_DISTANCE_M``), the best distance at the end,
  the gain, and how evolution changed the structure (state counts of the
  best FSM over the evaluations; share of offspring structurally mutated).
* ``balance`` (seed section 4.2, test case 2): steady-state evolution from
  the single state that lifts the front leg; reported: states of the best
  FSM at the start and the end, and fitness before and after.

Evaluations run in this process, one after another, through the same
optimizer object the server uses (evolution/steady_state.py) and the
same simulated trial as the sim-biped backend; the server, queue and
daemons add nothing to the figures but wall time.  Asking one offspring per
tell is how a single robot drives the run service.  Populations and budgets
are far below the seed's 400 individuals and 28 CPU hours; both are
arguments and are written to the JSON.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from bench._common import machine, write_json  # noqa: E402
from robot_kinds import biped  # noqa: E402
from evolution.direction import Direction  # noqa: E402
from evolution.optimizer import Evaluation  # noqa: E402
from evolution.steady_state import SteadyStateConfig, SteadyStateFsm  # noqa: E402
from sim_fallback.biped.trial import WALK_START_ANGLES, simulate_trial  # noqa: E402

GOAL_TRIAL_SECONDS = 0.3
WALKER_MIN_DISTANCE_M = 1.0
SEED_FIRST_WALKER_M, SEED_FINAL_M = 1.77, 4.15  # seed Table 1
FRESH_POSE_JITTER_RAD = 0.03


def time_trials(rounds: int = 20) -> dict:
    """Wall and CPU time of full 6 s trials: an FSM that holds the start stance runs all 1200 control steps."""
    space = biped.WALK.genome_space({})
    standing = {"states": [{"variables": list(biped.reference_state(WALK_START_ANGLES)), "transitions": []}]}
    space.validate(standing)
    first = simulate_trial(biped.WALK_KIND, standing, biped.WALK_TIME_LIMIT_S)  # model compiled, caches warm
    assert first.raw["duration_s"] == biped.WALK_TIME_LIMIT_S and not first.raw["fallen"], first.raw
    walls, cpus = [], []
    for _ in range(rounds):
        wall, cpu = time.perf_counter(), time.process_time()
        simulate_trial(biped.WALK_KIND, standing, biped.WALK_TIME_LIMIT_S)
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return {"trial_seconds_median": round(statistics.median(walls), 4), "trial_cpu_seconds_median": round(statistics.median(cpus), 4), "rounds": rounds}


def fresh_poses(kind: str, genome: dict, trial_seconds: float, poses: int = 10) -> dict:
    """The reported FSM re-measured from start poses it never saw (each link moved by up to FRESH_POSE_JITTER_RAD)."""
    results = [simulate_trial(kind, genome, trial_seconds, seed=1000 + k, start_jitter_rad=FRESH_POSE_JITTER_RAD) for k in range(poses)]
    values = [r.fitness for r in results]
    return {
        "poses": poses,
        "jitter_rad": FRESH_POSE_JITTER_RAD,
        "mean": round(statistics.mean(values), 4),
        "min": round(min(values), 4),
        "max": round(max(values), 4),
        "falls": sum(1 for r in results if r.raw["fallen"]),
    }


def evolve(kind: str, population: int, evaluations: int, seed: int, trial_seconds: float) -> dict:
    """One steady-state run, evaluated in order; every evaluation's fitness, raw summary, operator and state count."""
    space = biped.WALK.genome_space({}) if kind == biped.WALK_KIND else biped.BALANCE.genome_space({})
    optimizer = SteadyStateFsm(SteadyStateConfig(population_size=population, max_evaluations=evaluations), space, Direction.MAXIMIZE, seed)
    log = []
    started = time.perf_counter()
    pending = optimizer.ask(1)
    while pending:
        candidate = pending.pop(0)
        result = simulate_trial(kind, candidate.genome, trial_seconds, seed=candidate.number)
        optimizer.tell([Evaluation(candidate.number, result.fitness)])
        log.append(
            {
                "number": candidate.number,
                "fitness": result.fitness,
                "fallen": bool(result.raw.get("fallen")),
                "end": result.raw.get("end"),
                "states": len(candidate.genome["states"]),
                "operator": candidate.operator,
                "genome": candidate.genome,
            }
        )
        if not pending:
            pending = optimizer.ask(1)
        if len(log) % 500 == 0:
            best = max(e["fitness"] for e in log)
            print(f"  {kind}: {len(log)}/{evaluations} evaluations, best {best:.3f}, {time.perf_counter() - started:.0f} s", file=sys.stderr)
    return {"log": log, "wall_seconds": round(time.perf_counter() - started, 1)}


def best_so_far(log: list[dict]) -> list[dict]:
    out, best = [], None
    for entry in log:
        if best is None or entry["fitness"] > best["fitness"]:
            best = entry
            out.append({"evaluation": entry["number"], "fitness": round(entry["fitness"], 4), "states": entry["states"], "operator": entry["operator"]})
    return out


def structure_summary(log: list[dict], population: int) -> dict:
    offspring = [e for e in log if e["number"] >= population]
    structural = [e for e in offspring if any(op in e["operator"] for op in ("state", "transition"))]
    checkpoints = sorted({min(len(log) - 1, round(f * (len(log) - 1))) for f in np.linspace(0, 1, 11)})
    trace, best = [], None
    for entry in log:
        if best is None or entry["fitness"] > best["fitness"]:
            best = entry
        entry["_best_states"] = best["states"]
    for k in checkpoints:
        window = log[max(0, k - population + 1) : k + 1]  # the last population-size evaluations
        trace.append({"evaluation": k, "best_states": log[k]["_best_states"], "mean_states_recent": round(statistics.mean(e["states"] for e in window), 2)})
    return {
        "offspring": len(offspring),
        "offspring_structurally_mutated": len(structural),
        "structurally_mutated_share": round(len(structural) / max(1, len(offspring)), 4),
        "best_state_count_changes": sum(1 for a, b in zip(log, log[1:]) if a["_best_states"] != b["_best_states"]),
        "state_count_trace": trace,
    }


def walk_figures(population: int, evaluations: int, seed: int) -> dict:
    run = evolve(biped.WALK_KIND, population, evaluations, seed, biped.WALK_TIME_LIMIT_S)
    log = run["log"]
    walkers = [e for e in log if not e["fallen"] and e["fitness"] >= WALKER_MIN_DISTANCE_M]
    first = walkers[0] if walkers else None
    final = max(log, key=lambda e: e["fitness"])
    initial_best = max(log[:population], key=lambda e: e["fitness"])
    figures = {
        "population": population,
        "evaluations": len(log),
        "seed": seed,
        "wall_seconds": run["wall_seconds"],
        "walker_definition": f"trial not ended by a fall, hip >= {WALKER_MIN_DISTANCE_M} m forward",
        "initial_population_best_distance_m": round(initial_best["fitness"], 4),
        "initial_population_walkers": sum(1 for e in log[:population] if not e["fallen"] and e["fitness"] >= WALKER_MIN_DISTANCE_M),
        "first_walker_evaluation": first["number"] if first else None,
        "first_walker_distance_m": round(first["fitness"], 4) if first else None,
        "final_distance_m": round(final["fitness"], 4),
        "final_fallen": final["fallen"],
        "final_end": final["end"],
        "final_evaluation": final["number"],
        "final_states": final["states"],
        "gain_percent": round(100.0 * (final["fitness"] / first["fitness"] - 1.0), 1) if first else None,
        "seed_paper": {"first_walker_distance_m": SEED_FIRST_WALKER_M, "final_distance_m": SEED_FINAL_M, "gain_percent": 134, "population": 400},
        "best_so_far": best_so_far(log),
        "structure": structure_summary(log, population),
    }
    again = simulate_trial(biped.WALK_KIND, final["genome"], biped.WALK_TIME_LIMIT_S)
    figures["final_raw"] = again.raw
    figures["final_states_used"] = len(again.raw["states_visited"])  # states the trial ever entered: the rest is dead code
    figures["final_fresh_poses"] = fresh_poses(biped.WALK_KIND, final["genome"], biped.WALK_TIME_LIMIT_S)
    figures["final_fsm"] = final["genome"]
    return figures


def balance_figures(population: int, evaluations: int, seed: int) -> dict:
    run = evolve(biped.BALANCE_KIND, population, evaluations, seed, biped.BALANCE_SECONDS)
    log = run["log"]
    initial_best = max(log[:population], key=lambda e: e["fitness"])
    final = max(log, key=lambda e: e["fitness"])
    again = simulate_trial(biped.BALANCE_KIND, final["genome"], biped.BALANCE_SECONDS)
    return {
        "population": population,
        "evaluations": len(log),
        "seed": seed,
        "wall_seconds": run["wall_seconds"],
        "states_initial": initial_best["states"],
        "states_final": final["states"],
        # An added state only copes with the pushes if the FSM ever enters it.
        "states_used_final": len(again.raw["states_visited"]),
        "final_transitions_taken": again.raw["transitions_taken"],
        "fitness_initial": round(initial_best["fitness"], 4),
        "fitness_final": round(final["fitness"], 4),
        "initial_fallen": initial_best["fallen"],
        "final_fallen": final["fallen"],
        "final_operator": final["operator"],
        "final_fresh_poses": fresh_poses(biped.BALANCE_KIND, final["genome"], biped.BALANCE_SECONDS),
        "initial_fresh_poses": fresh_poses(biped.BALANCE_KIND, initial_best["genome"], biped.BALANCE_SECONDS),
        "best_so_far": best_so_far(log),
        "structure": structure_summary(log, population),
        "final_fsm": final["genome"],
    }


def plot(figures: dict, path: str) -> None:
    """Best fitness so far and the best FSM's state count over the evaluations, for both test cases."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, name, label in ((axes[0], "walk", "best distance (m)"), (axes[1], "balance", "best 1 / integrated deviation")):
        points = figures[name]["best_so_far"]
        last = figures[name]["evaluations"]
        xs = [p["evaluation"] for p in points] + [last]
        ax.step(xs, [p["fitness"] for p in points] + [points[-1]["fitness"]], where="post", color="tab:blue")
        ax.set_xlabel("evaluations")
        ax.set_ylabel(label, color="tab:blue")
        states = ax.twinx()
        states.step(xs, [p["states"] for p in points] + [points[-1]["states"]], where="post", color="tab:orange")
        states.set_ylabel("states of the best FSM", color="tab:orange")
        states.set_ylim(0, max(p["states"] for p in points) + 2)
        ax.set_title(f"test case {1 if name == 'walk' else 2}: {name} (population {figures[name]['population']})")
    walk = figures["walk"]
    if walk["first_walker_distance_m"] is not None:
        axes[0].axhline(walk["first_walker_distance_m"], color="grey", lw=0.8, ls="--")
        axes[0].annotate("first walker", (0, walk["first_walker_distance_m"]), fontsize=8, color="grey", va="bottom")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def _walk(job: tuple[int, int, int]) -> dict:
    return walk_figures(*job)


def _balance(job: tuple[int, int, int]) -> dict:
    return balance_figures(*job)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--plot", help="draw best fitness and the best FSM's state count over evaluations here (PNG)")
    parser.add_argument("--walk-population", type=int, default=100)
    parser.add_argument("--walk-evaluations", type=int, default=12000)
    parser.add_argument("--walk-seeds", type=int, default=2, help="independent walking evolutions (seeds 1..N); the first is reported, all are listed")
    parser.add_argument("--balance-population", type=int, default=40)
    parser.add_argument("--balance-evaluations", type=int, default=2000)
    parser.add_argument("--balance-seeds", type=int, default=4)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="evolutions run side by side in processes")
    args = parser.parse_args()
    timing = time_trials()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        walks = list(pool.map(_walk, [(args.walk_population, args.walk_evaluations, seed) for seed in range(1, args.walk_seeds + 1)]))
        balances = list(pool.map(_balance, [(args.balance_population, args.balance_evaluations, seed) for seed in range(1, args.balance_seeds + 1)]))
    figures = {
        "machine": machine(),
        "command": " ".join(["python", "bench/biped.py", *sys.argv[1:]]),
        **timing,
        "trial_goal_seconds": GOAL_TRIAL_SECONDS,
        # The first seed's evolution, not the best of several: what one run gives.
        "walk": {**walks[0], "runs": [_run_line(w, ("first_walker_distance_m", "final_distance_m", "gain_percent", "final_states", "final_states_used", "final_fallen")) for w in walks]},
        "balance": {
            **balances[0],
            "runs": [_run_line(b, ("states_initial", "states_final", "states_used_final", "fitness_initial", "fitness_final", "final_fallen")) for b in balances],
            "runs_whose_best_fsm_has_more_states": sum(1 for b in balances if b["states_final"] > b["states_initial"]),
            "runs_whose_best_fsm_uses_more_states": sum(1 for b in balances if b["states_used_final"] > b["states_initial"]),
        },
    }
    write_json(args.json, figures)
    if args.plot:
        plot(figures, args.plot)


def _run_line(figures: dict, keys: tuple[str, ...]) -> dict:
    return {"seed": figures["seed"], **{k: figures[k] for k in keys}, "fresh_poses_mean": figures["final_fresh_poses"]["mean"]}


if __name__ == "__main__":
    main()
