"""The LWR sampling strategy inside real runs, through the API (seed section 3); on SQLite and on PostgreSQL."""

from __future__ import annotations

import pytest

from conftest import STORES
from test_run_lifecycle import drain

pytestmark = pytest.mark.parametrize("store", STORES, indirect=True)

SURROGATE = {"enabled": True, "real_per_generation": 2, "full_real_every": 3, "warmup_samples": 6}


def own_trials_by_generation(api, run_id: int) -> dict[int, int]:
    rows = api.sql(
        "select i.generation, count(t.id) from individuals i join trials t on t.individual_id = i.id "
        "where t.state = 'done' and i.run_id = ? group by i.generation",
        run_id,
    )
    return dict(rows)


def test_every_mth_generation_is_fully_real_and_the_others_measure_k(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 6, "generations": 7}, seed=5, surrogate={**SURROGATE, "on_duplicate": "remeasure"})
    drain(api, token)
    per_generation = own_trials_by_generation(api, run["id"])
    assert per_generation[0] == per_generation[3] == per_generation[6] == 6
    assert all(per_generation[g] == 2 for g in (1, 2, 4, 5))
    shown = api.run(run["id"])
    assert shown["real_trials"] == 3 * 6 + 4 * 2 and shown["individuals_bred"] == 42
    assert shown["surrogate"]["predicted_individuals"] == 4 * 4


def test_a_predicted_individual_is_never_the_reported_best(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 6, "generations": 4}, seed=2, surrogate=SURROGATE)
    drain(api, token)
    # Make one prediction look better than anything measured: it still must not count.
    api.sql("update individuals set fitness = 1400 where id = (select min(id) from individuals where fitness_source = 'predicted')")
    best = api.run(run["id"])["best"]
    (real_max,) = api.sql("select max(fitness) from individuals where fitness_source = 'real' and run_id = ?", run["id"])[0]
    assert best["fitness"] == real_max < 1400
    (source,) = api.sql("select fitness_source from individuals where id = ?", best["individual_id"])[0]
    assert source == "real"


def test_predictions_are_stored_with_their_error_and_marked(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 6, "generations": 3}, seed=2, surrogate=SURROGATE)
    drain(api, token)
    individuals = [
        i
        for g in (1, 2)  # the model-assisted generations
        for i in api.client.get(f"/api/v1/runs/{run['id']}/generations/{g}/individuals", headers=api.operator).json()
    ]
    predicted = [i for i in individuals if i["fitness_source"] == "predicted"]
    assert predicted
    for individual in predicted:
        assert individual["predicted_error"] is not None and individual["real_trials"] == 0
        assert individual["fitness"] == individual["predicted_fitness"]
    measured = [i for i in individuals if i["fitness_source"] == "real" and i["predicted_fitness"] is not None]
    assert measured and all(i["predicted_error"] is None and i["real_trials"] == 1 for i in measured)


def test_surrogate_accuracy_is_reported_from_later_measured_predictions(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 6, "generations": 5}, seed=3, surrogate=SURROGATE)
    drain(api, token)
    status = api.run(run["id"])["surrogate"]
    assert status["enabled"] and status["rank_pairs"] > 0
    assert -1.0 <= status["rank_tau"] <= 1.0


def test_a_measured_genome_is_reused_instead_of_costing_another_trial(api):
    token = api.register_robot("r1")
    # Elitism copies the best genome into every generation: a known duplicate.
    run = api.create_run(ga={"population_size": 5, "generations": 4, "elitism": 1}, seed=1, surrogate={**SURROGATE, "full_real_every": 1})
    drain(api, token)
    elites = api.sql(
        "select i.id, i.genome, i.fitness, i.fitness_trials, (select count(*) from trials t where t.individual_id = i.id) "
        "from individuals i where i.operator = 'elite' and i.run_id = ?",
        run["id"],
    )
    assert len(elites) == 3
    for _, genome, fitness, fitness_trials, trials in elites:
        assert trials == 0 and fitness_trials >= 1
        measured = [f for (f,) in api.sql(
            "select t.fitness from trials t join individuals i on i.id = t.individual_id where i.genome = ? and t.state = 'done'", genome
        )]
        assert fitness == sum(measured) / len(measured)
    (genomes, trials) = api.sql(
        "select count(distinct i.genome), count(t.id) from trials t join individuals i on i.id = t.individual_id where t.run_id = ?", run["id"]
    )[0]
    assert genomes == trials, "no genome was measured twice"
    assert api.run(run["id"])["surrogate"]["reused_individuals"] >= 3


def test_remeasure_setting_measures_a_duplicate_again(api):
    token = api.register_robot("r1")
    run = api.create_run(
        ga={"population_size": 5, "generations": 3, "elitism": 1}, seed=1, surrogate={**SURROGATE, "full_real_every": 1, "on_duplicate": "remeasure"}
    )
    drain(api, token)
    elite_trials = api.sql(
        "select count(t.id) from individuals i join trials t on t.individual_id = i.id where i.operator = 'elite' and i.run_id = ?", run["id"]
    )
    assert elite_trials == [(2,)]


def test_adaptive_k_adds_real_trials_in_model_order_until_tau_is_reached(api):
    token = api.register_robot("r1")
    settings = {**SURROGATE, "adaptive": True, "adaptive_initial": 2, "adaptive_batch": 1, "tau_target": 0.85, "full_real_every": 10}
    run = api.create_run(ga={"population_size": 8, "generations": 5}, seed=4, surrogate={**settings, "on_duplicate": "remeasure"})
    drain(api, token)
    per_generation = own_trials_by_generation(api, run["id"])
    assert per_generation[0] == 8
    assert all(2 <= per_generation[g] <= 8 for g in range(1, 5))
    added = api.sql("select count(*) from trial_events where event = 'adaptive-more-real'")[0][0]
    assert added == sum(per_generation[g] - 2 for g in range(1, 5))
    assert api.run(run["id"])["state"] == "completed"


def test_turning_the_surrogate_off_changes_nothing(api):
    token = api.register_robot("r1")
    plain = api.create_run(ga={"population_size": 5, "generations": 3}, seed=8)
    drain(api, token)
    off = api.create_run(ga={"population_size": 5, "generations": 3}, seed=8, surrogate={**SURROGATE, "enabled": False, "real_per_generation": 1})
    drain(api, token)

    def history(run_id):
        return api.sql(
            "select i.generation, i.index_in_generation, i.genome, i.fitness, i.fitness_source, i.predicted_fitness, count(t.id) "
            "from individuals i left join trials t on t.individual_id = i.id where i.run_id = ? group by i.id order by i.id",
            run_id,
        )

    assert history(plain["id"]) == history(off["id"])
    assert api.sql("select count(*) from trial_events where event = 'sampling-plan'") == [(0,)]


def test_fixed_k_runs_that_reuse_duplicates_always_complete(api):
    """Copies of a genome the model did not pick share its prediction instead of waiting forever (review finding)."""
    token = api.register_robot("r1")
    for seed in range(4):
        run = api.create_run(ga={"population_size": 10, "generations": 8}, seed=seed, surrogate=SURROGATE)
        drain(api, token)
        shown = api.run(run["id"])
        assert shown["state"] == "completed", f"seed {seed} stalled at generation {shown['generation']}"
        assert api.sql("select count(*) from individuals where run_id = ? and status = 'pending'", run["id"]) == [(0,)]


def test_adaptive_runs_that_reuse_duplicates_always_complete(api):
    token = api.register_robot("r1")
    settings = {**SURROGATE, "adaptive": True, "adaptive_initial": 2, "adaptive_batch": 2}
    for seed in range(3):
        run = api.create_run(ga={"population_size": 10, "generations": 6}, seed=seed, surrogate=settings)
        drain(api, token)
        assert api.run(run["id"])["state"] == "completed", f"seed {seed} stalled"
        (genomes, trials) = api.sql(
            "select count(distinct i.genome), count(t.id) from trials t join individuals i on i.id = t.individual_id where t.run_id = ?", run["id"]
        )[0]
        assert genomes == trials, "no genome was measured twice"


def test_a_generation_made_only_of_genomes_measured_before_does_not_stall_the_run(api):
    """Found by the surrogate bench at 60 seeds: a generation whose every genome
    was measured before queues no trial, so no result would ever advance it."""
    token = api.register_robot("r1")
    # No crossover, no mutation: every child copies a parent, so from generation 1
    # on every genome is one measured in generation 0 and is reused.
    run = api.create_run(
        ga={"population_size": 4, "generations": 5, "crossover_probability": 0.0, "mutation_probability": 0.0},
        seed=1,
        surrogate={**SURROGATE, "on_duplicate": "reuse"},
    )
    assert drain(api, token) == 4, "only generation 0 costs trials"
    shown = api.run(run["id"])
    assert shown["state"] == "completed" and shown["generation"] == 4, shown
    assert shown["real_trials"] == 4 and shown["individuals_bred"] == 20
    assert shown["surrogate"]["reused_individuals"] == 16
    bred = [e for (e,) in api.sql("select detail from trial_events where run_id = ? and event = 'batch-asked'", run["id"])]
    assert len(bred) == 5  # generation 0 at creation, then one batch per generation


def test_twins_given_up_with_their_original_share_its_late_result(api):
    token = api.register_robot("r1")
    api.create_run(
        ga={"population_size": 6, "generations": 3, "crossover_probability": 0.0, "mutation_probability": 1.0},
        on_trial_failed="give_up", max_trial_attempts=1, seed=3,
        surrogate={"enabled": True, "warmup_samples": 1, "full_real_every": 100, "real_per_generation": 6},
    )
    for i in range(6):
        lease = api.lease_ok(token)
        api.result(token, lease["lease_id"], float(i))
    late = api.lease_ok(token)
    (original,) = api.sql("select individual_id from trials where id = ?", late["trial_id"])[0]
    twins = api.sql(
        "select id from individuals i where generation = 1 and genome = ? and id != ? and not exists (select 1 from trials t where t.individual_id = i.id)",
        late["genome"], original,
    )
    assert twins, "this seed must breed a twin of the genome measured late"
    api.clock.advance(31)
    api.reap()
    assert api.sql("select status from individuals where id = ?", twins[0][0]) == [("given_up",)]
    assert api.result(token, late["lease_id"], 42.0).status_code == 200
    assert api.sql("select status, fitness from individuals where id = ?", twins[0][0]) == [("evaluated", 42.0)]
