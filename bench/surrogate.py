"""Sample efficiency of the LWR surrogate on the simulated maze.

For each seed, three runs of the seed's GA (10 x 20) go through the real run
service and trial queue on a SQLite file, with the simulated maze as the robot:

* ``plain``      — the seed's GA: 200 real trials;
* ``fixed_k``    — surrogate, the k = 3 individuals with the largest f̂ + ê measured;
* ``adaptive_k`` — surrogate, more real trials in model order until Kendall tau ≥ 0.85.

"Best" is judged honestly: whatever a run reports as its best individual is
re-measured over 20 fresh start poses, and that mean is its score.  The curve
is the score of the reported best against the real trials used so far.

    python bench/surrogate.py --json out/surrogate.json [--seeds 20] [--plot docs/surrogate.png]
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import statistics
import sys
import tempfile
import time
from functools import lru_cache
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine  # noqa: E402

from server.schemas import parse_run_config  # noqa: E402
from server.service import run_rows, runs, views  # noqa: E402
from server.service.local_robot import measure_queued_trials  # noqa: E402
from server.service.robots import register_robot  # noqa: E402
from server.store.db import Database  # noqa: E402
from server.store.migrate import upgrade  # noqa: E402
from sim_fallback.maze import HAND_DESIGNED_GENOME, mean_rotation_count, simulate_trial  # noqa: E402

SCORE_POSES = 20
SCORE_SEED_BASE = 7_000_000  # fresh start poses, apart from the trials' own seeds
PLAIN_TRIALS = 200

COMMON = {"full_real_every": 5, "warmup_samples": 20, "on_duplicate": "reuse"}
VARIANTS: dict[str, dict] = {
    "plain": {},
    "fixed_k": {"enabled": True, "real_per_generation": 3, **COMMON},
    "adaptive_k": {"enabled": True, "adaptive": True, "adaptive_initial": 2, "adaptive_batch": 1, "tau_target": 0.85, **COMMON},
}


@lru_cache(maxsize=None)
def score(genome: str) -> float:
    """Mean rotation count over 20 fresh start poses: what a genome is really worth."""
    return mean_rotation_count(genome, range(SCORE_SEED_BASE, SCORE_SEED_BASE + SCORE_POSES))


def run_once(job: tuple[str, int]) -> dict:
    """One GA run through the run service; returns its score curve."""
    variant, seed = job
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{tmp}/bench.db"
        upgrade(url)
        db = Database(url)
        with db.write() as s:
            run_id = runs.create_run(s, parse_run_config({"seed": seed, "surrogate": VARIANTS[variant]}), default_max_attempts=3).id
            robot_id = register_robot(s, "bench-sim", "rcx-wallfollower")[0].id
        curve: list[tuple[int, float]] = []

        def track_reported_best() -> None:
            with db.read() as s:
                shown = views.run_view(s, run_rows.get_run(s, run_id))
            if shown.best and (not curve or shown.best.genome != curve[-1][2]):
                curve.append((shown.real_trials, score(shown.best.genome), shown.best.genome))

        measure_queued_trials(db, robot_id, lambda genome, trial_seed, _s: simulate_trial(genome, seed=trial_seed).rotation_count, track_reported_best)
        curve = [(trials, value) for trials, value, _ in curve]
        with db.read() as s:
            shown = views.run_view(s, run_rows.get_run(s, run_id))
        db.dispose()
    if shown.state != "completed":  # a stalled run would fake a saving (review finding)
        raise RuntimeError(f"{variant} seed {seed} ended {shown.state} at generation {shown.generation} with the queue empty")
    return {
        "variant": variant,
        "seed": seed,
        "state": shown.state,
        "real_trials": shown.real_trials,
        "final_score": score(shown.best.genome),
        "final_single_trial": shown.best.fitness,
        "rank_tau": shown.surrogate.rank_tau,
        "curve": curve,
    }


def trials_to_reach(curve: list[tuple[int, float]], threshold: float) -> float:
    for trials, value in curve:
        if value >= threshold:
            return trials
    return math.inf


def quartiles(values: list[float]) -> dict:
    finite = sorted(values)
    if not finite:
        return {"median": None, "q1": None, "q3": None}
    q = statistics.quantiles(finite, n=4, method="inclusive") if len(finite) > 1 else [finite[0]] * 3
    clean = lambda v: None if math.isinf(v) else round(v, 1)  # noqa: E731
    return {"median": clean(statistics.median(finite)), "q1": clean(q[0]), "q3": clean(q[2])}


def score_at(curve: list[tuple[int, float]], trials: int) -> float | None:
    value = None
    for t, v in curve:
        if t <= trials:
            value = v
    return value


def plot(results: list[dict], hand_mean: float, plain_median: float, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = list(range(10, PLAIN_TRIALS + 1, 5))
    fig, ax = plt.subplots(figsize=(8, 5))
    colours = {"plain": "tab:grey", "fixed_k": "tab:blue", "adaptive_k": "tab:orange"}
    for variant in VARIANTS:
        runs = [r for r in results if r["variant"] == variant]
        med, lo, hi, xs = [], [], [], []
        for g in grid:
            values = [v for v in (score_at(r["curve"], g) for r in runs if g <= max(r["real_trials"], 1)) if v is not None]
            if len(values) >= max(3, len(runs) // 2):
                q = statistics.quantiles(values, n=4, method="inclusive")
                xs.append(g), med.append(statistics.median(values)), lo.append(q[0]), hi.append(q[2])
        ax.plot(xs, med, label=f"{variant} (median)", color=colours[variant])
        ax.fill_between(xs, lo, hi, alpha=0.2, color=colours[variant])
    ax.axhline(hand_mean, ls="--", color="tab:green", label=f"hand-designed mean {hand_mean:.0f}")
    ax.axhline(plain_median, ls=":", color="black", label=f"plain GA median final {plain_median:.0f}")
    ax.set_xlabel("real trials used")
    ax.set_ylabel(f"score of reported best (mean of {SCORE_POSES} fresh trials)")
    ax.set_title("Simulated maze: reported best vs robot time (median, IQR)")
    ax.legend(loc="lower right")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--plot", help="PNG of score against real trials")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()

    started = time.perf_counter()
    jobs = [(variant, seed) for seed in range(1, args.seeds + 1) for variant in VARIANTS]
    results = []
    with multiprocessing.get_context("fork").Pool(args.workers) as pool:
        for result in pool.imap_unordered(run_once, jobs):
            results.append(result)
            print(
                f"[{len(results):>3}/{len(jobs)}] {result['variant']:<10} seed {result['seed']:>3}: "
                f"{result['real_trials']:>3} real trials, score {result['final_score']:6.1f}",
                file=sys.stderr,
                flush=True,
            )
    results.sort(key=lambda r: (r["seed"], list(VARIANTS).index(r["variant"])))
    hand_mean = score(HAND_DESIGNED_GENOME)

    plain = [r for r in results if r["variant"] == "plain"]
    plain_median_final = statistics.median(r["final_score"] for r in plain)
    summary = {}
    for variant in VARIANTS:
        runs = [r for r in results if r["variant"] == variant]
        to_plain = [trials_to_reach(r["curve"], plain_median_final) for r in runs]
        to_hand = [trials_to_reach(r["curve"], hand_mean) for r in runs]
        median_to_plain = statistics.median(to_plain)
        summary[variant] = {
            "runs": len(runs),
            "real_trials": quartiles([r["real_trials"] for r in runs]),
            "final_score": quartiles([r["final_score"] for r in runs]),
            "trials_to_plain_median": quartiles(to_plain),
            "reached_plain_median": sum(math.isfinite(t) for t in to_plain),
            "trials_to_hand_designed": quartiles(to_hand),
            "reached_hand_designed": sum(math.isfinite(t) for t in to_hand),
            "ratio": None if math.isinf(median_to_plain) else round(median_to_plain / PLAIN_TRIALS, 3),
            "rank_tau_median": statistics.median([r["rank_tau"] for r in runs if r["rank_tau"] is not None]) if variant != "plain" and any(r["rank_tau"] is not None for r in runs) else None,
        }
    figures = {
        "benchmark": "surrogate",
        "seeds": args.seeds,
        "score": f"mean rotation count of the reported best over {SCORE_POSES} fresh start poses",
        "hand_designed_mean": round(hand_mean, 1),
        "plain_median_final": round(plain_median_final, 1),
        "surrogate_trials_to_plain_median": {v: summary[v]["trials_to_plain_median"]["median"] for v in VARIANTS if v != "plain"},
        "ratio": {v: summary[v]["ratio"] for v in VARIANTS if v != "plain"},
        "variants": summary,
        "settings": VARIANTS,
        "wall_seconds": round(time.perf_counter() - started, 1),
        "runs": [{k: r[k] for k in ("variant", "seed", "real_trials", "final_score", "final_single_trial", "rank_tau")} for r in results],
        "machine": machine(),
    }
    if args.plot:
        plot(results, hand_mean, plain_median_final, args.plot)
        figures["plot"] = args.plot
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(figures, indent=2))
    print(json.dumps({k: v for k, v in figures.items() if k not in ("runs", "settings")}, indent=2))


if __name__ == "__main__":
    main()
