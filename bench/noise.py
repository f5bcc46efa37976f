"""Noise-aware evolution on the simulated maze: what the reported genome is really worth, per real-trial budget.

Every run goes through the real run service and trial queue on a SQLite file,
with the simulated maze (start-pose noise) as its one robot, and stops at its
real-trial budget (``max_real_trials``).  The GA is the seed's (population
10, its operators and rates); only the ``noise`` settings differ:

* ``off``            — the seed, bit for bit: reports its luckiest single trial;
* ``estimate``       — the same search, reports the best shrunk-mean estimate;
* ``estimate_lwr``   — the same search, reports the best LWR estimate;
* ``select``         — the GA selects on the shrunk estimate; reports by it;
* ``remeasure``      — as ``select``, plus 2 re-measurements a generation of the best estimates;
* ``race``           — the plain search for 70 % of the budget, then successive halving of the 8 best;
* ``race_lwr``       — as ``race``, candidates and halving by the LWR estimate;
* ``pooled_lwr``     — the GA selects on the pooled (shrunk) trials, the run reports by the LWR estimate;
* ``pooled_race_lwr`` — as ``pooled_lwr`` for 70 % of the budget, then successive halving by LWR;
* ``smoothed_race_lwr`` — as ``pooled_race_lwr``, plus 2 re-measurements a generation;
* ``gate``           — the seed's LWR gate (k = 3 by f̂ + ê, every 5th generation real), reporting by estimate;
* ``smoothed_race_lucb`` — as ``smoothed_race_lwr``, its re-measurements for the leader and its likeliest challengers (LUCB);
* ``race_lwr_lucb``  — as ``race_lwr``, plus 2 LUCB re-measurements a generation (the GA is still told its own trials);
* ``smoothed_race_c4`` / ``_c16`` / ``_f20`` / ``_f40`` — the default with 4 or 16 finale candidates, or 20 % or 40 % of the budget for the finale.

The honest score of a run is its reported genome's mean count over 20 fresh
start poses it never saw (bench/surrogate.py's poses).  The drift experiment
(``--drift``) gives each of two simulated robots its own wheel speed and a
battery that sags with use; the ``race`` variant then runs with and without
calibration trials of the hand-designed controller.

    python bench/noise.py --seeds 20 --budgets 100 200 400 --json out/noise.json [--plot docs/noise.png]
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
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine  # noqa: E402
from surrogate import SCORE_POSES, SCORE_SEED_BASE, quartiles, score  # noqa: E402

from evolution.surrogate import kendall_tau  # noqa: E402
from server.schemas import parse_run_config  # noqa: E402
from server.service import estimates as estimate_service  # noqa: E402
from server.service import run_rows, runs, views  # noqa: E402
from evolution.noise import NOISE_PRESETS  # noqa: E402
from server.service.local_robot import measure_queued_trials, measure_round_robin  # noqa: E402
from server.service.robots import register_robot  # noqa: E402
from server.store.db import Database  # noqa: E402
from server.store.migrate import upgrade  # noqa: E402
from robot_kinds import KINDS  # noqa: E402
from robot_kinds.base import mark_of_trial  # noqa: E402
from sim_fallback.maze import HAND_DESIGNED_GENOME, mean_rotation_count, simulate_trial  # noqa: E402
from sim_fallback.maze.drift import DriftingRobot  # noqa: E402

OFF_REFERENCE_BUDGET = 200  # the seed's 10 x 20
GA = {"population_size": 10, "generations": 100_000}  # the budget ends every run
GATE = {"enabled": True, "real_per_generation": 3, "full_real_every": 5, "warmup_samples": 20, "on_duplicate": "reuse"}
SMOOTHED_RACE = {"estimate": "lwr", "select_on": "pooled", "remeasure_per_generation": 2, "race_fraction": 0.3}  # the preset "smoothed-race"
VARIANTS: dict[str, dict] = {
    "off": {"noise": "off"},
    "estimate": {"noise": "estimate"},
    "estimate_lwr": {"noise": {"estimate": "lwr"}},
    "select": {"noise": {"select_on": "estimate"}},
    "remeasure": {"noise": "smoothed"},
    "race": {"noise": "race"},
    "race_lwr": {"noise": {"race_fraction": 0.3, "estimate": "lwr"}},
    "pooled_lwr": {"noise": {"select_on": "pooled", "estimate": "lwr"}},
    "pooled_race_lwr": {"noise": {"select_on": "pooled", "estimate": "lwr", "race_fraction": 0.3}},
    "smoothed_race_lwr": {"noise": "smoothed-race"},
    # issue 26: the finale's survivors of a round on common start poses (paired), ranked by estimate or by their finale trials alone
    "smoothed_race_common": {"noise": {**SMOOTHED_RACE, "race_poses": "common"}},
    "smoothed_race_common_ranked": {"noise": {**SMOOTHED_RACE, "race_poses": "common", "race_rank": "race-trials"}},
    "gate": {"noise": "estimate", "surrogate": GATE},
    # issue 26: the re-measurements go to the leader and its likeliest challengers (LUCB), not to the two best estimates
    "smoothed_race_lucb": {"noise": {**SMOOTHED_RACE, "remeasure_pick": "lucb"}},
    # the seed's search (told its own trials), LUCB re-measurements for the estimates, and the LWR finale
    "race_lwr_lucb": {"noise": {"race_fraction": 0.3, "estimate": "lwr", "remeasure_per_generation": 2, "remeasure_pick": "lucb"}},
    # issue 26: the default's finale with more or fewer candidates, and a larger or smaller share of the budget
    "smoothed_race_c4": {"noise": {**SMOOTHED_RACE, "race_candidates": 4}},
    "smoothed_race_c16": {"noise": {**SMOOTHED_RACE, "race_candidates": 16}},
    "smoothed_race_f20": {"noise": {**SMOOTHED_RACE, "race_fraction": 0.2}},
    "smoothed_race_f40": {"noise": {**SMOOTHED_RACE, "race_fraction": 0.4}},
    # issue 26: a noise model that fits the outcome (a trial works or wedges): the finale and the report by the 'outcome'
    # estimate, P(working) shrunk toward the run's x the LWR of working trials; on the default's search, and on the seed's
    "smoothed_race_outcome": {"noise": {**SMOOTHED_RACE, "estimate": "outcome"}},
    "race_outcome": {"noise": {"race_fraction": 0.3, "estimate": "outcome"}},
    # issue 26: the operator's pose card: every trial starts on one of N marked poses (its trial seed picks the mark), and
    # the finale's survivors of a round on the same marks; the honest score stays on 20 fresh poses off the card
    "smoothed_race_card8": {"noise": "smoothed-race", "start_pose": {"policy": "operator", "pose_card": {"marks": 8}}},
    "smoothed_race_card20": {"noise": "smoothed-race", "start_pose": {"policy": "operator", "pose_card": {"marks": 20}}},
    "race_lwr_card20": {"noise": {"race_fraction": 0.3, "estimate": "lwr"}, "start_pose": {"policy": "operator", "pose_card": {"marks": 20}}},
    # issue 26, the search's side: a generation's candidates all start from one pose (common random numbers in the GA's
    # selection), the next generation from another; on the seed's search with the LWR finale, and on the default
    "race_lwr_paired": {"noise": {"race_fraction": 0.3, "estimate": "lwr", "search_poses": "generation"}},
    "smoothed_race_paired": {"noise": {**SMOOTHED_RACE, "search_poses": "generation"}},
    "race_lwr_card20_paired": {"noise": {"race_fraction": 0.3, "estimate": "lwr", "search_poses": "generation"},
                               "start_pose": {"policy": "operator", "pose_card": {"marks": 20}}},
    # issue 26's "search or picking", one step further: the seed's GA told each genome's true worth (its mean over 20
    # poses of their own) instead of a trial; what the search itself reaches in this many evaluations, with no noise
    "off_noise_free": {"noise": "off", "measure": "noise-free"},
    # ... and with the GA's settings moved, noise-free still: is the limit the seed's settings or the GA's budget?
    "off_noise_free_elite1": {"noise": "off", "measure": "noise-free", "ga": {**GA, "elitism": 1}},
    "off_noise_free_mut03": {"noise": "off", "measure": "noise-free", "ga": {**GA, "mutation_probability": 0.03}},
    "off_noise_free_pop20": {"noise": "off", "measure": "noise-free", "ga": {**GA, "population_size": 20}},
}
NOISE_FREE_SEED_BASE = 9_000_000  # the noise-free measure's poses: apart from the scoring, oracle and training ones
CURVE_EVERY = 5  # real trials between looks at the reported genome (each look rebuilds the estimates)
TAU_GENOMES = 40  # measured genomes per run whose estimates are compared with the truth


def run_once(job: tuple[str, int, int]) -> dict:
    variant, seed, budget = job
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{tmp}/bench.db"
        upgrade(url)
        db = Database(url)
        config = {"seed": seed, "ga": GA, "max_real_trials": budget, **{k: v for k, v in VARIANTS[variant].items() if k != "measure"}}
        with db.write() as s:
            run_id = runs.create_run(s, parse_run_config(config), default_max_attempts=3).id
            robot_id = register_robot(s, "bench-sim", "rcx-wallfollower")[0].id
        curve: list[list] = []  # (real trials, honest score of the reported genome) whenever it changes
        measured = [0]

        def track() -> None:
            measured[0] += 1
            if measured[0] % CURVE_EVERY:
                return
            with db.read() as s:
                shown = views.run_view(s, run_rows.get_run(s, run_id))
            if shown.best and (not curve or shown.best.genome != curve[-1][2]):
                curve.append([shown.real_trials, score(shown.best.genome), shown.best.genome])

        measure_queued_trials(db, robot_id, trial_measure(config, VARIANTS[variant].get("measure")), track)
        with db.read() as s:
            run = run_rows.get_run(s, run_id)
            shown = views.run_view(s, run)
            if not curve or shown.best.genome != curve[-1][2]:
                curve.append([shown.real_trials, score(shown.best.genome), shown.best.genome])
            taus = estimator_taus(s, run) if variant == "off" and budget == OFF_REFERENCE_BUDGET else None
            oracle = oracle_pick(s, run) if ORACLE else None
        db.dispose()
    if shown.state != "completed":
        raise RuntimeError(f"{variant} seed {seed} budget {budget} ended {shown.state}: {shown.end_reason}")
    return {
        "variant": variant,
        "seed": seed,
        "budget": budget,
        "real_trials": shown.real_trials,
        "reported_genome": shown.best.genome,
        "reported_basis": shown.best_basis,
        "reported_trials": shown.best.trials,
        "reported_estimate": shown.best.estimate,
        "honest": score(shown.best.genome),
        "single_trial_genome_honest": score(shown.best_single_trial.genome),
        "curve": [[t, v] for t, v, _ in curve],
        "estimator_taus": taus,
        "oracle": oracle,
    }


def default_variant() -> str:
    """The variant that is rcx-wallfollower's default noise preset, as a run naming none gets it."""
    preset = KINDS["rcx-wallfollower"].default_noise({})
    return next(name for name, settings in VARIANTS.items() if settings == {"noise": preset})


def trial_measure(config: dict, measure: str | None = None):
    """The simulated trial a run's robot measures: from the pose its trial seed draws (an ideal operator's fresh
    placement), or, with a pose card, from the mark the seed picks (the motors still vary by the seed).
    ``measure`` "noise-free": no trial, the genome's mean over the same 20 poses every time (no robot can give it)."""
    if measure == "noise-free":
        truth = range(NOISE_FREE_SEED_BASE, NOISE_FREE_SEED_BASE + SCORE_POSES)
        return lambda genome, _seed, _s: mean_rotation_count(genome, truth)
    card = (config.get("start_pose") or {}).get("pose_card")
    if not card:
        return lambda genome, trial_seed, _s: simulate_trial(genome, seed=trial_seed).rotation_count
    marks = KINDS["rcx-wallfollower"].pose_card({}, card["marks"])
    return lambda genome, trial_seed, _s: simulate_trial(genome, seed=trial_seed, start_pose=marks[mark_of_trial(trial_seed, len(marks)) - 1].pose).rotation_count


ORACLE = False  # --oracle: each run's best measured genome by its true worth (costs 40 simulated trials a genome)
ORACLE_PICK_SEED_BASE = 8_000_000  # the oracle picks on these poses, and is scored on SCORE_POSES like every run


def oracle_pick(session, run) -> float:
    """The honest score of the best genome the run measured, picked by its mean over 20 other fresh poses.

    What a perfect judge would have reported from the same search: the gap
    between it and the run's reported genome is the picking's, the rest is the
    search's.  Picked on poses apart from the scoring ones, so that the max over
    many genomes does not flatter it.
    """
    from sqlalchemy import select

    from server.store.models import Individual, Trial
    from server.store.states import IndividualPurpose, TrialState

    genomes = set(session.scalars(
        select(Individual.genome).join(Trial, Trial.individual_id == Individual.id)
        .where(Individual.run_id == run.id, Trial.state == TrialState.DONE, Individual.purpose != IndividualPurpose.REFERENCE)
    ))
    picking = range(ORACLE_PICK_SEED_BASE, ORACLE_PICK_SEED_BASE + SCORE_POSES)
    best = max(genomes, key=lambda g: mean_rotation_count(g, picking))
    return score(best)


DRIFT_ROBOTS = ({"wheel_speed": 1.1, "battery_sag": 0.3, "battery_trials": 60}, {"wheel_speed": 0.8, "battery_sag": 0.3, "battery_trials": 60})
DRIFT_CALIBRATION = {"reference_genome": HAND_DESIGNED_GENOME, "calibrate_every": 10}


def drift_once(job: tuple[str, int, int, bool]) -> dict:
    """A run on two drifting robots taking turns; calibration trials of the hand-designed controller on or off."""
    variant, seed, budget, calibrated = job
    noise = VARIANTS[variant]["noise"]
    noise = dict(NOISE_PRESETS[noise].__dict__) if isinstance(noise, str) else dict(noise)
    if calibrated:
        noise.update(DRIFT_CALIBRATION)
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{tmp}/bench.db"
        upgrade(url)
        db = Database(url)
        config = {"seed": seed, "ga": GA, "max_real_trials": budget, **{k: v for k, v in VARIANTS[variant].items() if k != "noise"}, "noise": noise}
        with db.write() as s:
            run_id = runs.create_run(s, parse_run_config(config), default_max_attempts=3).id
            robots = [(register_robot(s, f"drift-{i}", "rcx-wallfollower")[0].id, DriftingRobot(**params)) for i, params in enumerate(DRIFT_ROBOTS)]
        measure_round_robin(db, [(rid, lambda g, trial_seed, secs, r=robot: r.measure(g, trial_seed, secs)) for rid, robot in robots])
        with db.read() as s:
            shown = views.run_view(s, run_rows.get_run(s, run_id))
        db.dispose()
    if shown.state != "completed":
        raise RuntimeError(f"drift {variant} seed {seed} ended {shown.state}: {shown.end_reason}")
    return {"variant": variant, "seed": seed, "budget": budget, "calibrated": calibrated, "honest": score(shown.best.genome), "real_trials": shown.real_trials, "reported_genome": shown.best.genome}


def calibration_spread(every: int, trials_per_robot: int = 100, repeats: int = 3) -> dict:
    """What calibration removes: the spread drift puts on one fixed value, before and after calibrate().

    The drifting robots above measure the hand-designed controller every
    ``every`` of their trials (real simulated reference trials); every other
    trial is a stand-in worth exactly 500 at nominal speed, scaled by the
    robot's speed at that moment.  The coefficient of variation of those
    stand-ins is the drift's share of the noise, raw and calibrated.
    """
    import random

    from evolution.noise import RobotTrial, calibrate

    rng = random.Random(1)
    raw_cv, calibrated_cv = [], []
    for _ in range(repeats):
        robots = [DriftingRobot(**params) for params in DRIFT_ROBOTS]
        trials, stand_in = [], []
        for t in range(trials_per_robot):
            for i, robot in enumerate(robots):
                if t % every == 0:
                    trials.append(RobotTrial(i, t, robot.measure(HAND_DESIGNED_GENOME, rng.randrange(10**7)), True))
                    stand_in.append(False)
                else:
                    trials.append(RobotTrial(i, t, 500.0 * robot.speed, False))
                    robot.trials_run += 1
                    stand_in.append(True)
        calibrated = calibrate(trials, "ratio", float(every))
        for out, values in ((raw_cv, [t.fitness for t in trials]), (calibrated_cv, calibrated)):
            kept = [v for v, keep in zip(values, stand_in) if keep]
            out.append(statistics.pstdev(kept) / statistics.fmean(kept))
    return {"every": every, "raw_cv": round(statistics.fmean(raw_cv), 3), "calibrated_cv": round(statistics.fmean(calibrated_cv), 3)}


def speed_rank_check(genomes: list[str], scales=(0.9, 0.75, 0.6, 0.45), poses: int = 10) -> dict:
    """Does a slower robot rank genomes as a nominal one does?  Kendall tau of 10-pose means, and the count ratio."""
    seeds = range(SCORE_SEED_BASE, SCORE_SEED_BASE + poses)

    def mean(genome: str, scale: float) -> float:
        return statistics.fmean(simulate_trial(genome, seed=s, motor_scale=scale).rotation_count for s in seeds)

    nominal = [mean(g, 1.0) for g in genomes]
    found = {}
    for scale in scales:
        slow = [mean(g, scale) for g in genomes]
        ratios = [b / a for a, b in zip(nominal, slow) if a > 100]
        found[str(scale)] = {"tau_vs_nominal": round(kendall_tau(nominal, slow), 3), "count_ratio": round(statistics.fmean(ratios), 3)}
    return {"genomes": len(genomes), "poses": poses, "by_speed": found}


def summarise_drift(results: list[dict]) -> dict:
    on = {r["seed"]: r["honest"] for r in results if r["calibrated"]}
    off = {r["seed"]: r["honest"] for r in results if not r["calibrated"]}
    paired = [(on[s], off[s]) for s in on if s in off]
    return {
        "robots": DRIFT_ROBOTS,
        "calibration": {k: v for k, v in DRIFT_CALIBRATION.items() if k != "reference_genome"} | {"reference": "hand-designed"},
        "variant": results[0]["variant"] if results else None,
        "budget": results[0]["budget"] if results else None,
        "calibration_off": quartiles(list(off.values())),
        "calibration_on": quartiles(list(on.values())),
        "wins_on_vs_off": round(sum(1.0 if a > b else 0.5 if a == b else 0.0 for a, b in paired) / len(paired), 3) if paired else None,
        "drift_spread": calibration_spread(DRIFT_CALIBRATION["calibrate_every"]),
        "speed_ranks": speed_rank_check(sorted({r["reported_genome"] for r in results})[:60]),
        "runs": results,
    }


def estimator_taus(session, run) -> dict:
    """Kendall tau against the truth (the 20-pose mean) of each estimator, over the run's measured genomes."""
    measurements = estimate_service.real_measurements(session, run)
    keys = sorted(measurements)[:: max(1, len(measurements) // TAU_GENOMES)][:TAU_GENOMES]
    truth = [score(k) for k in keys]
    taus = {"first_trial": kendall_tau([measurements[k][0] for k in keys], truth)}
    for estimator in ("mean", "shrunk", "lwr"):
        run.config = {**run.config, "noise": {**run.config["noise"], "estimate": estimator}}
        found = estimate_service.run_estimates(session, run, measurements)
        taus[estimator] = kendall_tau([found[k].estimate for k in keys], truth)
    return taus


def hold_trials(curve: list[list], threshold: float, real_trials: int) -> float:
    """Real trials from which the reported genome's honest score stays >= threshold to the end of the run."""
    held = math.inf
    for trials, value in curve:
        if value >= threshold:
            held = min(held, trials)
        else:
            held = math.inf
    return held if held <= real_trials else math.inf


def paired_wins(results: list[dict], variant: str, budget: int) -> float | None:
    off = {r["seed"]: r["honest"] for r in results if r["variant"] == "off" and r["budget"] == budget}
    pairs = [(r["honest"], off[r["seed"]]) for r in results if r["variant"] == variant and r["budget"] == budget and r["seed"] in off]
    if not pairs:
        return None
    return round(sum(1.0 if a > b else 0.5 if a == b else 0.0 for a, b in pairs) / len(pairs), 3)


def summarise(results: list[dict], budgets: list[int]) -> dict:
    off_reference = [r["honest"] for r in results if r["variant"] == "off" and r["budget"] == OFF_REFERENCE_BUDGET]
    threshold = statistics.median(off_reference) if off_reference else None
    variants, ratio = {}, {}
    for variant in sorted({r["variant"] for r in results}, key=list(VARIANTS).index):
        per_budget, best_hold = {}, math.inf
        for budget in budgets:
            runs = [r for r in results if r["variant"] == variant and r["budget"] == budget]
            if not runs:
                continue
            q = quartiles([r["honest"] for r in runs])
            holds = [hold_trials(r["curve"], threshold, r["real_trials"]) for r in runs] if threshold is not None else []
            hold = statistics.median(holds) if holds else math.inf
            best_hold = min(best_hold, hold)
            per_budget[str(budget)] = {
                **q,
                "wins_vs_off": paired_wins(results, variant, budget),
                "trials_to_off_200_median": None if math.isinf(hold) else hold,
                "reported_trials_median": statistics.median(r["reported_trials"] for r in runs),
                "real_trials_median": statistics.median(r["real_trials"] for r in runs),
            }
            if all(r.get("oracle") is not None for r in runs):  # --oracle: what a perfect judge would have picked
                per_budget[str(budget)]["oracle"] = quartiles([r["oracle"] for r in runs])
        variants[variant] = per_budget
        ratio[variant] = None if math.isinf(best_hold) else round(best_hold / OFF_REFERENCE_BUDGET, 3)
    return {"off_200_median": threshold, "variants": variants, "ratio_to_off_median": ratio}


def plot(summary: dict, budgets: list[int], hand: float, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8.5, 5))
    for i, (variant, per_budget) in enumerate(summary["variants"].items()):
        xs = [b for b in budgets if str(b) in per_budget]
        med = [per_budget[str(b)]["median"] for b in xs]
        lo = [per_budget[str(b)]["median"] - per_budget[str(b)]["q1"] for b in xs]
        hi = [per_budget[str(b)]["q3"] - per_budget[str(b)]["median"] for b in xs]
        offset = [x * (1 + 0.012 * (i - len(summary["variants"]) / 2)) for x in xs]
        style = {"color": "black", "lw": 2.5} if variant == "off" else {}
        ax.errorbar(offset, med, yerr=[lo, hi], marker="o", capsize=3, label=variant, **style)
    ax.axhline(hand, ls="--", color="tab:green", label=f"hand-designed {hand:.0f}")
    ax.set_xscale("log")
    ax.set_xticks(budgets, [str(b) for b in budgets])
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_xlabel("real-trial budget")
    ax.set_ylabel(f"honest score of the reported genome (mean of {SCORE_POSES} fresh poses)")
    ax.set_title("Simulated maze: median and IQR over seeds")
    ax.legend(loc="lower right", fontsize=8, ncol=2)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def markdown(figures: dict) -> str:
    """The docs/benchmarks.md tables from a JSON this benchmark wrote."""
    budgets = [str(b) for b in figures["budgets"]]
    off = figures["variants"]["off"]
    lines = [
        "| variant | " + " | ".join(f"{b} trials: median [IQR], wins vs off" for b in budgets) + " | × off at 200 | trials to off's 200-trial median (held) |",
        "|---|" + "---|" * len(budgets) + "---|---|",
    ]
    for variant, per_budget in figures["variants"].items():
        cells = []
        for b in budgets:
            x = per_budget.get(b)
            cells.append("–" if x is None else f"{x['median']:.0f} [{x['q1']:.0f}–{x['q3']:.0f}], {x['wins_vs_off'] * 100:.0f} %")
        at200 = per_budget.get("200")
        times = f"{at200['median'] / off['200']['median']:.2f}" if at200 and off.get("200") else "–"
        ratio = figures["ratio_to_off_median"].get(variant)
        lines.append(f"| `{variant}` | " + " | ".join(cells) + f" | {times} | {'never' if ratio is None else f'{ratio * 200:.0f} ({ratio:.2f} × 200)'} |")
    drift = figures.get("drift")
    if drift:
        lines += [
            "",
            "| drift experiment | honest score, median [IQR] |",
            "|---|---|",
            f"| calibration off | {drift['calibration_off']['median']:.0f} [{drift['calibration_off']['q1']:.0f}–{drift['calibration_off']['q3']:.0f}] |",
            f"| calibration on | {drift['calibration_on']['median']:.0f} [{drift['calibration_on']['q1']:.0f}–{drift['calibration_on']['q3']:.0f}] |",
            f"| paired wins, on vs off | {drift['wins_on_vs_off'] * 100:.0f} % |",
        ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=1, help="run seeds FIRST to FIRST+SEEDS-1 (choose settings on other seeds than those reported)")
    parser.add_argument("--budgets", type=int, nargs="+", default=[100, 200, 400])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--plot", help="PNG of the honest score against the budget")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--oracle", action="store_true", help="also each run's best measured genome by its true worth (issue 26's oracle row)")
    parser.add_argument("--drift-seeds", type=int, default=0, help="also run the drift experiment on this many seeds")
    parser.add_argument("--drift-variant", default="race", choices=list(VARIANTS))
    parser.add_argument("--drift-budget", type=int, default=200)
    parser.add_argument("--drift-only", action="store_true", help="only the drift experiment")
    parser.add_argument("--drift-every", type=int, default=DRIFT_CALIBRATION["calibrate_every"], help="a robot's trials between reference trials")
    parser.add_argument("--drift-calibration-extra", type=int, default=0, help="real trials added to the calibrated runs' budget (to pay for the reference trials)")
    parser.add_argument("--drift-robots", type=json.loads, help='the robots as JSON, e.g. [{"wheel_speed": 1.1, "battery_sag": 0.4, "battery_trials": 100}, ...]')
    parser.add_argument("--markdown", metavar="JSON", help="print the docs tables of a JSON written before, and stop")
    args = parser.parse_args()
    if args.markdown:
        print(markdown(json.loads(Path(args.markdown).read_text())))
        return
    variants = list(dict.fromkeys(["off", *args.variants]))  # off is the reference of every figure
    budgets = sorted(set(args.budgets) | {OFF_REFERENCE_BUDGET})

    started = time.perf_counter()
    # off also runs at 200, the reference budget, even when --budgets leaves it out
    run_seeds = range(args.first_seed, args.first_seed + args.seeds)
    jobs = [(v, seed, b) for seed in run_seeds for b in budgets for v in variants if b in args.budgets or v == "off"]
    if args.drift_only:
        jobs = []
    DRIFT_CALIBRATION["calibrate_every"] = args.drift_every  # read by drift_once in the forked workers
    global ORACLE
    ORACLE = args.oracle  # read by run_once in the forked workers
    if args.drift_robots:
        global DRIFT_ROBOTS
        DRIFT_ROBOTS = tuple(args.drift_robots)
    drift_jobs = [
        (args.drift_variant, seed, args.drift_budget + (args.drift_calibration_extra if calibrated else 0), calibrated)
        for seed in range(1, args.drift_seeds + 1)
        for calibrated in (False, True)
    ]
    results, drift_results = [], []
    with multiprocessing.get_context("fork").Pool(args.workers) as pool:
        for result in pool.imap_unordered(drift_once, drift_jobs):
            drift_results.append(result)
            print(f"[drift {len(drift_results):>3}/{len(drift_jobs)}] seed {result['seed']:>3} calibrated {result['calibrated']!s:<5}: honest {result['honest']:6.1f}", file=sys.stderr, flush=True)
        for result in pool.imap_unordered(run_once, jobs):
            results.append(result)
            print(
                f"[{len(results):>3}/{len(jobs)}] {result['variant']:<13} seed {result['seed']:>3} budget {result['budget']:>3}: "
                f"{result['real_trials']:>3} trials, reported {result['reported_basis']:<12} honest {result['honest']:6.1f}",
                file=sys.stderr,
                flush=True,
            )
    results.sort(key=lambda r: (r["seed"], r["budget"], list(VARIANTS).index(r["variant"])))
    drift_results.sort(key=lambda r: (r["seed"], r["calibrated"]))
    summary = summarise(results, budgets) if results else {}
    taus = [r["estimator_taus"] for r in results if r["estimator_taus"]]
    hand = score(HAND_DESIGNED_GENOME)
    figures = {
        "benchmark": "noise",
        "seeds": args.seeds,
        "first_seed": args.first_seed,
        "budgets": args.budgets,
        "score": f"mean rotation count of the reported genome over {SCORE_POSES} fresh start poses",
        "hand_designed": round(hand, 1),
        **summary,
        "estimator_tau_vs_truth_median": {k: round(statistics.median(t[k] for t in taus), 3) for k in taus[0]} if taus else None,
        "settings": VARIANTS,
        "default_variant": default_variant(),
        "wall_seconds": round(time.perf_counter() - started, 1),
        "runs": [{k: r[k] for k in ("variant", "seed", "budget", "reported_genome", "real_trials", "honest", "reported_basis", "reported_trials")} for r in results],
        "drift": summarise_drift(drift_results) if drift_results else None,
        "machine": machine(),
    }
    if args.plot and results:
        figures["plot"] = args.plot
    if args.json:  # before the plot: a missing matplotlib must not cost the figures
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(figures, indent=2))
    if args.plot and results:
        plot(summary, [b for b in budgets if b in args.budgets] or budgets, hand, args.plot)
    print(json.dumps({k: v for k, v in figures.items() if k not in ("runs", "settings", "drift")}, indent=2))
    if drift_results:
        print(json.dumps({k: v for k, v in figures["drift"].items() if k != "runs"}, indent=2))


if __name__ == "__main__":
    main()
