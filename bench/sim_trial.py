"""Time 50 s trials of the simulated tactile RCX robot (sim_fallback.maze).

    python bench/sim_trial.py --json OUT.json [--trials N] [--seed S]

Runs the hand-designed controller and random genomes over many trial seeds in
the seed's maze, measures the CPU time of each trial (time.process_time), and
writes the distribution plus the fitness figures as JSON.  Every trial runs on
the default engine (the compiled plain stepper where it is built) and again on
the pure-Python loop; the counts must agree, and the ratio is reported.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_fallback.maze import HAND_DESIGNED_GENOME, default_maze, sim, simulate_trial  # noqa: E402

GOAL_MS = 20.0
HAND_SHARE = 5  # every 5th trial runs the hand-designed controller


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q * (len(ordered) - 1))))]


def _time_trials(genomes: list[str], seed: int, world, engine: str) -> tuple[list[float], list[int], float]:
    cpu_ms: list[float] = []
    counts: list[int] = []
    sim_seconds = 0.0
    for i, genome in enumerate(genomes):
        start = time.process_time()
        result = simulate_trial(genome, seed * 100_000 + i, world=world, engine=engine)
        cpu_ms.append((time.process_time() - start) * 1000.0)
        counts.append(result.rotation_count)
        sim_seconds += result.sim_seconds
    return cpu_ms, counts, sim_seconds


def _figures(cpu_ms: list[float], hand: list[bool], sim_seconds: float) -> dict:
    hand_ms = [ms for ms, is_hand in zip(cpu_ms, hand) if is_hand]
    total_s = sum(cpu_ms) / 1000.0
    return {
        "trial_ms_median": statistics.median(cpu_ms),
        "trial_ms_p90": percentile(cpu_ms, 0.9),
        "trial_ms_max": max(cpu_ms),
        "trial_ms_mean": statistics.fmean(cpu_ms),
        "hand_designed_ms_median": statistics.median(hand_ms),
        "realtime_factor": sim_seconds / total_s if total_s else float("inf"),
        "meets_goal_median": statistics.median(cpu_ms) <= GOAL_MS,
        "meets_goal_hand_designed": statistics.median(hand_ms) <= GOAL_MS,
    }


def run(trials: int, seed: int) -> dict:
    build_start = time.perf_counter()
    world = default_maze()
    build_s = time.perf_counter() - build_start
    rng = random.Random(seed)
    hand = [i % HAND_SHARE == 0 for i in range(trials)]
    genomes = [HAND_DESIGNED_GENOME if is_hand else "".join(rng.choice("01") for _ in range(64)) for is_hand in hand]
    simulate_trial(HAND_DESIGNED_GENOME, 0, world=world)  # build the compiled engine's tables outside the timing
    engines = {}
    counts_by_engine = {}
    # The default engine (compiled where built) and the pure-Python loop, on the
    # same trials in one run, so their ratio is not hostage to machine noise.
    for engine in ("auto", "python"):
        cpu_ms, counts, sim_seconds = _time_trials(genomes, seed, world, engine)
        engines[engine] = _figures(cpu_ms, hand, sim_seconds)
        counts_by_engine[engine] = counts
    if counts_by_engine["auto"] != counts_by_engine["python"]:
        raise SystemExit("the engines disagree on a rotation count: the compiled stepper is broken")
    counts = counts_by_engine["auto"]
    hand_counts = [n for n, is_hand in zip(counts, hand) if is_hand]
    random_counts = [n for n, is_hand in zip(counts, hand) if not is_hand]
    return {
        "trials": trials,
        "goal_ms": GOAL_MS,
        "default_engine": "compiled" if sim._plainstep is not None else "python",
        **engines["auto"],
        "python_engine": engines["python"],
        "python_over_default_mean_ratio": engines["python"]["trial_ms_mean"] / engines["auto"]["trial_ms_mean"],
        "python_over_default_hand_designed_ratio": engines["python"]["hand_designed_ms_median"] / engines["auto"]["hand_designed_ms_median"],
        "world_build_s": build_s,
        "hand_designed_count_mean": statistics.fmean(hand_counts),
        "random_genome_count_median": statistics.median(random_counts),
        "random_genome_count_max": max(random_counts),
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
        },
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", required=True, type=Path, help="where to write the results")
    parser.add_argument("--trials", type=int, default=200, help="number of 50 s trials (default 200)")
    parser.add_argument("--seed", type=int, default=1, help="seed for genomes and trial seeds")
    args = parser.parse_args(argv)
    report = run(args.trials, args.seed)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(report, indent=2) + "\n")
    print(
        f"{report['trials']} trials of 50 s: median {report['trial_ms_median']:.1f} ms, "
        f"p90 {report['trial_ms_p90']:.1f} ms, max {report['trial_ms_max']:.1f} ms CPU "
        f"(goal {GOAL_MS:.0f} ms; hand-designed median {report['hand_designed_ms_median']:.1f} ms), "
        f"{report['realtime_factor']:.0f}x real time, {report['default_engine']} engine"
    )
    print(
        f"pure-Python engine on the same trials: mean {report['python_engine']['trial_ms_mean']:.1f} ms, "
        f"hand-designed median {report['python_engine']['hand_designed_ms_median']:.1f} ms "
        f"({report['python_over_default_mean_ratio']:.1f}x / {report['python_over_default_hand_designed_ratio']:.1f}x the default)"
    )
    print(
        f"fitness: hand-designed mean {report['hand_designed_count_mean']:.0f}, "
        f"random genomes median {report['random_genome_count_median']:.0f} / max {report['random_genome_count_max']}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
