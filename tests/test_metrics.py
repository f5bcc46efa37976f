"""Prometheus metrics at /metrics, on both stores: what a scrape says after a few leases, results, a failure and an expiry."""

from __future__ import annotations

import pytest
from prometheus_client.parser import text_string_to_metric_families

from conftest import STORES

pytestmark = pytest.mark.parametrize("store", STORES, indirect=True)


def scrape(api) -> dict[tuple[str, tuple], float]:
    response = api.client.get("/metrics")
    assert response.status_code == 200 and response.headers["content-type"].startswith("text/plain")
    return {(s.name, tuple(sorted(s.labels.items()))): s.value for family in text_string_to_metric_families(response.text) for s in family.samples}


def test_metrics_count_the_queue_leases_results_failures_expiries_and_latency(api):
    token = api.register_robot("r1")
    api.create_run(ga={"population_size": 4, "generations": 2})
    before = scrape(api)
    assert before[("evohil_queue_depth", (("kind", "rcx-wallfollower"),))] == 4
    assert before[("evohil_leases_in_flight", ())] == 0

    done = api.lease_ok(token)
    api.clock.advance(7.0)
    assert api.result(token, done["lease_id"], 300.0).status_code == 200
    assert api.result(token, done["lease_id"], 300.0).status_code == 200  # a re-post is not a second trial
    failed = api.lease_ok(token)
    api.failure(token, failed["lease_id"], "battery low")
    api.lease_ok(token)  # left to expire
    api.clock.advance(31.0)
    api.reap()
    api.lease_ok(token)  # in flight now

    after = scrape(api)
    assert after[("evohil_leases_ended_total", (("outcome", "result"),))] == 1
    assert after[("evohil_leases_ended_total", (("outcome", "failure"),))] == 1
    assert after[("evohil_leases_ended_total", (("outcome", "expired"),))] == 1
    assert after[("evohil_leases_in_flight", ())] == 1
    assert after[("evohil_trial_duration_seconds_count", ())] == 1 and after[("evohil_trial_duration_seconds_sum", ())] == pytest.approx(7.0)
    route = (("method", "POST"), ("route", "/api/v1/leases/{lease_id}/result"), ("status", "2xx"))
    assert after[("evohil_request_duration_seconds_count", route)] == 2  # by the route's template, not the raw path
    routes = {dict(labels)["route"] for name, labels in after if name.startswith("evohil_request_duration")}
    assert not any(str(done["lease_id"]) in r.split("/")[-2:] or "battery" in r for r in routes)  # bounded labels: templates, never ids
    assert "/api/v1/leases/{lease_id}/failure" in routes
