"""The biped FSM seed's two test cases on our MuJoCo biped, and the simulated trial's speed.

    python bench/biped.py --json OUT.json [--plot docs/biped.png] [--sections walk,balance] [--merge EARLIER.json]
        [--walk-population 400 --walk-evaluations 30000 --walk-seeds 3 --walk-polish-evaluations 1500 --walk-train-jitter 0]
        [--balance-population 40 --balance-evaluations 2000 --balance-seeds 8 --balance-variants seed,structural-0.10,...]
        [--structure-push-scales 1,1.5 --structure-seeds 8]

* ``trial_seconds_median``: wall time of one simulated 6 s walking trial
  (median of 20; goal <= 0.3 s).
* ``walk`` (seed section 4.1, test case 1): steady-state evolution from
  linear FSMs on the kind's 8 rough reference states, fitness the distance
  walked on 500 J within 6 s, at the seed's population of 400.  Reported:
  the first walker (the first evaluated individual whose trial did not end
  in a fall and went at least ``WALKER_MIN_DISTANCE_M``), the best at the
  end, the gain, how evolution changed the structure, and the best FSM
  re-measured from 10 fresh start poses with its energy a metre.
  ``walk.runs`` lists every seed ``{seed, fresh_poses_mean_m,
  joules_per_m, ...}``, ``walk.goal`` the verdict on the median.
  ``polish``: CMA-ES on the best FSM's values with its structure fixed.
  ``--walk-train-jitter``: every trial from a start pose of its own; the
  reported FSM is then picked on selection poses apart from the reporting ones.
* ``balance`` (seed section 4.2, test case 2): steady-state evolution from
  the single state that lifts the front leg, in the set-ups of
  ``BALANCE_VARIANTS`` (the seed's, and the levers that might make added
  states pay).  Reported per run: states at the start and the end
  (reachable, entered), fitness before and after, and the ablation of the
  added states (``ablation_fitness_loss_percent``); per set-up
  ``runs_whose_best_fsm_uses_more_states`` and the goal's verdict.
  ``added_state_use`` says whether the added states react to a push or
  only took over from state 1 before the first one, which the ablation
  cannot tell apart.
* ``structures`` (``--sections structures``): the same GA with the structure
  held, one state against a reactive pair (``reactive_two_state``), at
  ``--structure-push-scales``: whether a recovery state pays on our model
  at all, before asking whether evolution adds one.

Evaluations run in this process, one after another, through the same
optimizer object the server uses (evolution/steady_state.py; one robot on
the server's steady-state path gets exactly these candidates, see
tests/test_fsm_runs.py) and the same simulated trial as the sim-biped
backend.  Asking one offspring per tell is how a single robot drives the
run service.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from bench._common import machine, write_json  # noqa: E402
from robot_kinds import biped  # noqa: E402
from evolution.direction import Direction  # noqa: E402
from evolution.fsm import Fsm, State, Transition, reachable_states, without_state  # noqa: E402
from evolution.optimizer import Evaluation  # noqa: E402
from evolution.steady_state import SteadyStateConfig, SteadyStateFsm  # noqa: E402
from sim_fallback.biped.trial import WALK_START_ANGLES, simulate_trial  # noqa: E402

GOAL_TRIAL_SECONDS = 0.3
WALKER_MIN_DISTANCE_M = 1.0
SEED_FIRST_WALKER_M, SEED_FINAL_M = 1.77, 4.15  # seed Table 1
FRESH_POSE_JITTER_RAD = 0.03
TRAINING_SEED_BASE = 1_000_000  # a jittered training trial's pose seed is this plus its candidate's number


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


def fresh_poses(kind: str, genome: dict, trial_seconds: float, poses: int = 10, push_scale: float = 1.0, energy_weight: float = 0.0) -> dict:
    """The reported FSM re-measured from start poses it never saw (each link moved by up to FRESH_POSE_JITTER_RAD); the same poses every call."""
    results = [
        simulate_trial(kind, genome, trial_seconds, seed=1000 + k, start_jitter_rad=FRESH_POSE_JITTER_RAD, push_scale=push_scale, energy_weight=energy_weight)
        for k in range(poses)
    ]
    values = [r.fitness for r in results]
    distance = sum(r.raw["distance_m"] for r in results)
    return {
        "poses": poses,
        "jitter_rad": FRESH_POSE_JITTER_RAD,
        "mean": round(statistics.mean(values), 4),
        "min": round(min(values), 4),
        "max": round(max(values), 4),
        "falls": sum(1 for r in results if r.raw["fallen"]),
        "energy_j_mean": round(statistics.mean(r.raw["energy_j"] for r in results), 2),
        # The seed's Table 1 basis (500 J over 4.15 m = 120 J/m): the energy the trials spent over the distance they walked.
        "joules_per_m": round(sum(r.raw["energy_j"] for r in results) / distance, 1) if distance > 0 else None,
        # Balance: the seed's fitness (1 / integrated deviation) of the same trials, to compare set-ups that price energy with those that do not.
        **({"inverse_deviation_mean": round(statistics.mean(biped.balance_fitness(r.raw["integrated_deviation_rad_s"], 0.0) for r in results), 4)}
           if kind == biped.BALANCE_KIND else {}),
    }


def polish_parameters(kind: str, genome: dict, trial_seconds: float, evaluations: int, seed: int) -> dict:
    """CMA-ES (pycma) on the FSM's values with its structure fixed: how much further a parameter search gets from evolution's best.

    It bounds from below what the best FSM of this structure reaches on our
    model, the "ideal FSM" the issue asks about; it is not the ideal itself.
    Every value is scaled to [0, 1] by its range so that one step size fits all.
    """
    import cma

    space = biped.WALK.genome_space({}) if kind == biped.WALK_KIND else biped.BALANCE.genome_space({})
    fsm = space.parse(genome)
    ranges = []
    for state in fsm.states:
        ranges += [(v.low, v.span) for v in space.variables]
        ranges += [(space.conditions[t.variable].low, space.conditions[t.variable].high - space.conditions[t.variable].low) for t in state.transitions]
    low, span = np.array([r[0] for r in ranges]), np.array([r[1] for r in ranges])

    def values(f: Fsm) -> np.ndarray:
        return np.array([x for s in f.states for x in (*s.variables, *(t.constant for t in s.transitions))])

    def genome_of(x: np.ndarray) -> dict:
        flat, states, k = low + np.clip(x, 0.0, 1.0) * span, [], 0
        for state in fsm.states:
            n = len(state.variables)
            variables = tuple(float(v) for v in flat[k : k + n])
            k += n
            transitions = tuple(replace(t, constant=float(c)) for t, c in zip(state.transitions, flat[k : k + len(state.transitions)]))
            k += len(state.transitions)
            states.append(State(variables, transitions))
        return space.to_json(Fsm(tuple(states)))

    start = simulate_trial(kind, genome, trial_seconds).fitness
    search = cma.CMAEvolutionStrategy((values(fsm) - low) / span, 0.02, {"bounds": [0.0, 1.0], "seed": seed, "maxfevals": evaluations, "verbose": -9})
    best_x, best = (values(fsm) - low) / span, start
    while not search.stop():
        xs = search.ask()
        scores = [simulate_trial(kind, genome_of(x), trial_seconds).fitness for x in xs]
        search.tell(xs, [-f for f in scores])  # pycma minimises
        for x, f in zip(xs, scores):
            if f > best:
                best_x, best = np.array(x), f
    polished = genome_of(best_x)
    return {
        "evaluations": int(search.countevals),
        "values": len(ranges),
        "sigma0_of_range": 0.02,
        "start_distance_m": round(start, 4),
        "polished_distance_m": round(best, 4),
        "polished_fresh_poses": fresh_poses(kind, polished, trial_seconds),
        "polished_fsm": polished,
    }


def evolve(
    kind: str, population: int, evaluations: int, seed: int, trial_seconds: float, structural_rate: float = 0.02, push_scale: float = 1.0, train_jitter_rad: float = 0.0,
    energy_weight: float = 0.0,
) -> dict:
    """One steady-state run, evaluated in order; every evaluation's fitness, raw summary, operator and state count.

    ``train_jitter_rad`` > 0: each trial starts from a pose of its own (jittered by its candidate's number), as a real robot's does.
    """
    space = biped.WALK.genome_space({}) if kind == biped.WALK_KIND else biped.BALANCE.genome_space({})
    settings = SteadyStateConfig(population_size=population, max_evaluations=evaluations, structural_mutation_probability=structural_rate)
    optimizer = SteadyStateFsm(settings, space, Direction.MAXIMIZE, seed)
    log = []
    started = time.perf_counter()
    pending = optimizer.ask(1)
    while pending:
        candidate = pending.pop(0)
        # Training poses from seeds 1,000,000 and up: apart from the reporting (1000+) and selection (2000+) poses.
        result = simulate_trial(
            kind, candidate.genome, trial_seconds, seed=TRAINING_SEED_BASE + candidate.number, push_scale=push_scale, start_jitter_rad=train_jitter_rad,
            energy_weight=energy_weight,
        )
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


SELECTION_CANDIDATES, SELECTION_POSES = 10, 10


def pick_on_selection_poses(log: list[dict]) -> tuple[dict, list[dict]]:
    """With noisy training trials the luckiest one is no pick: the best SELECTION_CANDIDATES by their trial, re-measured on poses
    of their own (seeds 2000 and up, apart from the reporting poses, 1000 and up), and the best mean taken."""
    top, seen = [], set()
    for entry in sorted(log, key=lambda e: -e["fitness"]):
        key = json.dumps(entry["genome"], sort_keys=True)
        if key not in seen:
            seen.add(key)
            top.append(entry)
        if len(top) == SELECTION_CANDIDATES:
            break
    scored = []
    for entry in top:
        trials = [simulate_trial(biped.WALK_KIND, entry["genome"], biped.WALK_TIME_LIMIT_S, seed=2000 + k, start_jitter_rad=FRESH_POSE_JITTER_RAD) for k in range(SELECTION_POSES)]
        scored.append((statistics.mean(t.fitness for t in trials), entry))
    best_mean, best = max(scored, key=lambda pair: pair[0])
    return best, [{"evaluation": e["number"], "trial_m": round(e["fitness"], 4), "selection_poses_mean_m": round(m, 4)} for m, e in scored]


def walk_figures(population: int, evaluations: int, seed: int, polish_evaluations: int, train_jitter_rad: float = 0.0) -> dict:
    run = evolve(biped.WALK_KIND, population, evaluations, seed, biped.WALK_TIME_LIMIT_S, train_jitter_rad=train_jitter_rad)
    log = run["log"]
    walkers = [e for e in log if not e["fallen"] and e["fitness"] >= WALKER_MIN_DISTANCE_M]
    first = walkers[0] if walkers else None
    final, selection = (pick_on_selection_poses(log) if train_jitter_rad > 0 else (max(log, key=lambda e: e["fitness"]), None))
    initial_best = max(log[:population], key=lambda e: e["fitness"])
    figures = {
        "population": population,
        "evaluations": len(log),
        "seed": seed,
        "train_jitter_rad": train_jitter_rad,
        "selection": selection,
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
    if polish_evaluations:
        figures["polish"] = polish_parameters(biped.WALK_KIND, final["genome"], biped.WALK_TIME_LIMIT_S, polish_evaluations, seed)
    return figures


def ablate_added_states(genome: dict, push_scale: float, energy_weight: float = 0.0) -> dict:
    """Each state but the start one removed in turn (and all at once), re-run from the same fresh poses: the fitness each costs.

    The balancing FSMs start from one state, so every state but state 1 was
    added by evolution.  Removing a state drops the transitions into it
    (``without_state``): the FSM stays where it would have jumped from.
    """
    space = biped.BALANCE.genome_space({})
    fsm = space.parse(genome)
    full = fresh_poses(biped.BALANCE_KIND, genome, biped.BALANCE_SECONDS, push_scale=push_scale, energy_weight=energy_weight)["mean"]
    reachable = set(reachable_states(fsm))

    def loss(ablated: Fsm) -> tuple[float, float]:
        mean = fresh_poses(biped.BALANCE_KIND, space.to_json(ablated), biped.BALANCE_SECONDS, push_scale=push_scale, energy_weight=energy_weight)["mean"]
        return mean, round(100.0 * (full - mean) / full, 1)

    states = []
    for k in range(1, len(fsm.states)):
        mean, percent = loss(without_state(fsm, k))
        states.append({"state": k + 1, "reachable": k in reachable, "fresh_poses_mean": mean, "fitness_loss_percent": percent})
    everything = fsm
    for k in range(len(fsm.states) - 1, 0, -1):
        everything = without_state(everything, k)
    mean, percent = loss(everything) if len(fsm.states) > 1 else (full, 0.0)
    return {"fresh_poses_mean": full, "added_states": len(fsm.states) - 1, "states": states, "all_added_removed": {"fresh_poses_mean": mean, "fitness_loss_percent": percent}}


ADDED_STATE_PATTERNS = ("reacts to pushes", "before the pushes only", "chatters", "unused")
CHATTER_DWELL_S = 0.02  # added states held this briefly on average are time-sharing gains with state 1, not reacting


def added_state_use(replay: dict, duration_s: float) -> dict:
    """How a balancing trial uses the states evolution added (every state but 1), from its replay's exact state changes.

    Removing an added state can cost a lot without the state being structure the pushes call for.  An FSM whose
    state 1 hands over to state 2 during the lift, before any push, is one posture controller with its gains in
    state 2 (a relabelling); one that switches states every few 5 ms steps applies a blend of their gains.
    ``pattern`` tells them apart: "chatters" (a visit to the added states lasts under CHATTER_DWELL_S on average),
    else "reacts to pushes" (entered from state 1 at or after the first push), "before the pushes only" (entered
    only before it; ``scored_time_in_added_states`` near 1 means it took over), or "unused".  The replay must
    hold ``state_changes`` (simulate_trial's record_state_changes); ``duration_s`` is the trial's, a fall's included.
    A reaction is any entry after the first push, and chattering is judged on the mean visit: both are coarse.
    """
    changes = replay["state_changes"]
    first_push = biped.BALANCE_PERTURBATION_TIMES_S[0]
    end = duration_s
    spans = [(t, next_t, s) for (t, s), (next_t, _) in zip(changes, [*changes[1:], [end, 0]])]  # (from, to, state)
    entries = [t for (t, s), (_, before) in zip(changes[1:], changes) if before == 1 and s != 1]
    in_added = [(t0, t1) for t0, t1, s in spans if s != 1]
    scoring_from = biped.BALANCE_SCORING_FROM_S
    scored_added = sum(max(0.0, t1 - max(t0, scoring_from)) for t0, t1 in in_added)
    visits = len(entries)
    mean_visit_s = sum(t1 - t0 for t0, t1 in in_added) / visits if visits else None
    if not visits:
        pattern = "unused"
    elif mean_visit_s < CHATTER_DWELL_S - 1e-9:  # a visit of exactly 4 steps is no chatter, whatever the float sum
        pattern = "chatters"
    elif any(t >= first_push for t in entries):
        pattern = "reacts to pushes"
    else:
        pattern = "before the pushes only"
    return {
        "first_entered_s": entries[0] if entries else None,
        "entries_from_state_1": visits,
        "entries_after_the_first_push": sum(1 for t in entries if t >= first_push),
        "mean_visit_s": round(mean_visit_s, 4) if mean_visit_s is not None else None,
        "scored_time_in_added_states": round(scored_added / max(1e-9, end - scoring_from), 3),  # of the scored time the robot stood
        "pattern": pattern,
    }


def balance_figures(
    population: int, evaluations: int, seed: int, structural_rate: float = 0.02, push_scale: float = 1.0, train_jitter_rad: float = 0.0, energy_weight: float = 0.0
) -> dict:
    run = evolve(biped.BALANCE_KIND, population, evaluations, seed, biped.BALANCE_SECONDS, structural_rate, push_scale, train_jitter_rad, energy_weight)
    log = run["log"]
    initial_best = max(log[:population], key=lambda e: e["fitness"])
    final = max(log, key=lambda e: e["fitness"])
    again = simulate_trial(
        biped.BALANCE_KIND, final["genome"], biped.BALANCE_SECONDS, record=True, record_state_changes=True, push_scale=push_scale, energy_weight=energy_weight
    )
    ablation = ablate_added_states(final["genome"], push_scale, energy_weight)
    scored = {"push_scale": push_scale, "energy_weight": energy_weight}
    return {
        "population": population,
        "evaluations": len(log),
        "seed": seed,
        "structural_mutation_probability": structural_rate,
        "push_scale": push_scale,
        "train_jitter_rad": train_jitter_rad,
        "energy_weight": energy_weight,
        "wall_seconds": run["wall_seconds"],
        "states_initial": initial_best["states"],
        "states_final": final["states"],
        # An added state only copes with the pushes if the FSM ever enters it.
        "states_used_final": len(again.raw["states_visited"]),
        "states_reachable_final": len(reachable_states(biped.BALANCE.genome_space({}).parse(final["genome"]))),
        "final_transitions_taken": again.raw["transitions_taken"],
        "added_state_use": added_state_use(again.replay, again.raw["duration_s"]),
        "fitness_initial": round(initial_best["fitness"], 4),
        "fitness_final": round(final["fitness"], 4),
        "initial_fallen": initial_best["fallen"],
        "final_fallen": final["fallen"],
        "final_operator": final["operator"],
        "final_fresh_poses": fresh_poses(biped.BALANCE_KIND, final["genome"], biped.BALANCE_SECONDS, **scored),
        "initial_fresh_poses": fresh_poses(biped.BALANCE_KIND, initial_best["genome"], biped.BALANCE_SECONDS, **scored),
        "ablation": ablation,
        "ablation_fitness_loss_percent": ablation["all_added_removed"]["fitness_loss_percent"],
        "best_so_far": best_so_far(log),
        "structure": structure_summary(log, population),
        "final_fsm": final["genome"],
    }


# ---- the same GA with the structure given: does a push-recovery state pay on our model at all? ----------------
# The balance runs above ask whether evolution adds a state that matters.  This asks the prior question: with the
# structure given and the state count held, does a second state that the pushes switch on and off beat one state,
# with the same search (the seed's parametric mutations, no crossover, no structural mutation) and budget?  If it
# does not, a higher rate of structural mutation is unlikely to make added states pay: the model and its pushes
# stand in the way.  (Parametric mutation can still redraw a trigger's variable, operator or target.)
REACTIVE_TRIGGER_RAD = (0.05, 0.5)  # z6 > a enters the recovery state; z6 < b (b < a) returns to state 1
STRUCTURES = ("one-state", "reactive-two-state")


def reactive_two_state(fsm: Fsm, rng: np.random.Generator) -> Fsm:
    """A one-state FSM made a stance state and a recovery state with the same values: state 1 -> 2 when the total
    deviation z6 exceeds a, 2 -> 1 when it falls below b.  It behaves as the one state until evolution moves them apart."""
    z6 = [c.name for c in biped.CONDITIONS].index("z6")
    enter = float(rng.uniform(*REACTIVE_TRIGGER_RAD))
    leave = float(rng.uniform(0.0, enter))
    stance = fsm.states[0].variables
    return Fsm((State(stance, (Transition(z6, ">", enter, 1),)), State(stance, (Transition(z6, "<", leave, 0),))))


class ReactiveStartSteadyState(SteadyStateFsm):
    """The seed's steady-state GA whose initial FSMs are made reactive two-state ones (``reactive_two_state``); the benchmark's only."""

    def _initial_candidates(self) -> list:
        rng = np.random.default_rng(np.random.SeedSequence([self.seed & 0xFFFFFFFF, 0x2E]))
        out = []
        for candidate in super()._initial_candidates():
            genome = self.space.to_json(reactive_two_state(self.space.parse(candidate.genome), rng))
            self._out[candidate.number] = (None, genome)  # what tell() files the result under
            out.append(replace(candidate, genome=genome))
        return out


def structure_figures(structure: str, population: int, evaluations: int, seed: int, push_scale: float) -> dict:
    """One GA run with the state count held (``STRUCTURES``); its best re-measured on the fresh poses, used and ablated."""
    space = biped.BALANCE.genome_space({})
    settings = SteadyStateConfig(population_size=population, max_evaluations=evaluations, structural_mutation_probability=0.0, crossover_probability=0.0)
    optimizer = (ReactiveStartSteadyState if structure == "reactive-two-state" else SteadyStateFsm)(settings, space, Direction.MAXIMIZE, seed)
    best, told, pending = None, 0, optimizer.ask(1)
    while pending:
        candidate = pending.pop(0)
        fitness = simulate_trial(biped.BALANCE_KIND, candidate.genome, biped.BALANCE_SECONDS, seed=TRAINING_SEED_BASE + candidate.number, push_scale=push_scale).fitness
        optimizer.tell([Evaluation(candidate.number, fitness)])
        told += 1
        if best is None or fitness > best[0]:
            best = (fitness, candidate.genome)
        if not pending:
            pending = optimizer.ask(1)
    fitness, genome = best
    again = simulate_trial(biped.BALANCE_KIND, genome, biped.BALANCE_SECONDS, record=True, record_state_changes=True, push_scale=push_scale)
    line = {
        "structure": structure,
        "seed": seed,
        "push_scale": push_scale,
        "evaluations": told,
        "fitness_final": round(fitness, 4),
        "final_fallen": again.raw["fallen"],
        "final_fresh_poses": fresh_poses(biped.BALANCE_KIND, genome, biped.BALANCE_SECONDS, push_scale=push_scale),
        "final_fsm": genome,
    }
    if structure == "reactive-two-state":
        line["added_state_use"] = added_state_use(again.replay, again.raw["duration_s"])
        line["ablation_fitness_loss_percent"] = ablate_added_states(genome, push_scale)["all_added_removed"]["fitness_loss_percent"]
    return line


def _structure(job: tuple[str, int, int, int, float]) -> dict:
    return structure_figures(*job)


def structures_section(lines: list[dict]) -> dict:
    """Per push scale: each structure's runs and median on the fresh poses, and the reactive structure's gain over one state."""
    out: dict = {}
    for push in sorted({line["push_scale"] for line in lines}):
        by = {name: [line for line in lines if line["push_scale"] == push and line["structure"] == name] for name in STRUCTURES}
        medians = {name: statistics.median(r["final_fresh_poses"]["mean"] for r in runs) for name, runs in by.items()}
        reactive = by["reactive-two-state"]
        out[f"{push:g}"] = {
            "push_scale": push,
            **{name: {"runs": [{k: v for k, v in r.items() if k != "final_fsm"} for r in runs], "fresh_poses_mean_median": round(medians[name], 4),
                      "falls": sum(r["final_fresh_poses"]["falls"] for r in runs)} for name, runs in by.items()},
            "reactive_gain_percent": round(100.0 * (medians["reactive-two-state"] / medians["one-state"] - 1.0), 1),
            "reactive_runs_using_the_recovery_state_after_a_push": sum(1 for r in reactive if r["added_state_use"]["pattern"] == "reacts to pushes"),
            "reactive_run_patterns": {name: sum(1 for r in reactive if r["added_state_use"]["pattern"] == name) for name in ADDED_STATE_PATTERNS},
            "reactive_runs_whose_recovery_state_costs_at_least_20_percent": sum(
                1 for r in reactive if r["added_state_use"]["pattern"] != "unused" and r["ablation_fitness_loss_percent"] >= GOAL_BALANCE_LOSS_PERCENT
            ),
            "first_reactive_fsm": reactive[0]["final_fsm"],
        }
    return out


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


GOAL_WALK_M, GOAL_WALK_J_PER_M = SEED_FINAL_M, 120.0  # seed Table 1: 4.15 m on 500 J


def _walk(job: tuple[int, int, int, int, float]) -> dict:
    return walk_figures(*job)


def walk_section(walks: list[dict]) -> dict:
    """The first seed's evolution in full (what one run gives, not the best of several), every seed's line, and the goal's verdict."""
    runs = [
        {
            **_run_line(w, ("first_walker_distance_m", "final_distance_m", "gain_percent", "final_states", "final_states_used", "final_fallen")),
            "fresh_poses_mean_m": w["final_fresh_poses"]["mean"],
            "joules_per_m": w["final_fresh_poses"]["joules_per_m"],
            "polished_fresh_poses_mean_m": w["polish"]["polished_fresh_poses"]["mean"] if "polish" in w else None,
        }
        for w in walks
    ]
    median_m = statistics.median(r["fresh_poses_mean_m"] for r in runs)
    median_j = statistics.median(r["joules_per_m"] if r["joules_per_m"] is not None else math.inf for r in runs)
    return {
        **walks[0],
        "runs": runs,
        "fresh_poses_mean_m_median": round(median_m, 4),
        "joules_per_m_median": round(median_j, 1),
        "goal": {"fresh_poses_mean_m": GOAL_WALK_M, "joules_per_m_at_most": GOAL_WALK_J_PER_M, "met": median_m >= GOAL_WALK_M and median_j <= GOAL_WALK_J_PER_M},
    }


def _balance(job: tuple[int, int, int, float, float, float]) -> dict:
    return balance_figures(*job)


GOAL_BALANCE_LOSS_PERCENT = 20.0
# Why evolution might rarely add a state that matters, each tried on its own: the seed's settings, structural
# mutations five times as often, and pushes half as hard again (the energy budget then binds; see docs/benchmarks.md).
# Then with every training trial from a jittered pose of its own (as walking's best set-up): one tuned posture
# then no longer fits every trial; and structural mutations ten times the seed's.  Then a fitness that prices the
# actuators' energy (kind_options.energy_weight, rad s a joule): a soft quiet stance and a stiff recovery, which one
# state cannot both be.  Name -> (structural mutation probability, push scale, training jitter in rad, energy weight).
BALANCE_VARIANTS: dict[str, tuple[float, float, float, float]] = {
    "seed": (0.02, 1.0, 0.0, 0.0),
    "structural-0.10": (0.10, 1.0, 0.0, 0.0),
    "pushes-1.5x": (0.02, 1.5, 0.0, 0.0),
    "structural-0.10+pushes-1.5x": (0.10, 1.5, 0.0, 0.0),
    "jittered": (0.02, 1.0, 0.03, 0.0),
    "structural-0.10+jittered": (0.10, 1.0, 0.03, 0.0),
    "structural-0.20": (0.20, 1.0, 0.0, 0.0),
    "energy-5e-4": (0.02, 1.0, 0.0, 5e-4),
    "energy-5e-4+structural-0.10": (0.10, 1.0, 0.0, 5e-4),
    "energy-2e-3+structural-0.10": (0.10, 1.0, 0.0, 2e-3),
}


def balance_summary(balances: list[dict]) -> dict:
    runs = [
        {
            **_run_line(b, ("states_initial", "states_final", "states_reachable_final", "states_used_final", "fitness_initial", "fitness_final", "final_fallen")),
            "ablation_fitness_loss_percent": b["ablation_fitness_loss_percent"],
            "added_state_pattern": b["added_state_use"]["pattern"],
            "added_state_use": b["added_state_use"],
        }
        for b in balances
    ]
    uses_more = [r for r in runs if r["states_used_final"] > r["states_initial"]]
    needed = [r for r in uses_more if r["ablation_fitness_loss_percent"] >= GOAL_BALANCE_LOSS_PERCENT]
    reacting = [r for r in needed if r["added_state_pattern"] == "reacts to pushes"]
    return {
        "structural_mutation_probability": balances[0]["structural_mutation_probability"],
        "push_scale": balances[0]["push_scale"],
        "train_jitter_rad": balances[0].get("train_jitter_rad", 0.0),
        "energy_weight": balances[0].get("energy_weight", 0.0),
        "runs": runs,
        "runs_whose_best_fsm_has_more_states": sum(1 for b in balances if b["states_final"] > b["states_initial"]),
        "runs_whose_best_fsm_uses_more_states": len(uses_more),
        "runs_whose_added_states_cost_at_least_20_percent": len(needed),
        # The goal's count flatters where an added state only takes over from state 1 before any push, or chatters (added_state_use).
        "runs_whose_needed_added_states_react_to_pushes": len(reacting),
        "needed_added_state_patterns": {name: sum(1 for r in needed if r["added_state_pattern"] == name) for name in ADDED_STATE_PATTERNS[:-1]},
        "goal": {"runs_at_least": math.ceil(len(runs) / 2), "ablation_loss_percent_at_least": GOAL_BALANCE_LOSS_PERCENT, "met": 2 * len(needed) >= len(runs)},
    }


def balance_section(by_variant: dict[str, list[dict]]) -> dict:
    """The seed's settings in full (first seed) with every seed's line at the top, as before; every variant's summary beside."""
    seed = by_variant["seed"]
    return {**seed[0], **balance_summary(seed), "variants": {name: balance_summary(runs) for name, runs in by_variant.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--plot", help="draw best fitness and the best FSM's state count over evaluations here (PNG)")
    parser.add_argument("--sections", default="walk,balance", help="which sections to run, comma-separated: walk, balance (the seed's test cases), structures")
    parser.add_argument("--merge", help="a previous --json output: its sections not run now are kept (each section takes tens of minutes)")
    parser.add_argument("--walk-population", type=int, default=400, help="the seed's 400")
    parser.add_argument("--walk-evaluations", type=int, default=30000)
    parser.add_argument("--walk-seeds", type=int, default=3, help="independent walking evolutions (seeds 1..N); the first is reported in full, all are listed")
    parser.add_argument("--walk-polish-evaluations", type=int, default=1500, help="CMA-ES trials on the best FSM's values afterwards (0: none)")
    parser.add_argument("--walk-train-jitter", type=float, default=0.0, help="rad: each walking trial from a jittered start pose of its own (0: the seed's one start pose)")
    parser.add_argument("--balance-population", type=int, default=40)
    parser.add_argument("--balance-evaluations", type=int, default=2000)
    parser.add_argument("--balance-seeds", type=int, default=8)
    parser.add_argument("--balance-variants", default=",".join(BALANCE_VARIANTS), help=f"balancing set-ups to evolve, comma-separated: {', '.join(BALANCE_VARIANTS)} (seed must be one)")
    parser.add_argument("--structure-push-scales", default="1,1.5", help="section structures: the push scales at which one state and a reactive two-state FSM are compared")
    parser.add_argument("--structure-seeds", type=int, default=8, help="section structures: GA runs per structure and push scale (population and evaluations as balance's)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="evolutions run side by side in processes")
    args = parser.parse_args()
    sections = {name.strip() for name in args.sections.split(",") if name.strip()}
    if not sections <= {"walk", "balance", "structures"}:
        parser.error(f"--sections takes walk, balance and structures, got {args.sections!r}")
    structure_pushes = [float(p) for p in args.structure_push_scales.split(",") if p.strip()] if "structures" in sections else []
    variants = [v.strip() for v in args.balance_variants.split(",") if v.strip()] if "balance" in sections else []
    chosen = set(variants)
    adding = "balance" in sections and "seed" not in chosen  # more variants beside a merged run's
    if not chosen <= BALANCE_VARIANTS.keys() or (adding and not args.merge):
        parser.error(f"--balance-variants takes {', '.join(BALANCE_VARIANTS)}, and without seed only with --merge, got {args.balance_variants!r}")
    figures = json.loads(Path(args.merge).read_text()) if args.merge else {}
    if adding and "balance" not in figures:
        parser.error(f"{args.merge} has no balance section to add variants to: run --balance-variants with seed first")
    figures.update({"machine": machine(), "trial_goal_seconds": GOAL_TRIAL_SECONDS})
    if "walk" in sections or "trial_seconds_median" not in figures:  # a merged run of more variants keeps the quiet machine's timing
        figures.update(time_trials())
    figures.setdefault("commands", {})
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        # Every evolution is submitted at once, so that no core idles while the longest one finishes.
        walk_jobs = [
            pool.submit(_walk, (args.walk_population, args.walk_evaluations, seed, args.walk_polish_evaluations, args.walk_train_jitter))
            for seed in range(1, args.walk_seeds + 1)
        ] if "walk" in sections else []
        balance_jobs = {
            name: [pool.submit(_balance, (args.balance_population, args.balance_evaluations, seed, *BALANCE_VARIANTS[name])) for seed in range(1, args.balance_seeds + 1)]
            for name in variants
        }
        structure_jobs = [
            pool.submit(_structure, (name, args.balance_population, args.balance_evaluations, seed, push))
            for push in structure_pushes for name in STRUCTURES for seed in range(1, args.structure_seeds + 1)
        ]
        if walk_jobs:
            figures["walk"] = walk_section([job.result() for job in walk_jobs])
        if structure_jobs:
            figures["structures"] = structures_section([job.result() for job in structure_jobs])
        if balance_jobs:
            results = {name: [job.result() for job in jobs] for name, jobs in balance_jobs.items()}
            if "seed" in results:
                figures["balance"] = balance_section(results)
            else:
                figures["balance"]["variants"].update({name: balance_summary(runs) for name, runs in results.items()})
    command = " ".join(["python", "bench/biped.py", *sys.argv[1:]])
    for name in sections:  # variants added to a merged run's keep the commands that made the rest
        earlier = figures["commands"].get(name) if adding and name == "balance" else None
        figures["commands"][name] = f"{earlier}; then {command}" if earlier else command
    write_json(args.json, figures)
    if args.plot and {"walk", "balance"} <= figures.keys():
        plot(figures, args.plot)


def _run_line(figures: dict, keys: tuple[str, ...]) -> dict:
    fresh = figures["final_fresh_poses"]
    line = {"seed": figures["seed"], **{k: figures[k] for k in keys}, "fresh_poses_mean": fresh["mean"]}
    if figures.get("energy_weight"):  # the seed's measure of the same FSM beside the priced one
        line["fresh_poses_inverse_deviation_mean"] = fresh["inverse_deviation_mean"]
    return line


if __name__ == "__main__":
    main()
