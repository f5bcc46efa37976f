"""Surrogate saving on the rover: plain CMA-ES, CMA-ES with our LWR surrogate, and pycma's lq-CMA-ES.

All three minimise robot time on the same fitness: the ``asguard-gait``
kind's distance experiment (N = 7, distance in 10 s on the MuJoCo rover,
maximised), the same seeds, the same x0 (drawn from the run seed as our
CMA-ES wrapper draws it), sigma0 0.5 and the seed's tolerances:

* ``plain`` — a CMA-ES run through the run service and trial queue on a
  SQLite file, one simulated robot (what an operator gets with no surrogate);
* ``lwr`` (and the variants ``lwr_k2``, ``lwr_k3``, ``lwr_adaptive``) — the
  same run with the LWR sampling strategy of seed 003
  (evolution/sampling.py): after a warm-up, only the candidates with
  the best f̂ + ê get real trials (1, 2 or 3 a generation), the rest are told
  their prediction; ``lwr_adaptive`` grows that number until Kendall's tau
  between model and truth reaches the target;
* ``lq_cma`` — ``cma.fmin_lq_surr2``, pycma's lq-CMA-ES (a global
  linear/quadratic model), with bounds [0, 1] and the same budget.

Every method gets the same budget of real trials.  The figure of merit is
the robot time a user pays: ``trials_to_target`` is the number of real
trials after which the median run's best measured distance first reaches
the plain CMA-ES median's final distance, and ``ratio`` is that number as a
fraction of plain's own.  The simulator is deterministic per gait, so a
real trial's distance is the genome's true distance: the best measured
distance is also what re-measuring the reported genome gives.

    python bench/asguard_surrogate.py --json out/asguard_surrogate.json [--seeds 10] [--first-seed 21] [--budget 200]
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import os
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import local_run, machine, write_json  # noqa: E402

from robot_kinds.asguard_gait import KIND  # noqa: E402
from evolution.cmaes import CMAES, CMAESConfig  # noqa: E402
from server.service import run_rows, views  # noqa: E402
from server.service.local_robot import measure_queued_trials  # noqa: E402

OPTIONS = KIND.parse_options({"experiment": "distance"})
CMAES_SETTINGS = {"sigma0": 0.5, "tolfun": 5e-3, "tolx": 5e-3, "max_generations": 500}  # seed 2.2.3
SURROGATES = {
    "plain": None,
    # The recommended setting: after two fully measured generations (lambda is 9 at
    # N = 7), one real trial a generation, the candidate with the best f^ + e^; every
    # 20th generation in full.  Chosen on seeds 1-20, checked on 21-30 (docs/benchmarks.md).
    "lwr": {"enabled": True, "real_per_generation": 1, "full_real_every": 20, "warmup_samples": 18},
    "lwr_k2": {"enabled": True, "real_per_generation": 2, "full_real_every": 20, "warmup_samples": 18},
    "lwr_k3": {"enabled": True, "real_per_generation": 3, "full_real_every": 10, "warmup_samples": 18},
    "lwr_adaptive": {"enabled": True, "adaptive": True, "adaptive_initial": 2, "adaptive_batch": 1, "tau_target": 0.6,
                     "full_real_every": 10, "warmup_samples": 18},
}


def distance(genome) -> float:
    from sim_fallback.asguard.rover import simulate_trial

    return simulate_trial(KIND.gait(list(genome), OPTIONS), seconds=10.0).distance_m


def best_so_far(values: list[float]) -> list[float]:
    out, best = [], -math.inf
    for v in values:
        best = max(best, v)
        out.append(best)
    return out


def server_run(job: tuple[str, int, int]) -> dict:
    """One run through the run service and queue, in-process: the distances in the order they were measured."""
    method, seed, budget = job
    config = {
        "name": f"bench asguard {method} seed {seed}",
        "optimizer": "cmaes",
        "robot_kind": KIND.name,
        "kind_options": OPTIONS,
        "cmaes": CMAES_SETTINGS,
        "max_real_trials": budget,
        "noise": "off",
        "seed": seed,
    }
    if SURROGATES[method]:
        config["surrogate"] = SURROGATES[method]
    measured: list[float] = []

    def measure(genome, _seed, _seconds):
        measured.append(distance(genome))
        return measured[-1]

    started = time.perf_counter()
    with local_run(config, KIND.name) as (db, run_id, robot_id):
        measure_queued_trials(db, robot_id, measure)
        with db.read() as s:
            shown = views.run_view(s, run_rows.get_run(s, run_id))
    return {"method": method, "seed": seed, "distances": measured, "end_reason": shown.end_reason,
            "generations": shown.generation, "wall_s": round(time.perf_counter() - started, 1)}


def lq_cma_run(job: tuple[str, int, int]) -> dict:
    _, seed, budget = job
    import cma

    x0 = CMAES(CMAESConfig(**CMAES_SETTINGS), KIND.genome_space(OPTIONS), KIND.direction(OPTIONS), seed).x0
    measured: list[float] = []

    def objective(x):
        if len(measured) >= budget:  # pycma's maxfevals is checked per generation; the budget is exact here
            return math.nan
        measured.append(distance(np.clip(x, 0.0, 1.0)))
        return -measured[-1]  # pycma minimises

    options = {"bounds": [[0.0] * 7, [1.0] * 7], "tolfun": CMAES_SETTINGS["tolfun"], "tolx": CMAES_SETTINGS["tolx"],
               "maxiter": CMAES_SETTINGS["max_generations"], "maxfevals": budget, "seed": seed + 1, "verbose": -9}
    started = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, es = cma.fmin_lq_surr2(objective, x0, CMAES_SETTINGS["sigma0"], options)
    return {"method": "lq_cma", "seed": seed, "distances": measured[:budget], "end_reason": ", ".join(map(str, es.stop())),
            "generations": es.countiter, "wall_s": round(time.perf_counter() - started, 1)}


def run_job(job: tuple[str, int, int]) -> dict:
    return lq_cma_run(job) if job[0] == "lq_cma" else server_run(job)


def median_curve(runs: list[dict], budget: int) -> list[float]:
    """Median over seeds of the best distance after t real trials, t = 1..budget (a run that stopped keeps its best)."""
    curves = []
    for r in runs:
        curve = best_so_far(r["distances"]) or [-math.inf]
        curves.append(curve + [curve[-1]] * (budget - len(curve)))
    return [statistics.median(c[t] for c in curves) for t in range(budget)]


def trials_to(curve: list[float], target: float) -> int | None:
    return next((t + 1 for t, value in enumerate(curve) if value >= target), None)


def summarise(results: list[dict], budget: int) -> dict:
    by_method: dict[str, list[dict]] = {}
    for r in results:
        by_method.setdefault(r["method"], []).append(r)
    curves = {m: median_curve(rs, budget) for m, rs in by_method.items()}
    target = curves["plain"][-1]
    plain_trials = trials_to(curves["plain"], target)
    methods = {}
    for m, rs in by_method.items():
        trials = trials_to(curves[m], target)
        methods[m] = {
            "trials_to_target": trials,
            "ratio": None if trials is None else round(trials / plain_trials, 3),
            "median_final_distance_m": round(float(curves[m][-1]), 3),
            "seeds_reaching_target": sum(1 for r in rs if best_so_far(r["distances"] or [-math.inf])[-1] >= target),
            "median_trials_used": statistics.median(len(r["distances"]) for r in rs),
            "median_generations": statistics.median(r["generations"] for r in rs),
            "end_reasons": sorted({r["end_reason"].split(":")[0] for r in rs}),
        }
    return {"target_distance_m": round(float(target), 3), "plain_trials_to_target": plain_trials, "methods": methods,
            "ratio": {m: methods[m]["ratio"] for m in methods if m != "plain"},
            "median_curves": {m: [round(v, 3) for v in c] for m, c in curves.items()}}


def plot(summary: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for method, curve in summary["median_curves"].items():
        ax.plot(range(1, len(curve) + 1), curve, label=method)
    ax.axhline(summary["target_distance_m"], color="grey", linestyle=":", label="plain's final median")
    ax.set_xlabel("real trials (10 s each)")
    ax.set_ylabel("best distance so far, median over seeds (m)")
    ax.set_title("AsGuard rover, N = 7 distance: robot time to a good gait")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--plot", help="write a PNG of the median curves here")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--first-seed", type=int, default=1, help="seeds are FIRST .. FIRST+SEEDS-1 (a held-out set: 11)")
    parser.add_argument("--budget", type=int, default=200, help="real trials per run")
    parser.add_argument("--methods", nargs="+", default=["plain", "lwr", "lwr_k3", "lq_cma"], help=f"of {[*SURROGATES, 'lq_cma']}")
    args = parser.parse_args()
    if "plain" not in args.methods:
        parser.error("plain is the reference: keep it in --methods")

    jobs = [(m, seed, args.budget) for m in args.methods for seed in range(args.first_seed, args.first_seed + args.seeds)]
    started = time.perf_counter()
    with multiprocessing.get_context("spawn").Pool(min(2, os.cpu_count() or 1)) as pool:
        results = []
        for done, result in enumerate(pool.imap_unordered(run_job, jobs), 1):
            results.append(result)
            best = max(result["distances"], default=float("nan"))
            print(f"[{done}/{len(jobs)}] {result['method']} seed {result['seed']}: best {best:.2f} m after {len(result['distances'])} trials", flush=True)
    summary = summarise(results, args.budget)
    figures = {
        "benchmark": "asguard_surrogate",
        "command": "python bench/asguard_surrogate.py " + " ".join(sys.argv[1:]),
        "machine": machine(),
        "seeds": list(range(args.first_seed, args.first_seed + args.seeds)),
        "budget": args.budget,
        "cmaes": CMAES_SETTINGS,
        "surrogates": {m: SURROGATES[m] for m in args.methods if m in SURROGATES},
        "wall_s": round(time.perf_counter() - started, 1),
        **summary,
        "runs": [{k: v for k, v in r.items() if k != "distances"} | {"best_m": round(max(r["distances"], default=math.nan), 3)} for r in results],
    }
    write_json(args.json, figures)
    if args.plot:
        plot(summary, args.plot)
    for m, row in summary["methods"].items():
        print(f"{m:13s} trials to {summary['target_distance_m']:.2f} m: {row['trials_to_target']}  ratio {row['ratio']}  final median {row['median_final_distance_m']} m")


if __name__ == "__main__":
    main()
