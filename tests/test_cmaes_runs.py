"""CMA-ES runs on the function-nd kind through the real API: direction, given-up candidates, late results, genomes as JSON; on SQLite and on PostgreSQL."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import STORES
from robot_kinds.function_nd import to_point
from evolution.cmaes import CMAES
from evolution.genomes import RealVectors
from sim_fallback.functions import evaluate

pytestmark = pytest.mark.parametrize("store", STORES, indirect=True)

KIND = "function-nd"
OPTIONS = {"function": "sphere", "dimension": 3}


def sphere_of(genome: list[float]) -> float:
    return evaluate("sphere", to_point(genome, "sphere"))


def cmaes_run(api, **config) -> dict:
    body = {"optimizer": "cmaes", "robot_kind": KIND, "kind_options": OPTIONS, "cmaes": {"popsize": 5, "max_generations": 4}, "seed": 2}
    body.update(config)
    return api.create_run(**body)


def drain(api, token: str, fitness=sphere_of) -> int:
    trials = 0
    while (response := api.lease(token)).status_code == 200:
        lease = response.json()
        assert api.result(token, lease["lease_id"], fitness(lease["genome"])).status_code == 200
        trials += 1
    return trials


def test_a_cmaes_run_minimises_and_reports_the_smallest_real_fitness(api):
    token = api.register_robot("f1", KIND)
    run = cmaes_run(api)
    assert run["direction"] == "minimize" and run["generations"] == 4 and run["kind_options"] == OPTIONS
    assert drain(api, token) == 20
    shown = api.run(run["id"])
    assert shown["state"] == "completed" and shown["end_reason"] == "pycma stopped: maxiter 4"
    measured = [f for (f,) in api.sql("select fitness from trials where state = 'done'")]
    assert shown["best"]["fitness"] == min(measured)
    assert shown["best"]["genome"] == json.loads(api.sql("select genome from individuals where id = ?", shown["best"]["individual_id"])[0][0])
    generations = api.client.get(f"/api/v1/runs/{run['id']}/generations", headers=api.operator).json()
    assert [g["best"] for g in generations] == [g["min"] for g in generations]


def test_a_maximised_run_reports_the_largest_real_fitness(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 4, "generations": 2})
    assert run["direction"] == "maximize"
    while (response := api.lease(token)).status_code == 200:
        lease = response.json()
        api.result(token, lease["lease_id"], float(lease["genome"].count("1")))
    measured = [f for (f,) in api.sql("select fitness from trials where state = 'done'")]
    assert api.run(run["id"])["best"]["fitness"] == max(measured)


def test_the_lease_carries_the_genome_as_json_and_the_kinds_options(api):
    token = api.register_robot("f1", KIND)
    cmaes_run(api)
    lease = api.lease_ok(token)
    genome = lease["genome"]
    assert isinstance(genome, list) and len(genome) == 3 and all(0.0 <= g <= 1.0 for g in genome)
    assert lease["kind_options"] == OPTIONS
    assert [row["coordinate"] for row in lease["decoded"]] == [0, 1, 2]
    assert lease["decoded"][1]["x"] == pytest.approx(to_point(genome, "sphere")[1])


def test_target_fitness_of_a_minimised_run_is_reached_from_above(api):
    token = api.register_robot("f1", KIND)
    run = cmaes_run(api, target_fitness=1e6)  # every sphere value on the box is below this
    drain(api, token)
    shown = api.run(run["id"])
    assert shown["state"] == "completed" and shown["end_reason"].startswith("target fitness") and shown["generation"] == 0


def _optimizer_state(api, run_id: int) -> dict:
    return api.optimizer_state(run_id)


def test_a_given_up_candidate_reaches_tell_as_given_up(api):
    token = api.register_robot("f1", KIND)
    run = cmaes_run(api, on_trial_failed="give_up", max_trial_attempts=1)
    first = api.lease_ok(token)
    assert api.failure(token, first["lease_id"], "robot tipped over").status_code == 200
    drain(api, token)
    state = _optimizer_state(api, run["id"])
    first_batch = state["told_batches"][0] if state["told_batches"] else None
    assert first_batch is not None and first_batch[0] is None and all(v is not None for v in first_batch[1:])
    status, told = api.sql("select status, told from individuals i join trials t on t.individual_id = i.id where t.id = ?", first["trial_id"])[0]
    assert status == "given_up" and told == 1


def test_a_late_result_after_the_tell_is_stored_and_shown_but_never_told(api):
    token = api.register_robot("f1", KIND)
    run = cmaes_run(api, on_trial_failed="give_up", max_trial_attempts=1, cmaes={"popsize": 5, "max_generations": 2})
    late = api.lease_ok(token)
    api.clock.advance(31)  # the robot goes silent past its lease
    assert api.reap() == 1  # its only attempt is used up: given up
    for _ in range(4):
        lease = api.lease_ok(token)
        api.result(token, lease["lease_id"], sphere_of(lease["genome"]))
    told_before = _optimizer_state(api, run["id"])["told_batches"]
    assert told_before[0][0] is None  # told as given up

    response = api.result(token, late["lease_id"], sphere_of(late["genome"]))
    assert response.status_code == 200 and response.json()["late"] is True
    assert _optimizer_state(api, run["id"])["told_batches"] == told_before, "the late result reached the optimizer"
    view = api.client.get(f"/api/v1/runs/{run['id']}/generations/0/individuals", headers=api.operator).json()
    shown = next(i for i in view if i["number"] == 0)
    assert shown["fitness"] == sphere_of(late["genome"]) and shown["fitness_source"] == "real" and shown["told"] is True
    events = [e for (e,) in api.sql("select event from trial_events where run_id = ?", run["id"])]
    assert "late-result-after-tell" in events


def test_a_late_result_whose_expiry_queued_a_fresh_copy_counts_and_cancels_the_copy(api):
    token = api.register_robot("f1", KIND)
    run = cmaes_run(api, max_trial_attempts=1)  # on_trial_failed: requeue
    late = api.lease_ok(token)
    api.clock.advance(31)
    api.reap()
    fresh = api.sql("select id, state from trials where replaces_trial_id = ?", late["trial_id"])
    assert [state for _, state in fresh] == ["queued"]
    assert api.result(token, late["lease_id"], 1.5).status_code == 200
    assert api.sql("select state from trials where id = ?", fresh[0][0]) == [("cancelled",)]
    assert api.sql("select state from trials where id = ?", late["trial_id"]) == [("done",)]
    assert api.run(run["id"])["trials"]["done"] == 1


def test_the_optimizer_state_is_saved_with_every_tell_and_restores_the_same_search(api):
    token = api.register_robot("f1", KIND)
    run = cmaes_run(api)
    for _ in range(7):  # one batch of 5 told, two of the next one measured
        lease = api.lease_ok(token)
        api.result(token, lease["lease_id"], sphere_of(lease["genome"]))
    state = _optimizer_state(api, run["id"])
    assert len(state["told_batches"]) == 1 and len(state["waiting"]) == 5
    restored = CMAES.from_state_dict(state, RealVectors(3))
    queued = [json.loads(g) for (g,) in api.sql("select genome from individuals where batch = 5 order by number")]
    assert restored._batch == queued  # the batch out, asked again by the replay: the very genomes queued


@pytest.mark.parametrize(
    "kind, options, genome, loc",
    [
        ("function-nd", {"dimension": 3}, [0.1, float("nan"), 0.2], ["body", "genome", 1]),
        ("function-nd", {"dimension": 3}, [0.1, 1.5, 0.2], ["body", "genome", 1]),
        ("function-nd", {"dimension": 3}, [0.1, "x", 0.2], ["body", "genome", 1]),
        ("function-nd", {"dimension": 3}, [0.1, 0.2], ["body", "genome"]),
        ("rcx-wallfollower", {}, "01" * 31, ["body", "genome"]),
        ("rcx-wallfollower", {}, "2" * 64, ["body", "genome"]),
        ("rcx-wallfollower", {}, [0, 1], ["body", "genome"]),
    ],
)
def test_a_malformed_genome_for_each_kind_gets_422_naming_the_field(api, kind, options, genome, loc):
    body = json.dumps({"genome": genome, "kind_options": options})  # NaN goes out as the bare token NaN
    before = api.snapshot()
    response = api.client.post(f"/api/v1/kinds/{kind}/decode", content=body, headers={**api.operator, "Content-Type": "application/json"})
    assert response.status_code == 422, response.text
    assert response.json()["errors"][0]["loc"] == loc
    assert api.snapshot() == before


def test_a_valid_genome_is_normalised_and_decoded(api):
    response = api.client.post("/api/v1/kinds/function-nd/decode", json={"genome": [0, 0.5, 1], "kind_options": {"dimension": 3}}, headers=api.operator)
    assert response.status_code == 200
    assert response.json()["genome"] == [0.0, 0.5, 1.0] and response.json()["key"] == "[0.0,0.5,1.0]"
    assert [row["x"] for row in response.json()["decoded"]] == pytest.approx([-5.12, 0.0, 5.12])


def test_a_bad_x0_or_kind_option_gets_422_and_creates_nothing(api):
    for body, fragment in [
        ({"cmaes": {"x0": [0.5, 0.5, 7.0]}}, "cmaes.x0[2]"),
        ({"kind_options": {"dimension": 0}}, "kind_options.dimension"),
        ({"kind_options": {"function": "ackley"}}, "kind_options.function"),
        ({"kind_options": {"dimensions": 3}}, "unknown kind_options"),
        ({"optimizer": "bitstring-ga", "cmaes": {}}, 'cmaes: unknown field for optimizer bitstring-ga; cmaes settings go with \\"optimizer\\": \\"cmaes\\"'),
    ]:
        config = {"optimizer": "cmaes", "robot_kind": KIND, "kind_options": OPTIONS, **body}
        response = api.client.post("/api/v1/runs", json=config, headers=api.operator)
        assert response.status_code == 422 and fragment in response.text, response.text
    response = api.client.post("/api/v1/runs", json={"optimizer": "bitstring-ga", "robot_kind": KIND}, headers=api.operator)
    assert response.status_code == 422 and "searches bits genomes, not real-vector" in response.text
    assert api.sql("select count(*) from runs") == [(0,)]


def test_kinds_are_listed_with_genome_space_direction_and_columns(api):
    kinds = {k["name"]: k for k in api.client.get("/api/v1/kinds", headers=api.operator).json()}
    assert kinds["rcx-wallfollower"]["genome"] == {"representation": "bits", "bits": 64} and kinds["rcx-wallfollower"]["direction"] == "maximize"
    assert kinds["function-nd"]["genome"]["dimension"] == 10 and kinds["function-nd"]["direction"] == "minimize"
    seven = api.client.get("/api/v1/kinds/function-nd", params={"kind_options": '{"dimension": 7}'}, headers=api.operator).json()
    assert seven["genome"]["dimension"] == 7
    assert np.isfinite(seven["fitness_max"])


def test_a_cmaes_run_with_the_lwr_surrogate_predicts_part_of_each_batch_and_completes(api):
    token = api.register_robot("f1", KIND)
    run = cmaes_run(
        api,
        cmaes={"popsize": 8, "max_generations": 6},
        surrogate={"enabled": True, "real_per_generation": 3, "full_real_every": 3, "warmup_samples": 8},
    )
    trials = drain(api, token)
    shown = api.run(run["id"])
    assert shown["state"] == "completed" and shown["individuals_bred"] == 48
    # generations 0 and 3 in full (8 each), the other four: 3 real, 5 predicted
    assert trials == 2 * 8 + 4 * 3 and shown["surrogate"]["predicted_individuals"] == 4 * 5
    measured = {f for (f,) in api.sql("select fitness from trials where state = 'done'")}
    assert shown["best"]["fitness"] in measured, "a predicted fitness was reported as the best"


def test_an_optimizer_that_fails_mid_run_ends_the_run_as_failed_and_keeps_the_result(api, monkeypatch):
    token = api.register_robot("f1", KIND)
    run = cmaes_run(api)
    for _ in range(4):
        lease = api.lease_ok(token)
        api.result(token, lease["lease_id"], 1.0)

    def diverged(self, results):
        raise AssertionError("pycma: covariance matrix is not positive definite")

    monkeypatch.setattr(CMAES, "tell", diverged)
    last = api.lease_ok(token)
    response = api.result(token, last["lease_id"], 2.0)
    assert response.status_code == 200, "the robot's measurement was refused because the optimizer failed"
    shown = api.run(run["id"])
    assert shown["state"] == "failed" and "AssertionError: pycma: covariance" in shown["end_reason"]
    assert api.sql("select count(*) from trials where state = 'done'") == [(5,)]
    assert api.sql("select count(*) from individuals where told = ?", True) == [(0,)]


@pytest.mark.parametrize(
    "body, fragment",
    [
        ({"cmaes": {"sigma0": 1e308}}, "cmaes.sigma0: Input should be less than or equal to 1000"),
        ({"cmaes": {"sigma0": 1e-320}}, "cmaes.sigma0: Input should be greater than or equal to 0.000000000001"),
        ({"kind_options": {"function": ["sphere"], "dimension": 3}}, "kind_options.function"),
        ({"kind_options": {"dimension": 1}}, "at least 2 coordinates"),
        ({"kind_options": {"dimension": 1000}}, "kind_options.dimension"),
    ],
)
def test_configs_that_would_break_cmaes_later_are_refused_up_front(api, body, fragment):
    config = {"optimizer": "cmaes", "robot_kind": KIND, "kind_options": OPTIONS, **body}
    response = api.client.post("/api/v1/runs", json=config, headers=api.operator)
    assert response.status_code == 422 and fragment in response.text, response.text


def test_odd_kind_queries_and_genomes_get_422_not_500(api):
    for params in ({"kind_options": "[" * 5000}, {"kind_options": '{"function": ["a"]}'}, {"kind_options": "x" * 20000}):
        assert api.client.get("/api/v1/kinds/function-nd", params=params, headers=api.operator).status_code == 422
    response = api.client.post(
        "/api/v1/kinds/function-nd/decode", content='{"genome": [1' + "0" * 400 + '], "kind_options": {"dimension": 1}}',
        headers={**api.operator, "Content-Type": "application/json"},
    )
    assert response.status_code == 422 and response.json()["errors"][0]["loc"] == ["body", "genome", 0]
