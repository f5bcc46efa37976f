"""Re-measurements the operator asks for (POST/DELETE /api/v1/runs/{id}/remeasure), on SQLite and on PostgreSQL.

They answer "is the reported best really the best?" with real trials: on top
of the budget, leased in any state but paused (a finished run included), and
pooled into the genome's estimate like every other real trial.
"""

from __future__ import annotations

import pytest

from conftest import STORES
from test_noise_runs import drain_noisy
from test_run_lifecycle import drain

pytestmark = pytest.mark.parametrize("store", STORES, indirect=True)


def remeasure(api, run_id: int, **body):
    return api.client.post(f"/api/v1/runs/{run_id}/remeasure", json=body, headers=api.operator)


def withdraw(api, run_id: int):
    return api.client.delete(f"/api/v1/runs/{run_id}/remeasure", headers=api.operator)


def finished_run(api, token: str) -> dict:
    """A run of one generation of 4, measured by the robot and completed."""
    run = api.create_run(ga={"population_size": 4, "generations": 1}, seed=2)
    drain(api, token)
    return run


def measure(api, token: str, trials: int, value: float | None = None) -> None:
    """The robot takes the next ``trials`` trials and measures each (its genome's ones, or ``value``)."""
    for _ in range(trials):
        lease = api.lease_ok(token)
        assert api.result(token, lease["lease_id"], float(lease["genome"].count("1")) if value is None else value).status_code == 200


def verify_rows(api, run_id: int) -> list[tuple]:
    return api.sql(
        "select t.state, i.genome, i.operator, i.status from trials t join individuals i on i.id = t.individual_id "
        "where t.run_id = ? and i.purpose = 'verify' order by t.id",
        run_id,
    )


def test_a_finished_runs_best_is_re_measured_and_its_estimate_pools_the_new_trials(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 6, "generations": 3}, seed=4, noise="estimate")
    drain_noisy(api, token)
    before = api.run(run["id"])
    assert before["state"] == "completed"
    best = before["best"]

    response = remeasure(api, run["id"], trials=4)
    assert response.status_code == 201, response.text
    order = response.json()
    assert order["genome"] == best["genome"] and order["individual_id"] == best["individual_id"]
    assert len(order["trial_ids"]) == 4 and order["nominal_robot_seconds"] == pytest.approx(4 * before["trial_seconds"])
    assert order["remeasurements"]["queued"] == 4
    # Four start poses of their own: distinct trial seeds, none shared with an earlier trial.
    seeds = api.sql("select trial_seed from trials where run_id = ? order by id", run["id"])
    assert len({s for (s,) in seeds}) == len(seeds)

    shown = api.run(run["id"])
    assert shown["state"] == "completed" and shown["end_reason"] == before["end_reason"]  # the run has ended and stays so
    assert shown["remeasurements"]["queued"] == 4

    for _ in range(4):
        lease = api.lease_ok(token)
        assert lease["genome"] == best["genome"] and lease["run_id"] == run["id"]
        # As good as its best trial every time: it stays the reported best, and its figures show the 4 new trials.
        assert api.result(token, lease["lease_id"], best["fitness"]).status_code == 200
    assert api.lease(token).status_code == 204

    after = api.run(run["id"])
    assert after["remeasurements"] == {"queued": 0, "leased": 0, "done": 4, "failed": 0, "cancelled": 0}
    assert after["state"] == "completed" and after["real_trials"] == before["real_trials"] + 4
    pooled = [f for (f,) in api.sql(
        "select t.fitness from trials t join individuals i on i.id = t.individual_id where t.run_id = ? and t.state = 'done' and i.genome = ?",
        run["id"], best["genome"],
    )]
    assert len(pooled) == best["trials"] + 4
    now = after["best"]
    assert now["genome"] == best["genome"] and now["trials"] == len(pooled) and now["mean"] == pytest.approx(sum(pooled) / len(pooled))
    assert len(now["measured_by"]) == len(pooled) and now["estimate"] > best["estimate"]
    events = [e["event"] for e in api.client.get(f"/api/v1/runs/{run['id']}/events?limit=500", headers=api.operator).json()]
    assert "remeasure-ordered" in events


def test_the_reported_best_follows_re_measurements_that_show_it_was_lucky(api):
    """A genome that scored high once but is worse on average loses the reported best once it is re-measured."""
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 6, "generations": 2}, seed=4, noise="estimate")
    drain(api, token)
    best = api.run(run["id"])["best"]
    assert remeasure(api, run["id"], trials=6).status_code == 201
    measure(api, token, 6, value=0.0)  # it was luck: zero every time now
    after = api.run(run["id"])
    assert after["best"]["genome"] != best["genome"] and after["best_basis"] == "estimate"
    # The genome re-measured is now worth less than the new best: its estimate pooled the zeros.
    zeros = [f for (f,) in api.sql(
        "select t.fitness from trials t join individuals i on i.id = t.individual_id where t.run_id = ? and t.state = 'done' and i.genome = ?",
        run["id"], best["genome"],
    )]
    assert zeros.count(0.0) == 6 and len(zeros) == best["trials"] + 6


def test_re_measurements_of_a_running_run_are_on_top_of_its_budget(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 6, "generations": 100}, seed=3, max_real_trials=25, noise="estimate")
    measure(api, token, 8)  # into the second generation, so that there is a best
    assert remeasure(api, run["id"], trials=3).status_code == 201
    total = drain(api, token)
    shown = api.run(run["id"])
    assert shown["state"] == "completed" and "real-trial budget: 24 of 25" in shown["end_reason"]  # the search spent all it would have
    assert shown["real_trials"] == 8 + total == 24 + 3 and shown["budget_used"] == 24
    assert shown["remeasurements"]["done"] == 3
    assert [r[0] for r in verify_rows(api, run["id"])] == ["done"] * 3


def test_a_paused_runs_re_measurements_wait_and_a_resumed_run_leases_them(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 4, "generations": 3}, seed=2)
    lease = api.lease_ok(token)
    assert api.result(token, lease["lease_id"], 3.0).status_code == 200
    assert api.client.post(f"/api/v1/runs/{run['id']}/pause", headers=api.operator).status_code == 200
    assert remeasure(api, run["id"], trials=2).status_code == 201
    assert api.lease(token).status_code == 204
    assert api.client.post(f"/api/v1/runs/{run['id']}/resume", headers=api.operator).status_code == 200
    drain(api, token)
    assert api.run(run["id"])["remeasurements"]["done"] == 2


def test_a_cancelled_run_can_still_be_re_measured_and_only_its_own_trials_are_aborted(api):
    token, other = api.register_robot("r1"), api.register_robot("r2")
    run = api.create_run(ga={"population_size": 4, "generations": 3}, seed=2)
    measure(api, token, 3)
    search = api.lease_ok(other)  # the generation's last trial, on a robot when the run is cancelled
    assert remeasure(api, run["id"], trials=1).status_code == 201
    asked_before_cancel = api.lease_ok(token)  # a re-measurement (queued behind the batch), on a robot when the run is cancelled
    assert asked_before_cancel["genome"] == api.run(run["id"])["best"]["genome"]
    assert api.client.post(f"/api/v1/runs/{run['id']}/cancel", headers=api.operator).status_code == 200
    assert api.heartbeat(other, search["lease_id"]).json()["abort"] is True
    assert api.heartbeat(token, asked_before_cancel["lease_id"]).json()["abort"] is False
    assert remeasure(api, run["id"], trials=1).status_code == 201
    asked_after = api.lease_ok(other)
    assert api.heartbeat(other, asked_after["lease_id"]).json()["abort"] is False
    for robot, lease in ((token, asked_before_cancel), (other, asked_after)):
        assert api.result(robot, lease["lease_id"], 2.0).status_code == 200
    shown = api.run(run["id"])
    assert shown["state"] == "cancelled" and shown["remeasurements"]["done"] == 2


def test_a_re_measurement_whose_lease_expires_after_the_run_ended_goes_back_to_the_queue(api):
    token, other = api.register_robot("r1"), api.register_robot("r2")
    run = finished_run(api, token)
    assert api.run(run["id"])["state"] == "completed"
    assert remeasure(api, run["id"], trials=1).status_code == 201
    silent = api.lease_ok(token)
    api.clock.advance(3600)
    assert api.reap() == 1
    assert api.run(run["id"])["remeasurements"]["queued"] == 1  # not cancelled as a finished run's trials are
    again = api.lease_ok(other)
    assert again["trial_id"] == silent["trial_id"] and again["attempt"] == 2
    assert api.result(other, again["lease_id"], 1.0).status_code == 200


def test_a_named_individual_is_re_measured(api):
    token = api.register_robot("r1")
    run = finished_run(api, token)
    individuals = api.client.get(f"/api/v1/runs/{run['id']}/generations/0/individuals", headers=api.operator).json()
    worst = min(individuals, key=lambda i: i["fitness"])
    order = remeasure(api, run["id"], trials=2, individual_id=worst["id"]).json()
    assert order["individual_id"] == worst["id"] and order["genome"] == worst["genome"]
    assert api.lease_ok(token)["genome"] == worst["genome"]
    rows = verify_rows(api, run["id"])
    assert [(r[1], r[2]) for r in rows] == [(worst["genome"], "operator-remeasure")] * 2


def test_withdrawing_cancels_the_queued_ones_and_lets_the_leased_one_finish(api):
    token = api.register_robot("r1")
    run = finished_run(api, token)
    assert remeasure(api, run["id"], trials=3).status_code == 201
    on_robot = api.lease_ok(token)
    response = withdraw(api, run["id"])
    assert response.status_code == 200, response.text
    assert response.json()["withdrawn"] == 2 and response.json()["remeasurements"] == {"queued": 0, "leased": 1, "done": 0, "failed": 0, "cancelled": 2}
    assert api.lease(api.register_robot("r2")).status_code == 204  # nothing queued for any robot
    assert api.result(token, on_robot["lease_id"], 2.0).status_code == 200
    again = withdraw(api, run["id"])
    assert again.status_code == 200 and again.json()["withdrawn"] == 0
    assert [r[3] for r in verify_rows(api, run["id"])] == ["evaluated", "given_up", "given_up"]


def test_a_running_runs_withdrawn_re_measurements_do_not_hold_it_up(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 4, "generations": 3}, seed=2)
    measure(api, token, 1, value=3.0)
    assert remeasure(api, run["id"], trials=2).status_code == 201
    assert withdraw(api, run["id"]).json()["withdrawn"] == 2
    assert drain(api, token) == 11
    assert api.run(run["id"])["state"] == "completed"


def test_bad_orders_are_refused_and_change_nothing(api):
    token = api.register_robot("r1")
    fresh = api.create_run(ga={"population_size": 4, "generations": 1}, seed=2)
    other = api.create_run(ga={"population_size": 4, "generations": 1}, seed=3)
    before = api.snapshot()
    no_best = remeasure(api, fresh["id"])
    assert no_best.status_code == 409 and "no measured best yet" in no_best.json()["detail"]
    assert api.snapshot() == before
    drain(api, token)
    before = api.snapshot()
    foreign = api.client.get(f"/api/v1/runs/{other['id']}/generations/0/individuals", headers=api.operator).json()[0]
    cases = [
        (remeasure(api, fresh["id"], individual_id=foreign["id"]), 404, f"individual {foreign['id']} is not in run {fresh['id']}"),
        (remeasure(api, 999, trials=1), 404, "run 999"),
        (remeasure(api, fresh["id"], trials=0), 422, "trials"),
        (remeasure(api, fresh["id"], trials=101), 422, "trials"),
        (remeasure(api, fresh["id"], trials="5"), 422, "trials"),
        (remeasure(api, fresh["id"], trials=True), 422, "trials"),
        (remeasure(api, fresh["id"], trails=5), 422, "did you mean"),
        (api.client.post(f"/api/v1/runs/{fresh['id']}/remeasure", json={}, headers=api.bearer(token)), 403, ""),
        (api.client.post(f"/api/v1/runs/{fresh['id']}/remeasure", json={}), 401, ""),
        (api.client.delete(f"/api/v1/runs/{fresh['id']}/remeasure", headers=api.bearer(token)), 403, ""),
        (api.client.delete(f"/api/v1/runs/{fresh['id']}/remeasure", headers=api.bearer("wrong")), 401, ""),
    ]
    for response, status, words in cases:
        assert response.status_code == status and words in response.text, (status, response.text)
    assert api.snapshot() == before


def test_no_more_than_200_re_measurements_wait_at_once(api):
    token = api.register_robot("r1")
    run = finished_run(api, token)
    assert remeasure(api, run["id"], trials=100).status_code == 201
    assert remeasure(api, run["id"], trials=100).status_code == 201
    refused = remeasure(api, run["id"], trials=1)
    assert refused.status_code == 409 and "200 re-measurements queued" in refused.json()["detail"] and "DELETE" in refused.json()["detail"]
    assert api.run(run["id"])["remeasurements"]["queued"] == 200


def test_a_cmaes_runs_best_is_re_measured(api):
    from test_cmaes_runs import KIND, cmaes_run
    from test_cmaes_runs import drain as drain_sphere

    token = api.register_robot("f1", kind=KIND)
    run = cmaes_run(api)
    drain_sphere(api, token)
    best = api.run(run["id"])["best"]
    order = remeasure(api, run["id"], trials=2).json()
    assert order["genome"] == best["genome"]
    lease = api.lease_ok(token)
    assert lease["genome"] == best["genome"]
    assert api.result(token, lease["lease_id"], best["fitness"]).status_code == 200  # measured again as it was: it stays the best
    after = api.run(run["id"])["best"]
    assert after["genome"] == best["genome"] and after["trials"] == best["trials"] + 1


def test_the_late_result_of_a_failed_re_measurement_counts_though_the_budget_is_spent(api):
    """The budget is the search's: a re-measurement's place is not in it, so its late result is not refused for it."""
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 4, "generations": 100}, seed=2, max_real_trials=8, max_trial_attempts=1, noise="estimate")
    drain(api, token)
    assert api.run(run["id"])["state"] == "completed" and api.run(run["id"])["real_trials"] == 8
    assert remeasure(api, run["id"], trials=1).status_code == 201
    lease = api.lease_ok(token)
    api.clock.advance(3600)
    assert api.reap() == 1  # its only attempt: the trial is failed, and nothing replaces it in a finished run
    assert api.run(run["id"])["remeasurements"]["failed"] == 1
    late = api.result(token, lease["lease_id"], 3.0)
    assert late.status_code == 200, late.text
    assert api.run(run["id"])["remeasurements"]["done"] == 1


def test_a_run_that_ends_by_its_own_rules_keeps_the_re_measurements_queued_in_it(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 4, "generations": 2}, seed=2)
    measure(api, token, 5)
    assert remeasure(api, run["id"], trials=2).status_code == 201  # behind the last generation's 3 trials
    measure(api, token, 3)
    shown = api.run(run["id"])
    assert shown["state"] == "completed" and shown["remeasurements"]["queued"] == 2
    assert drain(api, token) == 2
    assert api.run(run["id"])["remeasurements"]["done"] == 2


def test_a_paused_run_whose_last_trial_ends_it_keeps_its_re_measurements(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 4, "generations": 1}, seed=2)
    measure(api, token, 3, value=2.0)
    last = api.lease_ok(token)
    assert api.client.post(f"/api/v1/runs/{run['id']}/pause", headers=api.operator).status_code == 200
    assert remeasure(api, run["id"], trials=1).status_code == 201
    assert api.result(token, last["lease_id"], 2.0).status_code == 200  # the paused run completes with it
    assert api.run(run["id"])["state"] == "completed"
    assert drain(api, token) == 1


def test_a_cancel_gives_up_the_queued_re_measurements_too(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 4, "generations": 2}, seed=2)
    measure(api, token, 1, value=2.0)
    assert remeasure(api, run["id"], trials=2).status_code == 201
    assert api.client.post(f"/api/v1/runs/{run['id']}/cancel", headers=api.operator).status_code == 200
    assert api.run(run["id"])["remeasurements"]["cancelled"] == 2
    assert [r[3] for r in verify_rows(api, run["id"])] == ["given_up", "given_up"]
    assert api.lease(token).status_code == 204


def test_a_raced_runs_reported_best_follows_re_measurements_after_the_finale(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 6, "generations": 100}, seed=4, max_real_trials=40, noise="race")
    while api.run(run["id"])["race"] is None:
        measure(api, token, 1, value=1.0)
    # During the finale its survivors are measured alike: no trials of one of them on top.
    before = api.snapshot()
    racing = remeasure(api, run["id"], trials=2)
    assert racing.status_code == 409 and "racing finale" in racing.json()["detail"]
    assert api.snapshot() == before
    drain_noisy(api, token)
    before = api.run(run["id"])
    assert before["best_basis"] == "race" and before["race"]["phase"] == "decided"
    assert remeasure(api, run["id"], trials=10).status_code == 201
    measure(api, token, 10, value=0.0)
    after = api.run(run["id"])
    assert after["best_basis"] == "estimate" and after["best"]["genome"] == after["best_estimate"]["genome"] != before["best"]["genome"]


def test_a_lucky_re_measurement_names_the_genomes_own_individual_not_the_re_measurement(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 4, "generations": 2}, seed=2)  # noise off: the luckiest single trial is reported
    drain(api, token)
    best = api.run(run["id"])["best"]
    assert remeasure(api, run["id"], trials=1).status_code == 201
    lease = api.lease_ok(token)
    assert api.result(token, lease["lease_id"], best["fitness"] + 10).status_code == 200
    after = api.run(run["id"])["best"]
    assert after["fitness"] == best["fitness"] + 10 and after["genome"] == best["genome"]
    assert (after["individual_id"], after["generation"]) == (best["individual_id"], best["generation"])


def test_withdrawing_keeps_a_re_measurement_whose_robot_may_still_post_it(api):
    token = api.register_robot("r1")
    run = finished_run(api, token)
    assert remeasure(api, run["id"], trials=1).status_code == 201
    lease = api.lease_ok(token)
    api.clock.advance(3600)
    assert api.reap() == 1  # back in the queue, for a second attempt
    assert withdraw(api, run["id"]).json()["withdrawn"] == 0
    late = api.result(token, lease["lease_id"], 2.0)
    assert late.status_code == 200 and late.json()["late"] is True


def test_re_measurements_do_not_call_for_reference_trials_the_budget_pays_for(api):
    from test_noise_calibration import HAND_DESIGNED_GENOME

    token = api.register_robot("r1")
    noise = {"reference_genome": HAND_DESIGNED_GENOME, "calibrate_every": 3}
    run = api.create_run(ga={"population_size": 4, "generations": 100}, seed=2, max_real_trials=60, noise=noise)

    def references() -> int:
        return api.sql("select count(*) from trials t join individuals i on i.id = t.individual_id where t.run_id = ? and i.purpose = 'reference'", run["id"])[0][0]

    def measure_one(lease) -> None:
        api.clock.advance(60)  # a robot's trials since its last reference are counted by their end times
        assert api.result(token, lease["lease_id"], float(lease["genome"].count("1"))).status_code == 200

    for _ in range(6):
        measure_one(api.lease_ok(token))
    asked = references()
    assert remeasure(api, run["id"], trials=9).status_code == 201
    verify_done = 0
    while verify_done < 9:
        lease = api.lease_ok(token)
        purpose = api.sql("select i.purpose from trials t join individuals i on i.id = t.individual_id where t.id = ?", lease["trial_id"])[0][0]
        verify_done += purpose == "verify"
        measure_one(lease)
    search_since = api.sql(
        "select count(*) from trials t join individuals i on i.id = t.individual_id where t.run_id = ? and t.state = 'done' and i.purpose = 'search'", run["id"]
    )[0][0] - 6
    # One reference per 3 of the robot's budgeted trials, whatever the 9 re-measurements in between.
    assert references() - asked <= search_since // 3 + 1


def purpose_of(api, trial_id: int) -> str:
    return api.sql("select i.purpose from trials t join individuals i on i.id = t.individual_id where t.id = ?", trial_id)[0][0]


def test_re_measurements_still_queued_when_a_racing_finale_starts_are_given_up(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 6, "generations": 100}, seed=4, max_real_trials=40, noise="race")
    measure(api, token, 8, value=1.0)
    while True:  # ask with every result, so that some are queued the moment the finale starts
        lease = api.lease_ok(token)
        assert remeasure(api, run["id"], trials=3).status_code == 201
        assert api.result(token, lease["lease_id"], 1.0).status_code == 200
        if api.run(run["id"])["race"] is not None:
            break
        withdraw(api, run["id"])
    assert api.run(run["id"])["remeasurements"]["queued"] == 0
    events = api.client.get(f"/api/v1/runs/{run['id']}/events?order=newest&limit=50", headers=api.operator).json()
    assert any(e["event"] == "remeasure-given-up" and e["detail"]["trials"] == 3 for e in events)
    while (response := api.lease(token)).status_code == 200:
        lease = response.json()
        assert purpose_of(api, lease["trial_id"]) != "verify"  # none is measured while the finale runs
        assert api.result(token, lease["lease_id"], 1.0).status_code == 200
    assert api.run(run["id"])["race"]["phase"] == "decided"


def test_a_raced_run_that_reports_single_trials_reports_by_the_estimate_once_re_measured(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 6, "generations": 100}, seed=4, max_real_trials=40, noise={"report": "single-trial", "race_fraction": 0.3})
    drain_noisy(api, token)
    assert api.run(run["id"])["best_basis"] == "race"
    assert remeasure(api, run["id"], trials=1).status_code == 201
    measure(api, token, 1, value=0.0)
    after = api.run(run["id"])
    assert after["best_basis"] == "estimate" and after["best"]["genome"] == after["best_estimate"]["genome"]


def test_a_predicted_individual_re_measured_to_the_top_is_named_by_its_own_id(api):
    token = api.register_robot("r1")
    surrogate = {"enabled": True, "real_per_generation": 2, "full_real_every": 3, "warmup_samples": 6}
    run = api.create_run(ga={"population_size": 6, "generations": 3}, seed=2, surrogate=surrogate)
    drain(api, token)
    unmeasured = [
        (i, g) for i, g in api.sql("select id, genome from individuals where run_id = ? and fitness_source = 'predicted' order by id", run["id"])
        if not api.sql("select count(*) from trials t join individuals i on i.id = t.individual_id where i.run_id = ? and i.genome = ? and t.state = 'done'", run["id"], g)[0][0]
    ]
    predicted_id, genome = unmeasured[0]
    assert remeasure(api, run["id"], trials=1, individual_id=predicted_id).status_code == 201
    measure(api, token, 1, value=1000.0)  # the best single trial of the run by far
    best = api.run(run["id"])["best"]
    first = api.sql("select min(id) from individuals where run_id = ? and genome = ? and purpose = 'search'", run["id"], genome)[0][0]
    assert best["genome"] == genome and best["individual_id"] == first and best["fitness"] == 1000.0


def test_a_re_measurement_whose_robot_reported_a_failure_can_be_withdrawn(api):
    token = api.register_robot("r1")
    run = finished_run(api, token)
    assert remeasure(api, run["id"], trials=1).status_code == 201
    lease = api.lease_ok(token)
    assert api.failure(token, lease["lease_id"], "battery low").status_code == 200
    assert api.run(run["id"])["remeasurements"]["queued"] == 1  # back in the queue for its second attempt
    assert withdraw(api, run["id"]).json()["withdrawn"] == 1
    assert api.lease(token).status_code == 204


def test_a_cancelled_runs_re_measurement_whose_lease_expires_is_given_up_not_queued_again(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 4, "generations": 3}, seed=3)
    measure(api, token, 4)
    assert remeasure(api, run["id"], trials=1).status_code == 201  # queued behind the second generation
    measure(api, token, 4)
    on_robot = api.lease_ok(token)
    assert purpose_of(api, on_robot["trial_id"]) == "verify"
    assert api.client.post(f"/api/v1/runs/{run['id']}/cancel", headers=api.operator).status_code == 200
    assert api.heartbeat(token, on_robot["lease_id"]).json()["abort"] is False
    api.clock.advance(3600)
    assert api.reap() == 1
    assert api.run(run["id"])["remeasurements"] == {"queued": 0, "leased": 0, "done": 0, "failed": 0, "cancelled": 1}
    assert [r[3] for r in verify_rows(api, run["id"])] == ["given_up"]
    assert api.lease(token).status_code == 204


def test_a_robots_first_result_being_a_re_measurement_calls_for_no_reference(api):
    from test_noise_calibration import HAND_DESIGNED_GENOME

    first, second = api.register_robot("r1"), api.register_robot("r2")
    noise = {"reference_genome": HAND_DESIGNED_GENOME, "calibrate_every": 3}
    run = api.create_run(ga={"population_size": 4, "generations": 100}, seed=2, max_real_trials=60, noise=noise)
    measure(api, first, 1)
    measure(api, first, 1)  # its reference, pinned to it and leased first
    assert remeasure(api, run["id"], trials=1).status_code == 201
    while True:
        lease = api.lease_ok(second)
        if purpose_of(api, lease["trial_id"]) == "verify":
            break
        api.failure(second, lease["lease_id"], "not this one")  # back in the queue, for the other robot
    assert api.result(second, lease["lease_id"], 2.0).status_code == 200
    pinned = api.sql("select count(*) from trials t join robots r on r.id = t.pinned_robot_id where t.run_id = ? and r.name = 'r2'", run["id"])[0][0]
    assert pinned == 0


def test_the_trials_listing_and_its_export_say_which_attempts_were_re_measurements(api):
    token = api.register_robot("r1")
    run = finished_run(api, token)
    assert remeasure(api, run["id"], trials=2).status_code == 201
    drain(api, token)
    listed = api.client.get(f"/api/v1/runs/{run['id']}/trials", headers=api.operator).json()
    assert [r["purpose"] for r in listed] == ["search"] * 4 + ["verify"] * 2
    csv_text = api.client.get(f"/api/v1/runs/{run['id']}/export/trials?format=csv", headers=api.operator).text
    header, *rows = csv_text.strip().splitlines()
    column = header.split(",").index("purpose")
    assert [row.split(",")[column] for row in rows] == ["search"] * 4 + ["verify"] * 2
