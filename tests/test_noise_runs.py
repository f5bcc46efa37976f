"""Noise-aware runs through the API: the budget, the reported best, selection on the estimate, re-measurement, racing; on SQLite and on PostgreSQL."""

from __future__ import annotations

import hashlib
import math
from collections import defaultdict

import pytest
from scipy.special import stdtrit

from conftest import STORES
from test_run_lifecycle import drain, ones

pytestmark = pytest.mark.parametrize("store", STORES, indirect=True)


def noisy(genome: str, trial: int) -> float:
    """A genome's ones count plus deterministic noise of up to +-20 that differs from trial to trial."""
    wobble = int(hashlib.sha256(f"{genome}/{trial}".encode()).hexdigest()[:4], 16) % 41 - 20
    return float(genome.count("1") + wobble)


def drain_noisy(api, token: str) -> int:
    trials = 0
    while True:
        response = api.lease(token)
        if response.status_code == 204:
            return trials
        lease = response.json()
        assert api.result(token, lease["lease_id"], noisy(lease["genome"], trials)).status_code == 200
        trials += 1


def trials_by_genome(api, run_id: int) -> dict[str, list[float]]:
    rows = api.sql(
        "select i.genome, t.fitness from trials t join individuals i on i.id = t.individual_id "
        "where t.run_id = ? and t.state = 'done' and i.purpose != 'reference' order by t.id",
        run_id,
    )
    pooled: dict[str, list[float]] = defaultdict(list)
    for genome, fitness in rows:
        pooled[genome].append(fitness)
    return dict(pooled)


def test_the_budget_ends_the_run_before_a_batch_would_overrun_it(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 6, "generations": 100}, seed=3, max_real_trials=25, noise="estimate")
    assert drain(api, token) == 24  # a fifth generation of 6 would need 30
    shown = api.run(run["id"])
    assert shown["state"] == "completed" and "real-trial budget: 24 of 25" in shown["end_reason"]
    assert shown["real_trials"] == 24 and shown["max_real_trials"] == 25


def test_a_budget_smaller_than_the_first_batch_or_a_race_without_a_budget_is_refused(api):
    for body, words in (
        ({"ga": {"population_size": 6, "generations": 5}, "max_real_trials": 5}, "first batch alone needs 6"),
        ({"ga": {"population_size": 6, "generations": 5}, "noise": "race"}, "needs max_real_trials"),
        ({"noise": "loud"}, "noise"),
        ({"noise": {"race_fraction": 1.5}, "max_real_trials": 100}, "race_fraction"),
        # the 'outcome' estimate needs a kind whose trials work or fail outright (issue 26): the test function's do not
        ({"robot_kind": "function-nd", "optimizer": "cmaes", "noise": {"estimate": "outcome"}}, "declares no failed-trial threshold"),
        ({"robot_kind": "biped-balance", "optimizer": "steady-state", "noise": {"estimate": "outcome"}}, "no distance for the LWR model"),
    ):
        response = api.client.post("/api/v1/runs", json=body, headers=api.operator)
        assert response.status_code == 422 and words in response.text, (body, response.text)
    assert api.sql("select count(*) from runs") == [(0,)]


def test_an_outcome_run_reports_the_genome_the_outcome_model_ranks_first(api):
    """issue 26's noise model that fits a trial that works or fails: the run service computes it as the pure core does."""
    from evolution.direction import Direction
    from evolution.noise import NoiseSettings, estimate_genomes, reported_order
    from robot_kinds import get_kind

    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 8, "generations": 4}, seed=6, noise={"estimate": "outcome", "remeasure_per_generation": 2})
    trials = 0
    while (response := api.lease(token)).status_code == 200:  # about a third of the trials wedge (0), as a start pose decides
        lease = response.json()
        wedged = int(hashlib.sha256(f"wedge/{trials}".encode()).hexdigest()[:2], 16) < 85
        assert api.result(token, lease["lease_id"], 0.0 if wedged else noisy(lease["genome"], trials)).status_code == 200
        trials += 1
    shown = api.run(run["id"])
    pooled = trials_by_genome(api, run["id"])
    assert any(x <= 2.0 for v in pooled.values() for x in v) and any(x > 2.0 for v in pooled.values() for x in v)  # both outcomes to fit
    kind = get_kind("rcx-wallfollower")
    found = estimate_genomes(pooled, NoiseSettings(estimate="outcome"), kind.genome_space({}), kind.surrogate_distance({}), kind.failed_trial_at_most({}))
    expected = reported_order(found, Direction.MAXIMIZE)[0]
    assert shown["best_basis"] == "estimate" and shown["best"]["genome"] == expected.key
    assert math.isclose(shown["best"]["estimate"], expected.estimate)


def test_the_reported_best_is_the_best_shrunk_estimate_and_the_luckiest_trial_is_shown_beside_it(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 8, "generations": 5}, seed=4, noise={"remeasure_per_generation": 3})
    drain_noisy(api, token)
    shown = api.run(run["id"])
    pooled = trials_by_genome(api, run["id"])
    every = [x for values in pooled.values() for x in values]
    mu = sum(every) / len(every)
    shrunk = {g: (sum(v) + 2 * mu) / (len(v) + 2) for g, v in pooled.items()}
    first_seen = {g: i for i, g in enumerate(pooled)}
    expected = max(shrunk, key=lambda g: (shrunk[g], len(pooled[g]), -first_seen[g]))
    best = shown["best"]
    assert shown["best_basis"] == "estimate" and best["genome"] == expected
    assert best["trials"] == len(pooled[expected]) and math.isclose(best["estimate"], shrunk[expected])
    assert math.isclose(best["mean"], sum(pooled[expected]) / len(pooled[expected])) and best["stderr"] > 0
    # Its 95 % interval: its mean ± Student's t on the run's pooled within-genome noise (its degrees of freedom).
    dof = sum(len(v) - 1 for v in pooled.values())
    low, high = best["interval_95"]
    half = float(stdtrit(dof, 0.975)) * best["stderr"]
    assert math.isclose(low, best["mean"] - half) and math.isclose(high, best["mean"] + half) and half > 1.96 * best["stderr"]
    luckiest = max(every)
    assert shown["best_single_trial"]["fitness"] == luckiest
    assert luckiest in pooled[shown["best_single_trial"]["genome"]]
    # The same genome as the best estimate; only the reported best names who measured what it pools.
    assert shown["best_estimate"] == {**best, "measured_by": None}
    assert len(best["measured_by"]) == best["trials"] and sorted(m["fitness"] for m in best["measured_by"]) == sorted(pooled[expected])
    # Re-measurement put more than one trial behind the genomes the run believes in.
    assert best["trials"] > 1
    assert api.sql("select count(*) from individuals where run_id = ? and purpose = 'remeasure'", run["id"]) == [(4 * 3,)]


def test_lucb_re_measurements_go_to_the_leader_and_a_challenger_through_the_server(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 8, "generations": 5}, seed=4, noise={"remeasure_per_generation": 2, "remeasure_pick": "lucb"})
    assert run["config"]["noise"]["remeasure_pick"] == "lucb"
    drain_noisy(api, token)
    rows = api.sql("select batch, genome from individuals where run_id = ? and purpose = 'remeasure' order by number desc", run["id"])
    by_batch: dict[int, list[str]] = {}
    for batch, genome in rows:
        by_batch.setdefault(batch, []).append(genome)
    assert len(by_batch) == 4 and all(len(genomes) == 2 and len(set(genomes)) == 2 for genomes in by_batch.values())
    bad = api.client.post("/api/v1/runs", json={"noise": {"remeasure_pick": "worst"}}, headers=api.operator)
    assert bad.status_code == 422 and "remeasure_pick" in bad.text


def test_noise_off_reports_the_luckiest_single_trial_as_the_seed_does(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 8, "generations": 4}, seed=4, noise="off")
    drain_noisy(api, token)
    shown = api.run(run["id"])
    assert shown["best_basis"] == "single-trial" and {**shown["best"], "measured_by": None} == shown["best_single_trial"]
    (top,) = api.sql("select max(fitness) from trials where run_id = ? and state = 'done'", run["id"])[0]
    assert shown["best"]["fitness"] == top
    assert api.sql("select count(*) from individuals where run_id = ? and purpose != 'search'", run["id"]) == [(0,)]


@pytest.mark.parametrize("noise", [{"select_on": "estimate"}, {"select_on": "pooled", "estimate": "lwr"}])
def test_selection_on_the_estimate_tells_the_optimizer_the_estimate_not_the_trial(api, noise):
    """'pooled' tells the shrunk pooled trials whatever the run reports by (here LWR)."""
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 6, "generations": 3}, seed=8, noise=noise)
    for _ in range(6):  # generation 0 only
        lease = api.lease_ok(token)
        assert api.result(token, lease["lease_id"], ones(lease["genome"]) * 3).status_code == 200
    parents = api.optimizer_state(run["id"])["parents"]
    raw = {g: f for g, f in api.sql("select genome, fitness from individuals where run_id = ? and generation = 0", run["id"])}
    mu = sum(raw.values()) / len(raw)
    assert len(parents) == 6
    for _number, genome, told in parents:
        assert math.isclose(told, (raw[genome] + 2 * mu) / 3)


def test_the_racing_finale_spends_its_share_of_the_budget_once_and_reports_its_survivor(api):
    token = api.register_robot("r1")
    run = api.create_run(
        ga={"population_size": 6, "generations": 100}, seed=5, max_real_trials=40, noise={"race_fraction": 0.3, "race_candidates": 4}
    )
    trials = drain_noisy(api, token)
    shown = api.run(run["id"])
    # Search: 40 - round(0.3 * 40) = 28 trials, so 4 generations of 6; the finale gets the remaining 16.
    race_individuals = api.sql("select count(*) from individuals where run_id = ? and purpose = 'race'", run["id"])[0][0]
    assert api.sql("select count(*) from individuals where run_id = ? and purpose = 'search'", run["id"]) == [(24,)]
    assert race_individuals == 16 and trials == shown["real_trials"] == 40
    # Every race individual has exactly one trial; nothing was measured twice or left queued.
    assert api.sql(
        "select count(*) from individuals i where i.purpose = 'race' and (select count(*) from trials t where t.individual_id = i.id) != 1"
    ) == [(0,)]
    assert api.sql("select count(*) from trials where run_id = ? and state != 'done'", run["id"]) == [(0,)]
    race = shown["race"]
    assert race["phase"] == "decided" and race["trials"] == 16 and race["budget"] == 16 and race["rounds"] == 2
    assert shown["best_basis"] == "race" and shown["best"]["genome"] == race["survivors"][0]
    assert "racing finale decided" in shown["end_reason"]
    # The survivor's estimate was the best of the final round's two.
    rounds = api.sql("select operator, genome, count(*) from individuals where run_id = ? and purpose = 'race' group by operator, genome", run["id"])
    by_round = defaultdict(dict)
    for operator, genome, count in rounds:
        by_round[operator][genome] = count
    assert sorted(by_round) == ["race-round-0", "race-round-1"]
    assert len(by_round["race-round-0"]) == 4 and len(by_round["race-round-1"]) == 2
    assert shown["best"]["genome"] in by_round["race-round-1"]


def test_a_failed_race_trial_does_not_stall_the_finale(api):
    token = api.register_robot("r1")
    run = api.create_run(
        ga={"population_size": 4, "generations": 100},
        seed=6,
        max_real_trials=20,
        max_trial_attempts=1,
        on_trial_failed="give_up",
        noise={"race_fraction": 0.4, "race_candidates": 2},
    )
    failed = 0
    while (response := api.lease(token)).status_code == 200:
        lease = response.json()
        (purpose,) = api.sql("select i.purpose from trials t join individuals i on i.id = t.individual_id where t.id = ?", lease["trial_id"])[0]
        if purpose == "race" and not failed:
            assert api.failure(token, lease["lease_id"], "cable pulled").status_code == 200
            failed += 1
            continue
        assert api.result(token, lease["lease_id"], ones(lease["genome"])).status_code == 200
    shown = api.run(run["id"])
    assert failed == 1 and shown["state"] == "completed" and shown["best_basis"] == "race"
    assert api.sql("select count(*) from individuals where run_id = ? and purpose = 'race' and status = 'given_up'", run["id"]) == [(1,)]


def test_a_run_that_names_no_noise_gets_its_kinds_choice(api):
    """rcx-wallfollower: the preset bench/noise.py measured best; without a budget, the same without a finale; function-nd: off."""
    from evolution.noise import NOISE_PRESETS

    chosen = {k: v for k, v in NOISE_PRESETS["smoothed-race"].__dict__.items()}
    for body, expected in (
        ({"ga": {"population_size": 4, "generations": 5}, "max_real_trials": 40}, chosen),
        ({"ga": {"population_size": 4, "generations": 5}}, {**chosen, "race_fraction": 0.0}),
        ({"robot_kind": "function-nd", "optimizer": "cmaes"}, NOISE_PRESETS["off"].__dict__),
    ):
        response = api.client.post("/api/v1/runs", json=body, headers=api.operator)
        assert response.status_code == 201, response.text
        assert response.json()["config"]["noise"] == expected


def done_trials(api, run_id: int) -> int:
    return api.sql("select count(*) from trials where run_id = ? and state = 'done'", run_id)[0][0]


def test_re_measurements_are_counted_before_a_batch_is_asked_so_the_budget_holds(api):
    """Review finding: the first batch has no re-measurements, the second has; sizing by the first overran 13 by 1."""
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 6, "generations": 100}, seed=3, max_real_trials=13, noise="smoothed")
    drain(api, token)
    assert done_trials(api, run["id"]) <= 13 and "of 13 used" in api.run(run["id"])["end_reason"]


def test_a_late_result_for_a_given_up_trial_cannot_overrun_a_spent_budget(api):
    token = api.register_robot("r1")
    run = api.create_run(
        ga={"population_size": 4, "generations": 100}, seed=3, max_real_trials=7, noise="estimate", on_trial_failed="give_up", max_trial_attempts=1
    )
    lease = api.lease_ok(token)
    api.clock.advance(31)
    api.reap()  # its only attempt expired: given up, and its place in the budget went to another trial
    drain(api, token)
    before = api.snapshot()
    response = api.result(token, lease["lease_id"], 5.0)
    assert response.status_code == 409 and "budget of 7 is spent" in response.text
    assert api.snapshot() == before and done_trials(api, run["id"]) == 7


def test_a_search_that_stops_early_does_not_hand_all_the_rest_of_the_budget_to_the_finale(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 4, "generations": 2}, seed=3, max_real_trials=1000, noise="race")
    trials = drain(api, token)
    race = api.run(run["id"])["race"]
    # The finale's share is 300; with what no batch could use (one batch of 4) at most 304.
    assert race["budget"] == 304 and trials == 8 + race["trials"] <= 8 + 304


def test_a_reference_trial_never_reaches_the_target(api):
    from sim_fallback.maze import HAND_DESIGNED_GENOME

    token = api.register_robot("r1")
    run = api.create_run(
        ga={"population_size": 4, "generations": 5},
        seed=3,
        target_fitness=900,
        noise={"estimate": "mean", "report": "single-trial", "reference_genome": HAND_DESIGNED_GENOME, "calibrate_every": 3},
    )
    drain(api, token, fitness=lambda g: 1000.0 if g == HAND_DESIGNED_GENOME else float(g.count("1")))
    shown = api.run(run["id"])
    assert api.sql("select count(*) from individuals where run_id = ? and purpose = 'reference'", run["id"])[0][0] > 0
    assert shown["state"] == "completed" and "target" not in shown["end_reason"] and shown["best"]["fitness"] < 900


def race_seeds(api, run_id: int) -> dict[str, dict[str, list[int]]]:
    """Per finale round, each survivor's trial seeds (its start poses)."""
    rows = api.sql(
        "select i.operator, i.genome, t.trial_seed from individuals i join trials t on t.individual_id = i.id "
        "where i.run_id = ? and i.purpose = 'race' order by t.id", run_id,
    )
    rounds: dict[str, dict[str, list[int]]] = defaultdict(lambda: defaultdict(list))
    for operator, genome, seed in rows:
        rounds[operator][genome].append(seed)
    return rounds


def test_common_race_poses_give_every_survivor_of_a_round_the_same_start_poses(api):
    """Issue 26: paired comparisons in the finale; each trial its own pose stays the default."""
    token = api.register_robot("r1")
    common = api.create_run(
        ga={"population_size": 6, "generations": 100}, seed=5, max_real_trials=40,
        noise={"race_fraction": 0.3, "race_candidates": 4, "race_poses": "common", "race_rank": "race-trials"},
    )
    drain_noisy(api, token)
    shown = api.run(common["id"])
    assert shown["race"]["phase"] == "decided" and shown["state"] == "completed"
    rounds = race_seeds(api, common["id"])
    assert sorted(rounds) == ["race-round-0", "race-round-1"]
    for survivors in rounds.values():
        poses = list(survivors.values())
        assert len(poses) >= 2 and all(p == poses[0] for p in poses), "every survivor of a round starts from the same poses"
        assert len(set(poses[0])) == len(poses[0]), "and each of its trials from a pose of its own"
    assert set(rounds["race-round-0"][shown["best"]["genome"]]).isdisjoint(rounds["race-round-1"][shown["best"]["genome"]]), "new poses each round"
    # Ranked by the finale's own trials: the winner has the best mean over the last round's common poses.
    last = rounds["race-round-1"]
    means = {genome: sum(f for f in trials_by_genome(api, common["id"])[genome][-len(seeds):]) / len(seeds) for genome, seeds in last.items()}
    race_means = dict(api.sql(
        "select i.genome, avg(t.fitness) from individuals i join trials t on t.individual_id = i.id "
        "where i.run_id = ? and i.purpose = 'race' and t.state = 'done' group by i.genome", common["id"],
    ))
    assert shown["best"]["genome"] == max(last, key=lambda g: race_means[g]), (means, race_means)

    own = api.create_run(ga={"population_size": 6, "generations": 100}, seed=5, max_real_trials=40, noise={"race_fraction": 0.3, "race_candidates": 4})
    drain_noisy(api, token)
    first_round = list(race_seeds(api, own["id"])["race-round-0"].values())
    assert len({seed for seeds in first_round for seed in seeds}) == sum(len(seeds) for seeds in first_round), "by default each trial has a pose of its own"


def test_race_poses_and_rank_take_only_their_values(api):
    for noise in ({"race_fraction": 0.3, "race_poses": "paired"}, {"race_fraction": 0.3, "race_rank": "mean"}):
        response = api.client.post("/api/v1/runs", json={"max_real_trials": 40, "noise": noise}, headers=api.operator)
        assert response.status_code == 422, response.text
