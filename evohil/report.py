"""Plain-text rendering of runs for the terminal: the seed's Fig. 3 and Table 1."""

from __future__ import annotations

import json

from evolution.fsm import reachable_states
from robot_kinds import get_kind
from robot_kinds.base import FsmLegend

CHART_WIDTH = 40

def fitness_unit(kind_name: str, options: dict | None = None) -> str:
    """'counts', 'm', 'mm', '' (none): what a run's fitness is measured in, as its kind declares."""
    try:
        kind = get_kind(kind_name)
    except KeyError:
        return ""
    return kind.fitness_unit(kind.parse_options(options or {}))


def run_unit(run: dict) -> str:
    return fitness_unit(run["robot_kind"], run.get("kind_options"))


def format_fitness(value: float | None, unit: str = "") -> str:
    """A fitness to about 4 significant digits, with its unit: '579.4 counts', '14.23 m', '-0.001535', '-' for none.

    Whole numbers up to 7 digits stay whole (12345 counts, not 1.234e+04); '-0' is written 0.
    """
    if value is None:
        return "-"
    if value == 0:
        text = "0"
    elif 1e4 <= abs(value) < 1e7:
        text = f"{value:.0f}"
    else:
        text = f"{value:.4g}"
    return f"{text} {unit}" if unit else text


def format_generation_table(generations: list[dict], direction: str = "maximize", unit: str = "") -> str:
    """Max / mean / min per generation with a bar chart, like the seed's Fig. 3; ``unit`` heads the fitness columns.

    Generations are numbered from 1, as RunView.generation_label counts them
    (the API's ``generation`` is an index from 0).

    In the bars, '#' runs to the mean and '=' on to the max.  A minimised
    fitness (CMA-ES on a test function falls by orders of magnitude) gets
    the best value per generation on a log scale instead.
    """
    if direction == "minimize":
        return _minimised_table(generations, unit)
    finished = [g for g in generations if g["max"] is not None]
    top = max((g["max"] for g in finished), default=0.0)
    scale = CHART_WIDTH / top if top > 0 else 0.0
    in_unit = f" ({unit})" if unit else ""
    lines = [f"{'gen':>4} {'max':>10} {'mean':>10} {'min':>10} {'trials':>7}  real fitness{in_unit} ('#' mean, '=' max)"]
    for g in generations:
        if g["max"] is None:
            lines.append(f"{g['generation'] + 1:>4} {'-':>10} {'-':>10} {'-':>10} {g['real_trials']:>7}")
            continue
        mean_len = max(0, round(g["mean"] * scale))
        max_len = max(0, round(g["max"] * scale))
        bar = "#" * mean_len + "=" * max(0, max_len - mean_len)
        values = " ".join(f"{format_fitness(g[k]):>10}" for k in ("max", "mean", "min"))
        lines.append(f"{g['generation'] + 1:>4} {values} {g['real_trials']:>7}  {bar}")
    return "\n".join(lines)


def _minimised_table(generations: list[dict], unit: str = "") -> str:
    import math

    best = [g["min"] for g in generations if g["min"] is not None]
    positive = [v for v in best if v > 0]
    low, high = (math.log10(min(positive)), math.log10(max(positive))) if positive else (0.0, 0.0)
    span = max(high - low, 1e-12)
    in_unit = f" ({unit})" if unit else ""
    lines = [f"{'gen':>4} {'best (min)':>12} {'mean':>12} {'trials':>7}  best{in_unit} on a log scale, 1e{math.floor(low)} .. 1e{math.ceil(high)} ('#')"]
    for g in generations:
        if g["min"] is None:
            lines.append(f"{g['generation'] + 1:>4} {'-':>12} {'-':>12} {g['real_trials']:>7}")
            continue
        value = g["min"]
        bar = "#" * (1 + round((math.log10(value) - low) / span * (CHART_WIDTH - 1))) if value > 0 else ""
        lines.append(f"{g['generation'] + 1:>4} {format_fitness(value):>12} {format_fitness(g['mean']):>12} {g['real_trials']:>7}  {bar}")
    return "\n".join(lines)


BASIS_WORDS = {
    "single-trial": "its luckiest single trial (noise off)",
    "estimate": "the best estimate",
    "race": "the racing finale's survivor",
}


def format_interval(figures: dict) -> str:
    """', 95 %: 641 to 763': the genome's mean's interval (the API's interval_95); '' where it has none.

    A server from before the interval sent only stderr: then ', ± 25' as it was shown.
    """
    if figures.get("interval_95") is not None:
        low, high = figures["interval_95"]
        return f", 95 %: {format_fitness(low)} to {format_fitness(high)}"
    if "interval_95" not in figures and figures.get("stderr") is not None:
        return f", ± {figures['stderr']:.3g}"
    return ""


def format_estimate(best: dict, unit: str = "") -> str:
    """'estimate 690 counts over 6 trials (mean 702, 95 %: 641 to 763, best single trial 800 counts)': what a genome is believed worth, and how sure that is."""
    trials = f"{best['trials']} trial{'s' if best['trials'] != 1 else ''}"
    in_unit = f" {unit}" if unit else ""
    return (
        f"estimate {format_fitness(best['estimate'])}{in_unit} over {trials} "
        f"(mean {format_fitness(best['mean'])}{format_interval(best)}, best single trial {format_fitness(best['fitness'], unit)})"
    )


def reported_best_value(run: dict) -> str:
    """The reported best's worth as `run show` and the page name it: its single trial (noise off), else its estimate and trials."""
    best = run.get("best")
    if not best:
        return "-"
    unit = run_unit(run)
    if (run.get("best_basis") or "single-trial") == "single-trial":
        return format_fitness(best["fitness"], unit)
    return f"{format_fitness(best['estimate'], unit)} ({best['trials']} trial{'s' if best['trials'] != 1 else ''})"


def format_best(run: dict) -> str:
    best = run.get("best")
    if not best:
        return "no individual has a measured fitness yet"
    kind = get_kind(run["robot_kind"])
    unit = run_unit(run)
    genome = best["genome"] if isinstance(best["genome"], str) else json.dumps(best["genome"])
    basis = BASIS_WORDS.get(run.get("best_basis") or "single-trial", run.get("best_basis"))
    lines = [
        f"reported best, by {basis}: individual {best['individual_id']} (generation {best['generation'] + 1}), {run['direction']}d",
        f"  {format_estimate(best, unit)}",
    ]
    single = run.get("best_single_trial")
    if single and single["genome"] != best["genome"]:
        lines.append(f"  (the luckiest single trial, {format_fitness(single['fitness'], unit)}, was another genome: {format_estimate(single, unit)})")
    if _is_fsm(best["genome"]):  # 20 numbers a state: the structure says more than the JSON
        options = run.get("kind_options", {})
        structure = format_fsm_structure(best["genome"], kind.fsm_legend(options), reachable_states(kind.genome_space(options).parse(best["genome"])))
        return "\n".join(lines) + "\n" + structure + "\n" + kind.format_table(best["genome"], options)
    return "\n".join(lines) + f"\ngenome {genome}\n" + kind.format_table(best["genome"], run.get("kind_options", {}))


def _is_fsm(genome) -> bool:
    return isinstance(genome, dict) and isinstance(genome.get("states"), list)


def format_fsm_structure(genome: dict, legend: FsmLegend | None = None, reachable: list[int] | None = None) -> str:
    """'best FSM: 8 states, 9 transitions' and the transition list, state by state in priority order, conditions with their units;
    with ``reachable`` (0-based, as the core's reachable_states gives them) the states no transition chain reaches are marked."""
    states = genome["states"]
    transitions = [(number, t) for number, s in enumerate(states, start=1) for t in s["transitions"]]
    dead = [] if reachable is None else [k for k in range(len(states)) if k not in reachable]
    lines = [
        f"best FSM: {len(states)} state{'s' if len(states) != 1 else ''}, {len(transitions)} transition{'s' if len(transitions) != 1 else ''} (starts in state 1"
        + (f"; {len(dead)} of them unreachable from state 1" if dead else "") + ")"
    ]
    units = {name: unit for name, (_, unit) in legend.conditions.items()} if legend else {}
    for number, s in enumerate(states, start=1):
        rules = [f"if {t['variable']} {t['op']} {t['constant']:.4g}{' ' + units[t['variable']] if units.get(t['variable']) else ''} -> {t['target']}" for t in s["transitions"]]
        mark = " (unreachable)" if number - 1 in dead else ""
        lines.append(f"  state {number}{mark}: " + ("; else ".join(rules) if rules else "no transitions (stays)"))
    if legend:
        lines.append(f"  ({legend.line})")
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


def format_remeasured(run: dict) -> list[str]:
    """What the operator's re-measurements measured, genome by genome, and its estimate before and after; and where the reported best went."""
    unit = run_unit(run)
    lines = []
    for measured in run.get("remeasured") or []:
        values = ", ".join(format_fitness(v) for v in measured["values"]) + (f" {unit}" if unit else "")
        before = _estimate_figures(measured["before"]) if measured["before"] else "none (only re-measured)"
        lines.append(
            f"re-measured individual {measured['individual_id']}: {values}; its estimate {before} before, {_estimate_figures(measured['after'])} after"
        )
        best = run.get("best")
        if best and best["genome"] != measured["genome"]:
            lines.append(f"  the reported best is now another genome: individual {best['individual_id']}, {reported_best_value(run)}")
    return lines


def _estimate_figures(figures: dict) -> str:
    trials = f"{figures['trials']} trial{'s' if figures['trials'] != 1 else ''}"
    spread = format_interval(figures)
    return f"{format_fitness(figures['estimate'])} over {trials}" + (f" (mean {format_fitness(figures['mean'])}{spread})" if spread else "")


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


def progress_label(run: dict) -> str:
    """'generation 5 of 20', or for a steady-state run (which breeds one or two at a time) 'evaluation 37 of 400'."""
    from evolution.registry import UnknownOptimizerError, optimizer_class

    try:
        optimizer = optimizer_class(run["optimizer"])
    except UnknownOptimizerError:
        return run["generation_label"]
    if not optimizer.steady_state:
        return run["generation_label"]
    limit = (run.get("config") or {}).get(optimizer.settings_field, {}).get("max_evaluations")
    return f"evaluation {run['individuals_bred']}" + (f" of {limit}" if limit else "")


def format_table(header: tuple[str, ...], rows: list[tuple[str, ...]], right: set[int] = frozenset()) -> str:
    """Columns as wide as their widest cell, a header row and a rule; columns in ``right`` (numbers) align right."""
    widths = [max(len(str(cell)) for cell in column) for column in zip(header, *rows)]

    def line(cells) -> str:
        return "  ".join(str(c).rjust(w) if i in right else str(c).ljust(w) for i, (c, w) in enumerate(zip(cells, widths))).rstrip()

    return "\n".join([line(header), "  ".join("-" * w for w in widths), *(line(r) for r in rows)])


def run_progress(run: dict) -> tuple[int, int | None, str]:
    """(done, out of, what is counted) for a progress bar: real trials of the budget when the run has one, else what its optimizer plans.

    Without a budget a run plans generations of a population (a steady-state
    one, evaluations), so individuals bred are counted against that; a surrogate
    run measures only some of them for real, which would leave a bar of real trials short.
    """
    if run.get("max_real_trials"):
        return run.get("budget_used", run["real_trials"]), run["max_real_trials"], "real trials"
    from evolution.registry import UnknownOptimizerError, optimizer_class

    try:
        optimizer = optimizer_class(run["optimizer"])
    except UnknownOptimizerError:
        return run["real_trials"], None, "real trials"
    settings = (run.get("config") or {}).get(optimizer.settings_field) or {}
    if optimizer.steady_state:
        return run["individuals_bred"], settings.get("max_evaluations"), "evaluations"
    per_generation = settings.get("population_size") or settings.get("popsize")
    if per_generation is None and "sigma0" in settings:  # CMA-ES's default lambda, pycma's 4 + 3 ln N
        import math

        dimension = get_kind(run["robot_kind"]).genome_space(run.get("kind_options") or {}).describe().get("dimension", 1)
        per_generation = 4 + int(3 * math.log(dimension))
    limit = run.get("generations")
    return run["individuals_bred"], (per_generation * limit if per_generation and limit else None), "individuals"


FINISHED_STATES = ("completed", "cancelled", "failed")


def run_is_over(run: dict) -> bool:
    """Ended, and no re-measurement the operator asked for is still to come (they are leased after the run ends)."""
    waiting = run.get("remeasurements") or {}
    return run["state"] in FINISHED_STATES and not (waiting.get("queued") or waiting.get("leased"))


def format_progress(run: dict, trials_per_second: float | None, width: int = 24) -> str:
    """One line for `run show --watch`: state, bar, done of planned, generation, best so far, time left at the trial rate."""
    done, total, counted = run_progress(run)
    if total:
        filled = round(width * min(1.0, done / total))
        bar = f"[{'#' * filled}{'.' * (width - filled)}] {done}/{total} {counted}"
    else:
        bar = f"{done} {counted}"
    if run["state"] in FINISHED_STATES:
        left = run["end_reason"] or run["state"]
    elif run["state"] == "paused":
        left = "paused"
    elif total and trials_per_second:
        left = f"about {format_robot_time(max(0, total - done) / trials_per_second)} left"
    else:
        left = "time left: not known yet"
    return f"run {run['id']} {run['state']}: {bar}, {progress_label(run)}, best {reported_best_value(run)}; {left}"


def format_run_list(runs: list[dict]) -> str:
    """`evohil run list`: one row a run, with the reported best as `run show` and the page name it."""
    if not runs:
        return "no runs yet (evohil run create CONFIG)"
    rows = [
        (str(r["id"]), r["state"], r["robot_kind"], r["optimizer"], progress_label(r), str(r["real_trials"]), reported_best_value(r),
         _basis_short(r), r["name"])
        for r in runs
    ]
    return format_table(("id", "state", "kind", "optimizer", "progress", "trials", "reported best", "by", "name"), rows, right={0, 5, 6})


def _basis_short(run: dict) -> str:
    if not run.get("best"):
        return ""
    return {"single-trial": "single trial", "estimate": "estimate", "race": "race"}.get(run.get("best_basis") or "single-trial", run.get("best_basis"))


def format_run(run: dict, generations: list[dict], in_flight: list[dict] | None = None) -> str:
    counts = ", ".join(f"{n} {state}" for state, n in run["trials"].items() if n)
    lines = [
        f"run {run['id']} {run['name']!r}: {run['state']}" + (f" ({run['end_reason']})" if run["end_reason"] else ""),
        f"kind {run['robot_kind']}{_options(run)}, optimizer {run['optimizer']} ({run['direction']}), seed {run['seed']}, {run['trial_seconds']:g} s trials",
        f"at {progress_label(run)}; real trials {run['real_trials']} ({format_robot_time(run['robot_seconds'])} of robot time, measured); "
        f"individuals bred {run['individuals_bred']}" + (f" (storing a batch: {run['storing']['stored']} of {run['storing']['of']})" if run.get("storing") else ""),
        f"trials: {counts or 'none'}",
        *([budget] if (budget := format_budget(run)) else []),
        *([asked] if (asked := format_remeasurements(run.get("remeasurements"))) else []),
        *format_remeasured(run),
        format_surrogate(run["surrogate"]),
        *([format_in_flight(in_flight)] if in_flight is not None else []),
        "",
        format_generation_table(generations, run["direction"], run_unit(run)),
        "",
        format_best(run),
    ]
    return "\n".join(lines)


def _options(run: dict) -> str:
    options = run.get("kind_options") or {}
    return f" {json.dumps(options, separators=(',', ':'))}" if options else ""
