"""evohil's optimizers against what labs use to tune gaits on hardware, on the same simulated rover (issue 27).

The ``asguard-gait`` kind's two experiments, each deterministic (kind option
``trial_variation: none``) and noisy (``lab``: start heading, ground
friction, motor gains and encoder zeros drawn per trial, see
sim_fallback/asguard/rover.py):

* ``distance``: seven gait parameters, metres in 10 s, maximised;
* ``vertical``: three relative phases at the seed's Fr 0.08 (mode c), the
  vertical COM deviation in mm as the board reports it (IMU), minimised.

The methods, each given the same real-trial budget:

* ``cmaes``, ``cmaes_lwr``, ``gp_bo``: evohil runs through the run service,
  trial queue and conductor on a SQLite file (``measure_queued_trials``, one
  simulated robot): CMA-ES plain (sigma0 0.5, the seed's tolerances, as
  bench/asguard_surrogate.py), CMA-ES with the LWR surrogate's recommended
  setting, and evohil's Gaussian-process BO (evolution/gp_bo.py, defaults).
  What they report is what the server shows as the run's best: with the
  kind's default noise handling (``off``: the luckiest single trial) and,
  for the ``*_est`` variants, ``{"estimate": "lwr"}`` (the best LWR estimate,
  no extra trials);
* ``lq_cma``: pycma's lq-CMA-ES (``cma.fmin_lq_surr2``), reporting pycma's
  ``xbest``;
* ``tpe``: Optuna's TPE, multivariate, reporting ``study.best_params``;
* ``bo_gp``: the ``bayesian-optimization`` package (a GP on scikit-learn),
  its defaults, reporting ``.max``.  (Ax/BoTorch and Optuna's GP sampler
  need PyTorch: several GB, no GPU here; not tried.)

Every method's k-th trial of a run uses the same trial seed, so noise is
paired across methods.  The budgets are prefixes of one run: the reported
gait at budget b is what the method reported after its b-th trial (none of
the other methods here sizes itself by the budget; the racing finale does,
so ``cmaes_race`` and ``cmaes_lwr_race`` are one run per budget).  A reported gait's **honest
value** is its mean over 10 fresh trials, on seeds no search used, the same
for every method; its best single trial is not its worth under noise.
``cpu_s_per_trial`` is the CPU the method spent per trial choosing its
trials (for evohil's, the whole server path in-process), simulation excluded.

Seeds: the reporting seeds (default 101-110) are apart from every seed used
to choose a setting (LWR's on 1-20 in bench/asguard_surrogate.py; gp-bo's
defaults on a noisy sphere, not on the rover).

    python bench/gait_peers.py --json out/gait_peers.json --plot docs/gait_peers.png
    python bench/gait_peers.py --quick --json out/gait_peers_quick.json      # under 10 minutes
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import statistics
import sys
import time
import warnings
from importlib import metadata
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import local_run, machine, write_json  # noqa: E402

from evolution.cmaes import CMAES, CMAESConfig  # noqa: E402
from robot_kinds.asguard_gait import KIND  # noqa: E402

EXPERIMENTS = {
    "distance": {"experiment": "distance"},
    "vertical": {"experiment": "vertical", "mode": "c", "froude": 0.08},
}
CMAES_SETTINGS = {"sigma0": 0.5, "tolfun": 5e-3, "tolx": 5e-3, "max_generations": 500}  # seed 2.2.3
LWR_SURROGATE = {"enabled": True, "real_per_generation": 1, "full_real_every": 20, "warmup_samples": 18}  # bench/asguard_surrogate.py
LWR_ESTIMATE = {"estimate": "lwr"}  # report the best LWR estimate; no extra trials
# name -> (library, optimizer, its settings, surrogate, noise) for evohil's; peers are below
EVOHIL_METHODS = {
    "cmaes": ("evohil", "cmaes", CMAES_SETTINGS, None, None),
    "cmaes_lwr": ("evohil", "cmaes", CMAES_SETTINGS, LWR_SURROGATE, None),
    "cmaes_lwr_est": ("evohil", "cmaes", CMAES_SETTINGS, LWR_SURROGATE, LWR_ESTIMATE),
    "gp_bo": ("evohil", "gp-bo", {}, None, None),
    "gp_bo_est": ("evohil", "gp-bo", {}, None, LWR_ESTIMATE),
    # The racing finale (the "race" preset: successive halving of the 8 best estimates over the last 30 % of
    # max_real_trials) sizes itself by the budget: one run per budget, not prefixes of one.
    "cmaes_race": ("evohil", "cmaes", CMAES_SETTINGS, None, "race"),
    "cmaes_lwr_race": ("evohil", "cmaes", CMAES_SETTINGS, LWR_SURROGATE, {"estimate": "lwr", "race_fraction": 0.3}),
}
PER_BUDGET = {"cmaes_race", "cmaes_lwr_race"}
PEERS = {"lq_cma": "cma", "tpe": "optuna", "bo_gp": "bayesian-optimization"}
# evohil's gp-bo asked and told directly (no server), reporting its own posterior-mean recommendation
DIRECT = {"gp_bo_model": "evohil"}
METHODS = [*EVOHIL_METHODS, *DIRECT, *PEERS]
# The kind's recommended method by experiment (README, "An AsGuard-like rover on CAN"): CMA-ES with the
# LWR surrogate for distance (a fifth of plain's robot time, bench/asguard_surrogate.py), the seed's CMA-ES for vertical.
EVOHIL_DEFAULTS = {"distance": "cmaes_lwr", "vertical": "cmaes"}
EVOHIL_DEFAULT = EVOHIL_DEFAULTS["distance"]
HONEST_TRIALS = 10


# -- the rover -----------------------------------------------------------------------------
def options_for(experiment: str, noisy: bool) -> dict:
    return KIND.parse_options({**EXPERIMENTS[experiment], "trial_variation": "lab" if noisy else "none"})


def trial_seed(run_seed: int, stream: int, k: int) -> int:
    return int(np.random.SeedSequence([run_seed, stream, k]).generate_state(1)[0])


SEARCH_STREAM, HONEST_STREAM = 0x5EA, 0x40E5


class Rover:
    """The simulated rover of one run: fitness of a gait on a trial seed, and the CPU seconds it took."""

    def __init__(self, experiment: str, noisy: bool) -> None:
        from sim_fallback.asguard.rover import RoverSettings

        self.options = options_for(experiment, noisy)
        self.settings = RoverSettings.for_variation(self.options["trial_variation"])
        self.experiment = experiment
        self.cpu_s = 0.0

    def fitness(self, genome, seed: int) -> float:
        from sim_fallback.asguard.rover import simulate_trial

        started = time.process_time()
        outcome = simulate_trial(KIND.gait([float(v) for v in genome], self.options), seconds=10.0, settings=self.settings, seed=seed)
        self.cpu_s += time.process_time() - started
        return outcome.distance_m if self.experiment == "distance" else outcome.imu_deviation_mm


# -- the methods: each returns the genome it reports after each budget ------------------------
def evohil_run(method: str, rover: Rover, seed: int, budgets: list[int], settings_overrides: dict | None = None) -> dict[int, list[float]]:
    """``settings_overrides``: the optimizer's settings over the method's own (bench/sim_informed.py: CMA-ES from a simulated run's best)."""
    from server.service import run_rows, views
    from server.service.local_robot import measure_queued_trials

    _, optimizer, settings, surrogate, noise = EVOHIL_METHODS[method]
    if settings_overrides:
        settings = {**settings, **settings_overrides}
    config = {"name": f"bench {method} seed {seed}", "optimizer": optimizer, "robot_kind": KIND.name, "kind_options": rover.options,
              "max_real_trials": max(budgets), "seed": seed}
    if optimizer == "gp-bo":
        config["gp_bo"] = {**settings, "max_evaluations": max(budgets)}
    else:
        config["cmaes"] = settings
    if surrogate:
        config["surrogate"] = surrogate
    if noise:
        config["noise"] = noise
    reported: dict[int, list[float]] = {}
    measured = 0
    with local_run(config, KIND.name) as (db, run_id, robot_id):

        def measure(genome, _server_seed, _seconds):
            nonlocal measured
            measured += 1
            return rover.fitness(genome, trial_seed(seed, SEARCH_STREAM, measured))

        def after_each():
            if measured in budgets:
                with db.read() as s:
                    best = views.run_view(s, run_rows.get_run(s, run_id)).best
                reported[measured] = list(best.genome)

        measure_queued_trials(db, robot_id, measure, after_each)
        if measured < max(budgets):  # the run ended early (pycma's tolerances): its last report stands for the larger budgets
            with db.read() as s:
                final = list(views.run_view(s, run_rows.get_run(s, run_id)).best.genome)
            reported.update({b: final for b in budgets if b > measured})
    return reported


class Budgeted:
    """A peer's objective: counts trials, and records the peer's report at each budget via ``report()``."""

    def __init__(self, rover: Rover, seed: int, budgets: list[int], sign: float) -> None:
        self.rover, self.seed, self.budgets, self.sign = rover, seed, budgets, sign
        self.trials: list[tuple[list[float], float]] = []

    def measure(self, genome) -> float:
        value = self.rover.fitness(genome, trial_seed(self.seed, SEARCH_STREAM, len(self.trials) + 1))
        self.trials.append(([float(v) for v in genome], value))
        return value

    def best_single(self) -> list[float]:
        """The luckiest trial so far, by the kind's direction: what pycma's xbest, Optuna's best_params and bayes_opt's max report."""
        return max(self.trials, key=lambda t: self.sign * t[1])[0]


def lq_cma_run(rover: Rover, seed: int, budgets: list[int], sign: float) -> dict[int, list[float]]:
    import cma

    dimension = KIND.genome_space(rover.options).dimension
    x0 = CMAES(CMAESConfig(**CMAES_SETTINGS), KIND.genome_space(rover.options), KIND.direction(rover.options), seed).x0
    run, reported = Budgeted(rover, seed, budgets, sign), {}

    def objective(x):
        if len(run.trials) >= max(budgets):  # pycma checks maxfevals per generation; the budget is exact here
            return math.nan
        value = run.measure(np.clip(x, 0.0, 1.0))
        if len(run.trials) in budgets:
            reported[len(run.trials)] = run.best_single()
        return -sign * value  # pycma minimises

    options = {"bounds": [[0.0] * dimension, [1.0] * dimension], "tolfun": CMAES_SETTINGS["tolfun"], "tolx": CMAES_SETTINGS["tolx"],
               "maxiter": CMAES_SETTINGS["max_generations"], "maxfevals": max(budgets), "seed": seed + 1, "verbose": -9}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cma.fmin_lq_surr2(objective, x0, CMAES_SETTINGS["sigma0"], options)
    reported.update({b: run.best_single() for b in budgets if b > len(run.trials)})  # stopped early: its last report stands
    return reported


def tpe_run(rover: Rover, seed: int, budgets: list[int], sign: float) -> dict[int, list[float]]:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    dimension = KIND.genome_space(rover.options).dimension
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # multivariate=True is marked experimental
        sampler = optuna.samplers.TPESampler(multivariate=True, seed=seed)
    study = optuna.create_study(direction="maximize" if sign > 0 else "minimize", sampler=sampler)
    run, reported = Budgeted(rover, seed, budgets, sign), {}
    while len(run.trials) < max(budgets):
        trial = study.ask()
        genome = [trial.suggest_float(f"x{i}", 0.0, 1.0) for i in range(dimension)]
        study.tell(trial, run.measure(genome))
        if len(run.trials) in budgets:
            reported[len(run.trials)] = [study.best_params[f"x{i}"] for i in range(dimension)]
    return reported


def bo_gp_run(rover: Rover, seed: int, budgets: list[int], sign: float) -> dict[int, list[float]]:
    from bayes_opt import BayesianOptimization

    dimension = KIND.genome_space(rover.options).dimension
    names = [f"x{i}" for i in range(dimension)]
    optimizer = BayesianOptimization(f=None, pbounds={n: (0.0, 1.0) for n in names}, random_state=seed, verbose=0, allow_duplicate_points=True)
    run, reported = Budgeted(rover, seed, budgets, sign), {}
    initial = 5  # the package's maximize() default init_points
    rng = np.random.default_rng(seed)
    while len(run.trials) < max(budgets):
        if len(run.trials) < initial:
            point = dict(zip(names, rng.uniform(0.0, 1.0, dimension)))
        else:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                point = optimizer.suggest()
        value = run.measure([point[n] for n in names])
        optimizer.register(params=point, target=sign * value)  # the package maximises
        if len(run.trials) in budgets:
            reported[len(run.trials)] = [optimizer.max["params"][n] for n in names]
    return reported


def warm_up() -> None:
    """Import every method's modules before any is timed: a first import is not a method's choosing."""
    import bayes_opt  # noqa: F401
    import cma  # noqa: F401
    import optuna  # noqa: F401
    import sklearn.gaussian_process  # noqa: F401

    import server.service.local_robot  # noqa: F401
    import server.service.views  # noqa: F401
    from sim_fallback.asguard.rover import simulate_trial

    simulate_trial(KIND.gait([0.5] * 7, options_for("distance", False)), seconds=0.5)


def gp_bo_model_run(rover: Rover, seed: int, budgets: list[int], sign: float) -> dict[int, list[float]]:
    from evolution.gp_bo import GaussianProcessBO, GPBOConfig
    from evolution.optimizer import Evaluation

    space = KIND.genome_space(rover.options)
    optimizer = GaussianProcessBO(GPBOConfig(max_evaluations=max(budgets)), space, KIND.direction(rover.options), seed)
    run, reported = Budgeted(rover, seed, budgets, sign), {}
    while optimizer.stop() is None:
        for candidate in optimizer.ask(1):  # one robot: what the server asks with one
            optimizer.tell([Evaluation(candidate.number, run.measure(candidate.genome))])
            if len(run.trials) in budgets:
                reported[len(run.trials)] = optimizer.recommended()[1]
    return reported


def run_job(job: tuple[str, str, bool, int, tuple[int, ...]]) -> dict:
    method, experiment, noisy, seed, budgets = job
    rover = Rover(experiment, noisy)
    sign = KIND.direction(rover.options).sign
    started_cpu, started = time.process_time(), time.perf_counter()
    if method in PER_BUDGET:
        reported = {}
        for budget in budgets:
            reported.update(evohil_run(method, rover, seed, [budget]))
    elif method in EVOHIL_METHODS:
        reported = evohil_run(method, rover, seed, list(budgets))
    else:
        runner = {"gp_bo_model": gp_bo_model_run, "lq_cma": lq_cma_run, "tpe": tpe_run, "bo_gp": bo_gp_run}[method]
        reported = runner(rover, seed, list(budgets), sign)
    choosing_cpu_s = time.process_time() - started_cpu - rover.cpu_s
    trials = sum(budgets) if method in PER_BUDGET else (max(reported) if reported else 0)
    honest = {}
    for budget, genome in sorted(reported.items()):
        honest[budget] = statistics.fmean(rover.fitness(genome, trial_seed(seed, HONEST_STREAM, j)) for j in range(HONEST_TRIALS))
    return {"method": method, "experiment": experiment, "noisy": noisy, "seed": seed, "trials": trials,
            "honest": {str(b): round(v, 4) for b, v in honest.items()},
            "reported_genome": {str(b): [round(x, 5) for x in g] for b, g in sorted(reported.items())},
            "choosing_cpu_s_per_trial": round(choosing_cpu_s / max(trials, 1), 5), "wall_s": round(time.perf_counter() - started, 1)}


# -- summary ----------------------------------------------------------------------------------
def library_of(method: str) -> tuple[str, str]:
    if method in EVOHIL_METHODS or method in DIRECT:
        from server.version import __version__

        return "evohil", __version__
    name = PEERS[method]
    return name, metadata.version(name)


def installed_mb(*distributions: str) -> float:
    """The installed size of these distributions' files, in MB."""
    total = 0
    for name in distributions:
        for file in metadata.distribution(name).files or []:
            path = Path(file.locate())
            if path.is_file():
                total += path.stat().st_size
    return round(total / 1e6, 1)


def quartiles(values: list[float]) -> tuple[float, float, float]:
    q1, median, q3 = np.percentile(values, [25, 50, 75])
    return float(q1), float(median), float(q3)


def summarise(results: list[dict], budgets: list[int]) -> list[dict]:
    rows = []
    groups: dict[tuple[str, str, bool], list[dict]] = {}
    for r in results:
        groups.setdefault((r["method"], r["experiment"], r["noisy"]), []).append(r)
    for (method, experiment, noisy), runs in sorted(groups.items(), key=lambda g: (g[0][1], g[0][2], METHODS.index(g[0][0]))):
        library, version = library_of(method)
        for budget in budgets:
            values = [r["honest"][str(budget)] for r in runs if str(budget) in r["honest"]]
            if not values:
                continue
            q1, median, q3 = quartiles(values)
            rows.append({"name": method, "library": library, "version": version, "experiment": experiment, "noisy": noisy, "budget": budget,
                         "honest_median": round(median, 3), "honest_q1": round(q1, 3), "honest_q3": round(q3, 3), "seeds": len(values),
                         "cpu_s_per_trial": round(statistics.median(r["choosing_cpu_s_per_trial"] for r in runs), 4),
                         "evohil_default": method == EVOHIL_DEFAULTS[experiment], "unit": KIND.fitness_unit(options_for(experiment, noisy))})
    return rows


def goals(rows: list[dict], budgets: list[int]) -> dict:
    """The issue's first two goals, read from the noisy distance rows."""
    noisy = {(r["name"], r["budget"]): r["honest_median"] for r in rows if r["experiment"] == "distance" and r["noisy"]}
    beaten = []
    for budget in budgets:
        ours = noisy.get((EVOHIL_DEFAULT, budget))
        for (name, b), value in noisy.items():
            if b == budget and name != EVOHIL_DEFAULT and ours is not None and value > ours:
                beaten.append({"budget": budget, "by": name, "default": ours, "peer": value})
    plain_200, default_50 = noisy.get(("cmaes", 200)), noisy.get((EVOHIL_DEFAULT, 50))
    return {
        "default": EVOHIL_DEFAULT,
        "default_beaten_on_noisy_distance": beaten,
        "default_at_50_over_plain_at_200": None if not (plain_200 and default_50) else round(default_50 / plain_200, 3),
    }


def plot(rows: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {method: plt.get_cmap("tab20")(i % 20) for i, method in enumerate(METHODS)}  # one colour per method in every panel
    panels = sorted({(r["experiment"], r["noisy"]) for r in rows})
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.6), squeeze=False)
    for ax, (experiment, noisy) in zip(axes[0], panels):
        shown = [r for r in rows if (r["experiment"], r["noisy"]) == (experiment, noisy)]
        for method in METHODS:
            mine = sorted((r for r in shown if r["name"] == method), key=lambda r: r["budget"])
            if not mine:
                continue
            budgets = [r["budget"] for r in mine]
            style = {"linewidth": 3.0} if method == EVOHIL_DEFAULTS[experiment] else {"linestyle": "--" if method in PEERS else "-", "linewidth": 1.3}
            ax.plot(budgets, [r["honest_median"] for r in mine], marker="o", markersize=3.5, label=method, color=colours[method], **style)
        ax.set_xscale("log")
        ax.minorticks_off()
        ticks = sorted({r["budget"] for r in shown})
        ax.set_xticks(ticks, labels=[str(b) for b in ticks])
        ax.set_xlabel("real trials")
        ax.set_ylabel(f"honest value, median of seeds ({shown[0]['unit']})")
        ax.set_title(f"{experiment}, {'noisy (lab)' if noisy else 'deterministic'}" + (", lower is better" if experiment == "vertical" else ""), fontsize=10)
    handles = {}
    for ax in axes[0]:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, handle)
    order = [m for m in METHODS if m in handles]
    fig.legend([handles[m] for m in order], [f"{m} (distance's default)" if m == EVOHIL_DEFAULT else m for m in order],
               loc="lower center", ncol=min(len(order), 7), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--plot", help="write a PNG of the honest medians over budgets here")
    parser.add_argument("--quick", action="store_true", help="2 seeds, budgets 25 and 50: under 10 minutes")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--first-seed", type=int, default=101, help="the reporting seeds FIRST .. FIRST+SEEDS-1, apart from those used to choose settings")
    parser.add_argument("--budgets", default="25,50,100,200")
    parser.add_argument("--experiments", default="distance,vertical")
    parser.add_argument("--noise", default="noisy,deterministic", help="noisy, deterministic or both")
    parser.add_argument("--methods", default=",".join(METHODS), help=f"of {METHODS}")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--merge", nargs="+", metavar="JSON", help="summarise the runs of these earlier outputs together instead of running (a later file's run replaces an earlier one's)")
    args = parser.parse_args()
    if args.merge:
        merged = [json.loads(Path(path).read_text()) for path in args.merge]
        # A run of a later file replaces the same (method, experiment, noise, seed) of an earlier one: a re-run after a fix.
        results = list({(r["method"], r["experiment"], r["noisy"], r["seed"]): r for m in merged for r in m["runs"]}.values())
        budgets = sorted({b for m in merged for b in m["budgets"]})
        rows = summarise(results, budgets)
        write_json(args.json, {**merged[0], "command": " ".join(m["command"] for m in merged) + " (merged by: python bench/gait_peers.py "
                               + " ".join(sys.argv[1:]) + ")", "seeds": sorted({r["seed"] for r in results}), "budgets": budgets,
                               "wall_s": sum(m["wall_s"] for m in merged), "evohil_default": EVOHIL_DEFAULTS, "goals": goals(rows, budgets),
                               "methods": rows, "runs": results})
        if args.plot:
            plot(rows, args.plot)
        print_rows(rows)
        return
    if args.quick:
        args.seeds, args.budgets = 2, "25,50"
    budgets = sorted(int(b) for b in args.budgets.split(","))
    methods = args.methods.split(",")
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        parser.error(f"unknown methods {unknown}; known: {METHODS}")
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    noise = [{"noisy": True, "deterministic": False}[n] for n in args.noise.split(",")]
    jobs = [(m, e, n, s, tuple(budgets)) for e in args.experiments.split(",") for n in noise for m in methods for s in seeds]
    jobs.sort(key=lambda j: j[0] not in ("gp_bo", "gp_bo_est", "gp_bo_model", "bo_gp"))  # the slowest first, so the pool ends together
    started = time.perf_counter()
    results = []
    with multiprocessing.get_context("spawn").Pool(args.workers, initializer=warm_up) as pool:
        for done, r in enumerate(pool.imap_unordered(run_job, jobs), 1):
            results.append(r)
            print(f"[{done}/{len(jobs)}] {r['method']:13s} {r['experiment']:8s} {'noisy' if r['noisy'] else 'det.':5s} seed {r['seed']}: "
                  f"honest {r['honest']} in {r['wall_s']} s", file=sys.stderr, flush=True)
    rows = summarise(results, budgets)
    figures = {
        "benchmark": "gait_peers",
        "command": "python bench/gait_peers.py " + " ".join(sys.argv[1:]),
        "machine": machine(),
        "seeds": seeds,
        "budgets": budgets,
        "honest_trials": HONEST_TRIALS,
        "evohil_default": EVOHIL_DEFAULTS,
        "settings": {"cmaes": CMAES_SETTINGS, "lwr_surrogate": LWR_SURROGATE, "lwr_estimate": LWR_ESTIMATE},
        "install_mb": {"gp-bo (scikit-learn, scipy, joblib, threadpoolctl)": installed_mb("scikit-learn", "scipy", "joblib", "threadpoolctl"),
                       "optuna (without its own deps)": installed_mb("optuna"),
                       "bayesian-optimization (without scikit-learn)": installed_mb("bayesian-optimization")},
        "wall_s": round(time.perf_counter() - started, 1),
        "goals": goals(rows, budgets),
        "methods": rows,
        "runs": results,
    }
    write_json(args.json, figures)
    if args.plot:
        plot(rows, args.plot)
    print_rows(rows)


def print_rows(rows: list[dict]) -> None:
    for r in rows:
        print(f"{r['experiment']:8s} {'noisy' if r['noisy'] else 'det.':5s} {r['budget']:>4} {r['name']:13s} {r['honest_median']:8.3f} "
              f"[{r['honest_q1']:.3f}, {r['honest_q3']:.3f}] {r['unit']}  cpu {r['cpu_s_per_trial']:.4f} s/trial", file=sys.stderr)


if __name__ == "__main__":
    main()
