"""Steady-state FSM runs through the real API: no generation barrier, FSM genomes shown and checked, replays kept for new bests.

The fitness here is a plain function of the genome (the biped simulator is
tested in test_biped_sim.py and end to end in test_biped_end_to_end.py), so
these tests pin what the server does, trial by trial, on SQLite and on PostgreSQL.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from conftest import STORES, from_json
from robot_kinds import get_kind
from evolution.fsm import linear_fsm

pytestmark = pytest.mark.parametrize("store", STORES, indirect=True)

KIND = "biped-walk"


def score(genome: dict) -> float:
    """More states, and a first state leaning the torso back, score more (inside biped-walk's fitness range)."""
    return len(genome["states"]) + genome["states"][0]["variables"][17]


def fsm_run(api, **settings) -> dict:
    body = {"optimizer": "steady-state", "robot_kind": KIND, "seed": 4, "steady_state": {"population_size": 6, "max_evaluations": 30, **settings}}
    return api.create_run(**body)


def test_three_robots_stay_busy_with_no_generation_barrier_and_no_result_is_lost(api):
    tokens = [api.register_robot(f"biped-{i}", KIND) for i in range(3)]
    run = fsm_run(api)
    assert run["optimizer"] == "steady-state" and run["direction"] == "maximize" and run["trials"]["queued"] == 6
    leases = {t: api.lease_ok(t) for t in tokens}
    posted = 0
    # Robots finish in a rotating, uneven order; every robot must find work every time until the budget is used.
    order = [0, 0, 1, 2, 0, 1, 1, 2, 0]
    step = 0
    while leases:
        token = tokens[order[step % len(order)]]
        step += 1
        if token not in leases:
            continue
        lease = leases.pop(token)
        assert api.result(token, lease["lease_id"], score(lease["genome"])).status_code == 200
        posted += 1
        response = api.lease(token)
        if response.status_code == 200:
            leases[token] = response.json()
        else:
            assert posted > 30 - 3, f"a robot found no work after {posted} results"
    shown = api.run(run["id"])
    assert shown["state"] == "completed" and shown["end_reason"] == "30 evaluations, the limit"
    assert posted == 30 == shown["real_trials"] and shown["trials"]["queued"] == 0
    told = api.sql("select count(*) from individuals where told = ? and purpose = 'search'", True)[0][0]
    assert told == 30
    # each offspring is its own batch: it was told the moment its result came in
    assert api.sql("select count(distinct batch) from individuals")[0][0] == 30


def test_one_robot_through_the_server_gets_exactly_the_candidates_of_the_bare_optimizer(api):
    """The biped benchmark evolves in-process with the optimizer alone (bench/biped.py); the server's steady-state path asks the same."""
    from evolution.direction import Direction
    from evolution.optimizer import Evaluation
    from evolution.steady_state import SteadyStateConfig, SteadyStateFsm

    settings = {"population_size": 6, "max_evaluations": 30, "structural_mutation_probability": 0.3}
    token = api.register_robot("biped-0", KIND)
    run = fsm_run(api, **settings)
    served = []
    while (response := api.lease(token)).status_code == 200:
        lease = response.json()
        served.append(lease["genome"])
        assert api.result(token, lease["lease_id"], score(lease["genome"])).status_code == 200
    assert api.run(run["id"])["state"] == "completed"
    bare = SteadyStateFsm(SteadyStateConfig(**settings), get_kind(KIND).genome_space({}), Direction.MAXIMIZE, 4)
    asked, pending = [], bare.ask(1)
    while pending:
        candidate = pending.pop(0)
        asked.append(candidate.genome)
        bare.tell([Evaluation(candidate.number, score(candidate.genome))])
        pending = pending or bare.ask(1)
    assert len(served) == 30 and served == asked


def test_a_new_result_breeds_only_for_a_free_robot(api):
    tokens = [api.register_robot(f"biped-{i}", KIND) for i in range(2)]
    run = fsm_run(api)
    bred = []
    for _ in range(6):  # one robot works through the initial population; the other is registered but idle
        lease = api.lease_ok(tokens[0])
        api.result(tokens[0], lease["lease_id"], score(lease["genome"]))
        shown = api.run(run["id"])
        bred.append((shown["individuals_bred"], shown["trials"]["queued"]))
    # While the queue holds a trial for every robot nothing is bred; then one offspring per result, for each free robot.
    assert bred == [(6, 5), (6, 4), (6, 3), (6, 2), (7, 2), (8, 2)]


def test_an_fsm_individual_is_shown_with_its_states_variables_and_ordered_transitions(api):
    token = api.register_robot("biped-0", KIND)
    run = fsm_run(api)
    lease = api.lease_ok(token)
    assert isinstance(lease["genome"], dict) and len(lease["genome"]["states"]) == 8  # the kind's 8 rough reference states
    api.result(token, lease["lease_id"], score(lease["genome"]))
    individual_id = api.sql("select individual_id from trials where id = ?", lease["trial_id"])[0][0]
    shown = api.client.get(f"/api/v1/runs/{run['id']}/individuals/{individual_id}", headers=api.operator).json()
    assert shown["genome"] == lease["genome"]
    states = shown["genome"]["states"]
    assert [s["transitions"][0]["target"] for s in states] == [2, 3, 4, 5, 6, 7, 8, 1]  # linear: i -> i+1, the last -> 1
    assert all(len(s["variables"]) == 20 for s in states)
    fsm = shown["fsm"]
    assert fsm["transitions"] == 8 and fsm["states"][0]["number"] == 1
    assert list(fsm["states"][0]["variables"])[:4] == ["Kp_shank_1", "phi_ref_shank_1", "Kd_shank_1", "tau0_shank_1"]
    assert fsm["states"][7]["transitions"] == [
        {
            "priority": 1, "variable": "z6", "op": "<", "constant": states[7]["transitions"][0]["constant"], "target": 1,
            "variable_meaning": "the total posture deviation, sqrt(z1^2 + ... + z5^2)", "unit": "rad",
        }
    ]
    assert shown["decoded"][0]["transitions"].startswith("z6 < ") and " rad -> 2" in shown["decoded"][0]["transitions"]
    # Issue 28: the numbers say what they are, in which unit.
    assert fsm["variable_units"]["Kp_shank_1"] == "Nm/rad" and fsm["variable_units"]["Kd_torso"] == "Nm s/rad"
    assert fsm["variable_units"]["phi_ref_thigh_2"] == "rad" and fsm["variable_units"]["tau0_shank_2"] == "Nm"
    assert fsm["condition_legend"].startswith("z1–z5: each link's angle minus the state's reference") and fsm["condition_legend"].endswith("all in rad")
    # A linear FSM is one cycle: every state is reachable from state 1.
    assert fsm["reachable_states"] == 8 and all(s["reachable"] for s in fsm["states"])
    assert [row["reachable"] for row in shown["decoded"]] == ["yes"] * 8


def test_the_structure_curve_counts_states_per_candidate(api):
    token = api.register_robot("biped-0", KIND)
    run = fsm_run(api, structural_mutation_probability=0.5)
    while (response := api.lease(token)).status_code == 200:
        lease = response.json()
        api.result(token, lease["lease_id"], score(lease["genome"]))
    points = api.client.get(f"/api/v1/runs/{run['id']}/fsm-structure", headers=api.operator).json()
    assert [p["number"] for p in points] == list(range(30))
    assert points[0]["states"] == 8 and len({p["states"] for p in points}) > 1  # structural mutations changed the size
    best = max(points, key=lambda p: p["fitness"])
    assert points[-1]["best_fitness"] == best["fitness"] and points[-1]["best_states"] == best["states"]
    other = api.create_run(ga={"population_size": 4, "generations": 1})
    response = api.client.get(f"/api/v1/runs/{other['id']}/fsm-structure", headers=api.operator)
    assert response.status_code == 409 and "not FSMs" in response.json()["detail"]


def test_a_replay_is_kept_only_for_a_new_best(api):
    token = api.register_robot("biped-0", KIND)
    run = fsm_run(api)
    replay = {"t": [0.0, 0.02], "angles": {"torso": [0.0, 0.01]}}
    kept = []
    for fitness in (1.0, 0.5, 2.0, 2.0, 1.5):
        lease = api.lease_ok(token)
        assert api.result(token, lease["lease_id"], fitness, raw={"replay": replay}).status_code == 200
        raw = from_json(api.sql("select raw_result from trials where id = ?", lease["trial_id"])[0][0])
        kept.append("replay" in raw)
    assert kept == [True, False, True, True, False]
    shown = api.client.get(f"/api/v1/runs/{run['id']}/replay", headers=api.operator).json()
    assert shown["fitness"] == 2.0 and shown["replay"] == replay


@pytest.mark.parametrize(
    "breakage, loc",
    [
        (lambda g: g["states"][0]["transitions"][0].update(target=9), ["states", 0, "transitions", 0, "target"]),  # a missing state
        (lambda g: g.update(states=[]), ["states"]),  # no states
        (lambda g: g["states"][1]["variables"].__setitem__(3, "NaN"), ["states", 1, "variables", 3]),
    ],
)
def test_a_malformed_fsm_from_an_operator_gets_422_naming_the_field(api, breakage, loc):
    token = api.register_robot("biped-0", KIND)
    fsm_run(api)
    genome = copy.deepcopy(api.lease_ok(token)["genome"])
    assert api.client.post(f"/api/v1/kinds/{KIND}/decode", json={"genome": genome}, headers=api.operator).status_code == 200
    breakage(genome)
    before = api.snapshot()
    response = api.client.post(f"/api/v1/kinds/{KIND}/decode", json={"genome": genome}, headers=api.operator)
    assert response.status_code == 422
    assert response.json()["errors"][0]["loc"] == ["body", "genome", *loc]
    assert api.snapshot() == before


def test_steady_state_refuses_a_kind_whose_genomes_are_not_fsms(api):
    response = api.client.post("/api/v1/runs", json={"optimizer": "steady-state", "robot_kind": "function-nd"}, headers=api.operator)
    assert response.status_code == 422 and "searches fsm genomes" in response.text


# ---- the run service with a steady-state optimizer: what a review found (each once a stall, a 500 or an overrun) ----


def reference_fsm() -> dict:
    space = get_kind(KIND).genome_space({})
    return space.to_json(linear_fsm(space, space.reference_states, np.random.default_rng(0)))


def serve_robots(api, tokens, fitness=lambda k: 1.0 + 0.37 * ((k * 7) % 11), limit=400) -> int:
    """Each robot in turn leases and reports (the clock moving 1 s a result) until none finds work; the results posted."""
    posted = 0
    for _ in range(limit):
        progressed = False
        for token in tokens:
            response = api.lease(token)
            if response.status_code != 200:
                continue
            api.clock.advance(1.0)
            assert api.result(token, response.json()["lease_id"], fitness(posted)).status_code == 200
            posted += 1
            progressed = True
        if not progressed:
            break
    return posted


def test_many_free_robots_get_offspring_with_unique_trial_seeds(api):
    tokens = [api.register_robot(f"biped-{i}", KIND) for i in range(9)]
    run = fsm_run(api)
    assert serve_robots(api, tokens) == 30
    assert api.run(run["id"])["state"] == "completed"
    seeds = [s for (s,) in api.sql("select trial_seed from trials")]
    assert len(seeds) == len(set(seeds)) == 30


def test_a_calibration_trial_does_not_stall_a_steady_state_run(api):
    token = api.register_robot("biped-0", KIND)
    noise = {"reference_genome": reference_fsm(), "calibrate_every": 3, "report": "single-trial", "estimate": "mean"}
    run = api.create_run(optimizer="steady-state", robot_kind=KIND, seed=1, steady_state={"population_size": 2, "max_evaluations": 20}, noise=noise)
    serve_robots(api, [token])
    shown = api.run(run["id"])
    assert shown["state"] == "completed" and shown["end_reason"] == "20 evaluations, the limit"
    references = api.sql("select count(*) from individuals where run_id = ? and purpose = 'reference'", run["id"])[0][0]
    assert references >= 5


def test_free_robots_never_take_a_steady_state_run_past_its_budget(api):
    tokens = [api.register_robot(f"biped-{i}", KIND) for i in range(4)]
    run = api.create_run(optimizer="steady-state", robot_kind=KIND, seed=1, steady_state={"population_size": 4, "max_evaluations": 100}, max_real_trials=7, noise="off")
    serve_robots(api, tokens)
    shown = api.run(run["id"])
    assert shown["state"] == "completed" and shown["real_trials"] == 7 and "7 of 7" in shown["end_reason"]


def test_the_racing_finale_of_a_steady_state_run_is_decided_not_cut_short(api):
    tokens = [api.register_robot(f"biped-{i}", KIND) for i in range(3)]
    run = api.create_run(optimizer="steady-state", robot_kind=KIND, seed=1, steady_state={"population_size": 4, "max_evaluations": 1000}, noise="race", max_real_trials=30)
    serve_robots(api, tokens)
    shown = api.run(run["id"])
    assert shown["state"] == "completed" and shown["race"]["phase"] == "decided" and shown["best_basis"] == "race"
    assert shown["real_trials"] <= 30


@pytest.mark.parametrize(
    "config, message",
    [
        ({"surrogate": {"enabled": True}}, "surrogate.enabled must be false"),
        ({"noise": {"estimate": "lwr"}}, "'lwr' is not available"),
        ({"noise": {"remeasure_per_generation": 1}}, "remeasure_per_generation must be 0"),
    ],
)
def test_what_a_steady_state_fsm_run_cannot_use_is_refused_up_front(api, config, message):
    before = api.snapshot()
    body = {"optimizer": "steady-state", "robot_kind": KIND, "steady_state": {"population_size": 6, "max_evaluations": 30}, **config}
    response = api.client.post("/api/v1/runs", json=body, headers=api.operator)
    assert response.status_code == 422 and message in response.text
    assert api.snapshot() == before


def test_a_reference_trial_never_becomes_the_replay_shown(api):
    token = api.register_robot("biped-0", KIND)
    noise = {"reference_genome": reference_fsm(), "calibrate_every": 100, "report": "single-trial", "estimate": "mean"}
    run = api.create_run(optimizer="steady-state", robot_kind=KIND, seed=1, steady_state={"population_size": 2, "max_evaluations": 6}, noise=noise)
    replay = {"t": [0.0], "angles": {"torso": [0.0]}}
    for _ in range(3):  # the reference trial is leased first, then the search's
        lease = api.lease_ok(token)
        purpose = api.sql("select i.purpose from trials t join individuals i on i.id = t.individual_id where t.id = ?", lease["trial_id"])[0][0]
        fitness = 9.0 if purpose == "reference" else 1.0
        api.result(token, lease["lease_id"], fitness, raw={"replay": replay})
    shown = api.client.get(f"/api/v1/runs/{run['id']}/replay", headers=api.operator).json()
    assert shown["fitness"] == 1.0
