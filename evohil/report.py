"""Plain-text rendering of runs for the terminal: the seed's Fig. 3 and Table 1."""

from __future__ import annotations

import json

from robot_kinds import get_kind

CHART_WIDTH = 40


def format_generation_table(generations: list[dict], direction: str = "maximize") -> str:
    """Max / mean / min per generation with a bar chart, like the seed's Fig. 3.

    Generations are numbered from 1, as RunView.generation_label counts them
    (the API's ``generation`` is an index from 0).

    In the bars, '#' runs to the mean and '=' on to the max.  A minimised
    fitness (CMA-ES on a test function falls by orders of magnitude) gets
    the best value per generation on a log scale instead.
    """
    if direction == "minimize":
        return _minimised_table(generations)
    finished = [g for g in generations if g["max"] is not None]
    top = max((g["max"] for g in finished), default=0.0)
    scale = CHART_WIDTH / top if top > 0 else 0.0
    lines = [f"{'gen':>4} {'max':>8} {'mean':>8} {'min':>8} {'trials':>7}  real fitness ('#' mean, '=' max)"]
    for g in generations:
        if g["max"] is None:
            lines.append(f"{g['generation'] + 1:>4} {'-':>8} {'-':>8} {'-':>8} {g['real_trials']:>7}")
            continue
        mean_len = max(0, round(g["mean"] * scale))
        max_len = max(0, round(g["max"] * scale))
        bar = "#" * mean_len + "=" * max(0, max_len - mean_len)
        lines.append(f"{g['generation'] + 1:>4} {g['max']:>8.0f} {g['mean']:>8.1f} {g['min']:>8.0f} {g['real_trials']:>7}  {bar}")
    return "\n".join(lines)


def _minimised_table(generations: list[dict]) -> str:
    import math

    best = [g["min"] for g in generations if g["min"] is not None]
    positive = [v for v in best if v > 0]
    low, high = (math.log10(min(positive)), math.log10(max(positive))) if positive else (0.0, 0.0)
    span = max(high - low, 1e-12)
    lines = [f"{'gen':>4} {'best (min)':>12} {'mean':>12} {'trials':>7}  best on a log scale, 1e{math.floor(low)} .. 1e{math.ceil(high)} ('#')"]
    for g in generations:
        if g["min"] is None:
            lines.append(f"{g['generation'] + 1:>4} {'-':>12} {'-':>12} {g['real_trials']:>7}")
            continue
        value = g["min"]
        bar = "#" * (1 + round((math.log10(value) - low) / span * (CHART_WIDTH - 1))) if value > 0 else ""
        lines.append(f"{g['generation'] + 1:>4} {value:>12.4g} {g['mean']:>12.4g} {g['real_trials']:>7}  {bar}")
    return "\n".join(lines)


BASIS_WORDS = {
    "single-trial": "its luckiest single trial (noise off)",
    "estimate": "the best estimate",
    "race": "the racing finale's survivor",
}


def format_estimate(best: dict) -> str:
    """'690 ± 25 over 6 trials (mean 702)': what a genome is believed to be worth, and how sure that is."""
    spread = f" ± {best['stderr']:.3g}" if best.get("stderr") is not None else ""
    trials = f"{best['trials']} trial{'s' if best['trials'] != 1 else ''}"
    return f"estimate {best['estimate']:.4g}{spread} over {trials} (mean {best['mean']:.4g}, best single trial {best['fitness']:g})"


def format_best(run: dict) -> str:
    best = run.get("best")
    if not best:
        return "no individual has a measured fitness yet"
    kind = get_kind(run["robot_kind"])
    genome = best["genome"] if isinstance(best["genome"], str) else json.dumps(best["genome"])
    basis = BASIS_WORDS.get(run.get("best_basis") or "single-trial", run.get("best_basis"))
    lines = [
        f"reported best, by {basis}: individual {best['individual_id']} (generation {best['generation'] + 1}), {run['direction']}d",
        f"  {format_estimate(best)}",
    ]
    single = run.get("best_single_trial")
    if single and single["genome"] != best["genome"]:
        lines.append(f"  (the luckiest single trial, {single['fitness']:g}, was another genome: {format_estimate(single)})")
    if _is_fsm(best["genome"]):  # 20 numbers a state: the structure says more than the JSON
        return "\n".join(lines) + "\n" + format_fsm_structure(best["genome"]) + "\n" + kind.format_table(best["genome"], run.get("kind_options", {}))
    return "\n".join(lines) + f"\ngenome {genome}\n" + kind.format_table(best["genome"], run.get("kind_options", {}))


def _is_fsm(genome) -> bool:
    return isinstance(genome, dict) and isinstance(genome.get("states"), list)


def format_fsm_structure(genome: dict) -> str:
    """'best FSM: 8 states, 9 transitions' and the transition list, state by state in priority order."""
    states = genome["states"]
    transitions = [(number, t) for number, s in enumerate(states, start=1) for t in s["transitions"]]
    lines = [f"best FSM: {len(states)} state{'s' if len(states) != 1 else ''}, {len(transitions)} transition{'s' if len(transitions) != 1 else ''} (starts in state 1)"]
    for number, s in enumerate(states, start=1):
        rules = [f"if {t['variable']} {t['op']} {t['constant']:.4g} -> {t['target']}" for t in s["transitions"]]
        lines.append(f"  state {number}: " + ("; else ".join(rules) if rules else "no transitions (stays)"))
    return "\n".join(lines)


def format_budget(run: dict) -> str | None:
    if not run.get("max_real_trials"):
        return None
    used, budget = run.get("budget_used", run["real_trials"]), run["max_real_trials"]  # an older server has no budget_used
    filled = round(CHART_WIDTH * min(1.0, used / budget))
    line = f"real-trial budget: {used} of {budget} [{'#' * filled}{'.' * (CHART_WIDTH - filled)}]"
    race = run.get("race")
    if race:
        line += f"; racing finale {race['phase']}, round {race['round'] + 1} of {race['rounds']}, {len(race['survivors'])} left"
    return line


def format_remeasurements(counts: dict | None) -> str | None:
    """'re-measurements asked: 2 queued, 3 done' (by trial state), or None when the operator asked for none."""
    shown = [f"{n} {state}" for state, n in (counts or {}).items() if n]
    return "re-measurements asked: " + ", ".join(shown) if shown else None


def format_surrogate(status: dict) -> str:
    if not status["enabled"]:
        return "surrogate: off (every individual gets a real trial)"
    tau = f"{status['rank_tau']:.2f}" if status["rank_tau"] is not None else "n/a"
    return (
        f"surrogate: on{' (adaptive k)' if status['adaptive'] else ''}; {status['predicted_individuals']} predicted, "
        f"{status['reused_individuals']} reused; recent accuracy Kendall tau {tau} over {status['rank_pairs']} later-measured predictions"
    )


def format_in_flight(in_flight: list[dict]) -> str:
    """One line per trial on a robot now: robot, trial, attempt and progress."""
    if not in_flight:
        return "on robots now: none"
    lines = ["on robots now:"]
    for t in in_flight:
        done = "no heartbeat yet" if t["elapsed_s"] is None else f"{t['elapsed_s']:.0f}/{t['trial_seconds']:g} s"
        extra = {k: v for k, v in (t["progress"] or {}).items() if k != "elapsed_s"}
        lines.append(
            f"  {t['robot']}: trial {t['trial_id']} (individual {t['individual_id']}, generation {t['generation'] + 1}), "
            f"attempt {t['attempt']}, {done}" + (f" {extra}" if extra else "")
        )
    return "\n".join(lines)


def format_robot_time(seconds: float) -> str:
    """'52 s', '14.2 min', '3.1 h': robot time at the scale a lab plans in."""
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def format_run(run: dict, generations: list[dict], in_flight: list[dict] | None = None) -> str:
    counts = ", ".join(f"{n} {state}" for state, n in run["trials"].items() if n)
    lines = [
        f"run {run['id']} {run['name']!r}: {run['state']}" + (f" ({run['end_reason']})" if run["end_reason"] else ""),
        f"kind {run['robot_kind']}{_options(run)}, optimizer {run['optimizer']} ({run['direction']}), seed {run['seed']}, {run['trial_seconds']:g} s trials",
        f"at {run['generation_label']}; real trials {run['real_trials']} ({format_robot_time(run['robot_seconds'])} of robot time, measured); "
        f"individuals bred {run['individuals_bred']}",
        f"trials: {counts or 'none'}",
        *([budget] if (budget := format_budget(run)) else []),
        *([asked] if (asked := format_remeasurements(run.get("remeasurements"))) else []),
        format_surrogate(run["surrogate"]),
        *([format_in_flight(in_flight)] if in_flight is not None else []),
        "",
        format_generation_table(generations, run["direction"]),
        "",
        format_best(run),
    ]
    return "\n".join(lines)


def _options(run: dict) -> str:
    options = run.get("kind_options") or {}
    return f" {json.dumps(options, separators=(',', ':'))}" if options else ""
