"""A run's tables for people and scripts (issue 15): downloads, the event log, one robot's attempts, measured robot time, generation labels."""

from __future__ import annotations

import csv
import io
import json

import pytest

from conftest import STORES

pytestmark = pytest.mark.parametrize("store", STORES, indirect=True)


@pytest.fixture
def measured_run(api):
    """Two robots, one generation of 4: two results (one with raw data), a failure, an expiry; two results in generation 2."""
    a, b = api.register_robot("rcx-a"), api.register_robot("rcx-b")
    run = api.create_run(ga={"population_size": 4, "generations": 3})
    first = api.lease_ok(a)
    api.clock.advance(50)
    assert api.result(a, first["lease_id"], 412.0, raw={"wedged": False, "rotations": 412}).status_code == 200
    second = api.lease_ok(b)
    api.clock.advance(10)
    api.failure(b, second["lease_id"], "cable pulled")
    third = api.lease_ok(a)
    api.clock.advance(31)  # past the 30 s lease period with no heartbeat
    assert api.reap() == 1
    for token in (a, b, a, b, a):
        lease = api.lease(token)
        if lease.status_code == 204:
            break
        api.clock.advance(5)
        assert api.result(token, lease.json()["lease_id"], 100.0).status_code == 200
    return run["id"], (a, b), (first, second, third)


def test_a_run_shows_its_generation_for_people_and_the_robot_time_it_measured(api, measured_run):
    run_id, _, _ = measured_run
    run = api.run(run_id)
    assert run["generation"] in (0, 1)
    assert run["generation_label"] == f"generation {run['generation'] + 1} of 3"
    # 50 s + 10 s (the failure) + 31 s (the expiry, ended when reaped) + 5 s for each later result.
    later = run["real_trials"] - 1
    assert run["robot_seconds"] == pytest.approx(50 + 10 + 31 + 5 * later, abs=0.01)  # summed by the database


def test_the_event_log_lists_what_happened_in_order_a_page_at_a_time(api, measured_run):
    run_id, _, (first, second, third) = measured_run
    events = api.client.get(f"/api/v1/runs/{run_id}/events", headers=api.operator).json()
    names = [e["event"] for e in events]
    assert names[:2] == ["run-created", "batch-asked"], names
    ids = [e["id"] for e in events]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    by_lease = {(e["lease_id"], e["event"]) for e in events}
    assert {(first["lease_id"], "result"), (second["lease_id"], "robot-failure"), (third["lease_id"], "lease-expired")} <= by_lease, sorted(names)
    failure = next(e for e in events if e["event"] == "robot-failure")
    assert "cable pulled" in json.dumps(failure["detail"])
    page = api.client.get(f"/api/v1/runs/{run_id}/events?limit=2", headers=api.operator)
    assert [e["id"] for e in page.json()] == ids[:2] and 'rel="next"' in page.headers["link"]
    newest = api.client.get(f"/api/v1/runs/{run_id}/events?order=newest&limit=3", headers=api.operator)
    assert [e["id"] for e in newest.json()] == ids[::-1][:3]
    older = api.client.get(newest.headers["link"].split(">")[0].lstrip("<"), headers=api.operator).json()
    assert [e["id"] for e in older] == ids[::-1][3:6]
    assert api.client.get(f"/api/v1/runs/{run_id + 100}/events", headers=api.operator).status_code == 404
    assert api.client.get(f"/api/v1/runs/{run_id}/events?order=latest", headers=api.operator).status_code == 422


def test_one_robot_s_attempts_newest_first_over_runs_and_within_a_run(api, measured_run):
    run_id, (a, _), (first, second, third) = measured_run
    mine = api.client.get("/api/v1/robots/rcx-b/trials", headers=api.operator).json()
    assert mine and all(r["robot"] == "rcx-b" and r["run_id"] == run_id for r in mine)
    assert [r["lease_id"] for r in mine] == sorted((r["lease_id"] for r in mine), reverse=True)
    assert mine[-1]["lease_id"] == second["lease_id"] and mine[-1]["outcome"] == "failed"
    older = api.client.get("/api/v1/robots/rcx-a/trials?limit=1", headers=api.operator)
    assert 'rel="next"' in older.headers["link"]
    following = api.client.get(older.headers["link"].split(">")[0].lstrip("<"), headers=api.operator).json()
    assert following and following[0]["lease_id"] < older.json()[0]["lease_id"]
    in_run = api.client.get(f"/api/v1/runs/{run_id}/trials?robot=rcx-a", headers=api.operator).json()
    assert {r["robot"] for r in in_run} == {"rcx-a"} and in_run[0]["lease_id"] == first["lease_id"]
    latest = api.client.get(f"/api/v1/runs/{run_id}/trials?robot=rcx-a&order=newest", headers=api.operator).json()
    assert [r["lease_id"] for r in latest] == [r["lease_id"] for r in in_run][::-1]
    assert api.client.get("/api/v1/robots/nobody/trials", headers=api.operator).status_code == 404
    assert api.client.get("/api/v1/robots/rcx-a/trials", headers=api.bearer(a)).status_code == 403


def test_each_table_downloads_whole_as_csv_and_json(api, measured_run):
    run_id, _, (first, _, _) = measured_run
    for table, key in (("generations", "generation"), ("individuals", "id"), ("trials", "lease_id"), ("events", "id")):
        as_csv = api.client.get(f"/api/v1/runs/{run_id}/export/{table}", headers=api.operator)
        assert as_csv.status_code == 200, as_csv.text
        assert as_csv.headers["content-type"].startswith("text/csv")
        assert as_csv.headers["content-disposition"] == f'attachment; filename="run-{run_id}-{table}.csv"'
        rows = list(csv.DictReader(io.StringIO(as_csv.text)))
        as_json = api.client.get(f"/api/v1/runs/{run_id}/export/{table}?format=json", headers=api.operator)
        assert as_json.headers["content-disposition"].endswith('.json"')
        records = as_json.json()
        # The same rows in both, in the same order, whole (no page limit).
        assert [r[key] for r in rows] == [str(r[key]) for r in records] and records, table
    individuals = api.client.get(f"/api/v1/runs/{run_id}/export/individuals?format=json", headers=api.operator).json()
    assert len(individuals) == api.sql("select count(*) from individuals where run_id = ?", run_id)[0][0]
    rows = list(csv.DictReader(io.StringIO(api.client.get(f"/api/v1/runs/{run_id}/export/individuals", headers=api.operator).text)))
    assert "decoded" not in rows[0] and json.loads(rows[0]["parent_ids"]) == individuals[0]["parent_ids"]
    measured = next(r for r in rows if r["real_trials"] != "0")
    assert json.loads(measured["measured_by"])[0]["robot"] in ("rcx-a", "rcx-b")  # nested values are JSON in their cell
    # Raw measurements: trials in JSON only, with a clear refusal otherwise.
    raw = api.client.get(f"/api/v1/runs/{run_id}/export/trials?format=json&raw=true", headers=api.operator).json()
    assert next(r for r in raw if r["lease_id"] == first["lease_id"])["raw"]["rotations"] == 412
    refused = api.client.get(f"/api/v1/runs/{run_id}/export/trials?raw=true", headers=api.operator)
    assert refused.status_code == 422 and "only the trials table in JSON" in refused.text
    assert api.client.get(f"/api/v1/runs/{run_id}/export/robots", headers=api.operator).status_code == 422
    assert api.client.get(f"/api/v1/runs/{run_id}/export/trials", headers=api.bearer(api.register_robot("rcx-c"))).status_code == 403


def test_a_fitness_column_s_csv_header_names_the_run_s_unit(api, measured_run):
    """Issue 28: "fitness" in a spreadsheet said nothing of counts or metres.  The JSON keeps the plain names; a pure number keeps them in CSV too."""
    run_id, _, _ = measured_run

    def exported(run: int, table: str, fmt: str = "csv") -> str:
        return api.client.get(f"/api/v1/runs/{run}/export/{table}?format={fmt}", headers=api.operator).text

    headers = {table: next(csv.reader(io.StringIO(exported(run_id, table)))) for table in ("generations", "individuals", "trials", "events")}
    assert headers["generations"][:8] == ["generation", "individuals", "evaluated", "predicted", "pending", "max (counts)", "mean (counts)", "min (counts)"]
    assert headers["generations"][8:] == ["best (counts)", "real_trials", "attempts"]
    assert {"fitness (counts)", "fitness_source", "predicted_fitness (counts)", "predicted_error (counts)", "real_trials"} <= set(headers["individuals"])
    assert "fitness (counts)" in headers["trials"] and "fitness" not in headers["trials"] and "battery_start_v" in headers["trials"]
    assert headers["events"] == ["id", "at", "event", "trial_id", "lease_id", "detail"]
    # The values under a renamed header are the JSON's, whose names stay as they were.
    rows = list(csv.DictReader(io.StringIO(exported(run_id, "trials"))))
    records = json.loads(exported(run_id, "trials", "json"))
    assert [r["fitness (counts)"] for r in rows] == ["" if r["fitness"] is None else str(r["fitness"]) for r in records]
    assert "412.0" in [r["fitness (counts)"] for r in rows]
    # function-nd's fitness is a pure number: the plain names.
    plain = api.create_run(optimizer="cmaes", robot_kind="function-nd", kind_options={"dimension": 2})
    assert plain["fitness_unit"] == ""
    assert next(csv.reader(io.StringIO(exported(plain["id"], "generations"))))[5:9] == ["max", "mean", "min", "best"]
    assert "fitness" in next(csv.reader(io.StringIO(exported(plain["id"], "trials"))))
    # The same convention for every kind's unit.
    from robot_kinds import KINDS
    from server.service.export import FITNESS_COLUMNS, csv_header

    units = {name: kind.fitness_unit(kind.parse_options({})) for name, kind in KINDS.items()}
    assert (units["rcx-wallfollower"], units["biped-walk"], units["biped-balance"], units["function-nd"]) == ("counts", "m", "1/(rad s)", "")
    assert [csv_header("fitness", units[k]) for k in ("biped-walk", "biped-balance", "function-nd")] == ["fitness (m)", "fitness (1/(rad s))", "fitness"]
    assert csv_header("fitness_source", "m") == "fitness_source" and csv_header("real_trials", "m") == "real_trials"
    assert FITNESS_COLUMNS == {"fitness", "predicted_fitness", "predicted_error", "max", "mean", "min", "best"}


@pytest.mark.parametrize("optimizer", ["bitstring-ga", "cmaes", "steady-state"])
def test_a_run_s_config_as_the_server_filled_it_in_creates_the_same_run_again(api, optimizer):
    """The page's 'clone' puts a run's stored config in the new-run form; posted back, it must be accepted as it is."""
    kinds = {"bitstring-ga": "rcx-wallfollower", "cmaes": "function-nd", "steady-state": "biped-walk"}  # steady-state: FSM evolution
    created = api.client.post("/api/v1/runs", json={"name": "first", "robot_kind": kinds[optimizer], "optimizer": optimizer, "seed": 4}, headers=api.operator)
    assert created.status_code == 201, created.text
    config = {**created.json()["config"], "name": "first (copy)"}
    clone = api.client.post("/api/v1/runs", json=config, headers=api.operator)
    assert clone.status_code == 201, clone.text
    assert {**clone.json()["config"], "name": "first"} == created.json()["config"]


def test_a_csv_cell_that_a_spreadsheet_would_run_as_a_formula_is_quoted(api):
    token = api.register_robot("rcx-1")
    run = api.create_run(ga={"population_size": 2, "generations": 1})
    lease = api.client.post("/api/v1/leases", json={"backend": "rcx", "simulated": False, "firmware": "=HYPERLINK(\"http://x\")", "host": "@lab"}, headers=api.bearer(token)).json()
    api.failure(token, lease["lease_id"], "-cable pulled")
    rows = list(csv.DictReader(io.StringIO(api.client.get(f"/api/v1/runs/{run['id']}/export/trials", headers=api.operator).text)))
    assert (rows[0]["firmware"], rows[0]["daemon_host"]) == ("'=HYPERLINK(\"http://x\")", "'@lab")
    # JSON keeps the text as it was sent.
    records = api.client.get(f"/api/v1/runs/{run['id']}/export/trials?format=json", headers=api.operator).json()
    assert records[0]["firmware"] == "=HYPERLINK(\"http://x\")"


def test_a_generation_with_a_given_up_individual_is_settled(api):
    token = api.register_robot("rcx-1")
    run = api.create_run(ga={"population_size": 2, "generations": 3}, on_trial_failed="give_up", max_trial_attempts=1)
    first = api.lease_ok(token)
    api.failure(token, first["lease_id"], "cable pulled")
    second = api.lease_ok(token)
    assert api.result(token, second["lease_id"], 50.0).status_code == 200
    stats = api.client.get(f"/api/v1/runs/{run['id']}/generations", headers=api.operator).json()
    assert (stats[0]["evaluated"], stats[0]["pending"], stats[0]["individuals"]) == (1, 0, 2)
    assert len(stats) == 2 and stats[1]["pending"] == 2  # the run went on: generation 2 waits for its trials


def test_the_trials_table_names_each_trial_s_genome_and_gives_the_service_s_own_trials_no_place_in_a_generation(api):
    """Issue 28: the trials CSV had no genome column and showed a re-measurement's index as 1000001."""
    from test_run_lifecycle import drain

    token = api.register_robot("rcx-1")
    run = api.create_run(ga={"population_size": 4, "generations": 1}, seed=2)
    drain(api, token)
    assert api.client.post(f"/api/v1/runs/{run['id']}/remeasure", json={"trials": 2}, headers=api.operator).status_code == 201
    drain(api, token)
    rows = list(csv.DictReader(io.StringIO(api.client.get(f"/api/v1/runs/{run['id']}/export/trials", headers=api.operator).text)))
    searched = [r for r in rows if r["purpose"] == "search"]
    verified = [r for r in rows if r["purpose"] == "verify"]
    assert len(searched) == 4 and len(verified) == 2
    assert sorted(int(r["index"]) for r in searched) == [0, 1, 2, 3] and all(r["index"] == "" for r in verified)
    genomes = dict(api.sql("select id, genome from individuals where run_id = ?", run["id"]))
    assert all(r["genome"] == genomes[int(r["individual_id"])] for r in rows)
    records = api.client.get(f"/api/v1/runs/{run['id']}/trials", headers=api.operator).json()
    assert {r["index"] for r in records if r["purpose"] == "verify"} == {None}
