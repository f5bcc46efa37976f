"""Runs end to end through the API with a stand-in fitness: breeding, ending, restarting; on SQLite and on PostgreSQL."""

from __future__ import annotations

import time

import pytest
from fastapi.testclient import TestClient

from conftest import STORES
from server.app import create_app

pytestmark = pytest.mark.parametrize("store", STORES, indirect=True)


def ones(genome: str) -> float:
    return float(genome.count("1"))


def drain(api, token: str, fitness=ones, limit: int = 10_000) -> int:
    """Play a perfect robot until the queue is empty; returns trials run."""
    for n in range(limit):
        response = api.lease(token)
        if response.status_code == 204:
            return n
        lease = response.json()
        assert api.result(token, lease["lease_id"], fitness(lease["genome"])).status_code == 200
    raise AssertionError("queue never drained")


def test_run_breeds_each_generation_and_completes_at_the_limit(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 6, "generations": 4}, seed=3)
    assert drain(api, token) == 24
    shown = api.run(run["id"])
    assert shown["state"] == "completed" and "generation limit" in shown["end_reason"]
    assert shown["real_trials"] == 24 and shown["individuals_bred"] == 24
    stats = api.client.get(f"/api/v1/runs/{run['id']}/generations", headers=api.operator).json()
    assert [g["generation"] for g in stats] == [0, 1, 2, 3]
    assert all(g["real_trials"] == g["attempts"] == 6 for g in stats)
    assert shown["best"]["fitness"] == max(g["max"] for g in stats)
    # every bred individual names parents from the previous generation
    rows = api.sql(
        "select c.generation, p.generation from individuals c join individuals p on p.id in (c.parent_a_id, c.parent_b_id)"
    )
    assert rows and all(child == parent + 1 for child, parent in rows)


def test_individuals_endpoint_decodes_genomes(api):
    token = api.register_robot("r1")
    run = api.create_run()
    drain(api, token)
    individuals = api.client.get(f"/api/v1/runs/{run['id']}/generations/1/individuals", headers=api.operator).json()
    assert len(individuals) == 4
    first = individuals[0]
    assert first["fitness_source"] == "real" and first["real_trials"] == 1 and first["parent_ids"]
    assert len(first["decoded"]) == 9 and first["decoded"][0]["label"] == "no contact"


def test_run_ends_early_at_the_target_fitness(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 4, "generations": 50}, target_fitness=10.0)
    drain(api, token)
    shown = api.run(run["id"])
    assert shown["state"] == "completed" and "target fitness" in shown["end_reason"]
    assert shown["generation"] == 0


def test_bad_run_configs_get_422_with_a_clear_message(api):
    for config, fragment in [
        ({"robot_kind": "toaster"}, "unknown robot kind"),
        ({"ga": {"population_size": 1}}, "ga.population_size: input should be greater than or equal to 2"),
        ({"ga": {"population_size": 20000}}, "ga.population_size: input should be less than or equal to 10000"),
        ({"ga": {"population_size": "12"}}, "ga.population_size: input should be a valid integer"),
        ({"surrogate": {"tau_target": False}}, "surrogate.tau_target: input should be a valid number"),
        ({"surrogate": {"warmup_samples": 10**9}}, "surrogate.warmup_samples: input should be less than or equal to 100000"),
        ({"trial_seconds": 5e-324}, "trial_seconds: input should be greater than or equal to 0.1"),
        ({"robot_kind": "asguard-gait", "optimizer": "cmaes", "trial_seconds": 0.2}, "trial_seconds must be in [0.5, 65.535] for robot kind asguard-gait"),
        ({"max_requeues": 2.0}, "max_requeues: input should be a valid integer"),
        ({"ga": {"elitism": 10}}, "elitism must be in [0, population_size)"),
        ({"optimizer": "simulated-annealing"}, "optimizer must be one of: bitstring-ga, cmaes"),
        ({"optimizer": "cmaes"}, "cannot run robot kind rcx-wallfollower"),
        ({"populaton": 10}, "populaton: unknown field; did you mean 'ga.population_size'?"),
        ({"target_fitness": float("inf")}, "finite"),
    ]:
        response = api.client.post("/api/v1/runs", json=config, headers=api.operator) if "target_fitness" not in config else api.client.post(
            "/api/v1/runs", content='{"target_fitness": Infinity}', headers={**api.operator, "Content-Type": "application/json"}
        )
        assert response.status_code == 422, config
        assert fragment in response.text.lower(), response.text
    assert api.sql("select count(*) from runs") == [(0,)]


def test_unknown_run_is_404(api):
    assert api.client.get("/api/v1/runs/77", headers=api.operator).status_code == 404


def test_a_restarted_server_continues_the_same_search(settings, clock, tmp_path):
    """Kill the app mid-run, start a new one on the same database: same genomes as an uninterrupted run."""
    from conftest import Api, store_location

    def genomes(api):
        return api.sql("select generation, index_in_generation, genome from individuals order by id")

    # interrupted: two generations, then a new app instance finishes
    with TestClient(create_app(settings, clock=clock)) as client:
        api = Api(client, store_location(settings.database_url), clock)
        token = api.register_robot("r1")
        run = api.create_run(ga={"population_size": 5, "generations": 4}, seed=9)
        for _ in range(10):
            lease = api.lease_ok(token)
            api.result(token, lease["lease_id"], ones(lease["genome"]))
    with TestClient(create_app(settings, clock=clock)) as client:
        api = Api(client, store_location(settings.database_url), clock)
        assert drain(api, token) == 10
        assert api.run(run["id"])["state"] == "completed"
        interrupted = genomes(api)

    # uninterrupted, in a SQLite file whichever store the interrupted run used: a seed breeds the same genomes on both
    other = settings.model_copy(update={"database_url": f"sqlite:///{tmp_path / 'other.db'}"})
    with TestClient(create_app(other, clock=clock)) as client:
        api = Api(client, tmp_path / "other.db", clock)
        token = api.register_robot("r1")
        api.create_run(ga={"population_size": 5, "generations": 4}, seed=9)
        drain(api, token)
        assert genomes(api) == interrupted


def test_a_run_stored_before_a_limit_was_tightened_still_loads(settings, clock):
    """Review of issue 12: the upper limits it added were checked again whenever a stored run was read, so a run an
    older server had stored (warmup_samples 200,000, a CMA-ES tolfun of 1e13) made GET /runs and its results 500."""
    import json

    from conftest import Api, store_location

    with TestClient(create_app(settings, clock=clock)) as client:
        api = Api(client, store_location(settings.database_url), clock)
        rcx, function = api.register_robot("r1"), api.register_robot("f1", kind="function-nd")
        ga = api.create_run(ga={"population_size": 4, "generations": 3}, surrogate={"enabled": True, "warmup_samples": 20})
        es = api.create_run(optimizer="cmaes", robot_kind="function-nd", kind_options={"dimension": 3})

        def stored(run_id: int, column: str) -> dict:
            value = api.sql(f"select {column} from runs where id = ?", run_id)[0][0]
            return value if isinstance(value, dict) else json.loads(value)

        def store(run_id: int, column: str, value: dict) -> None:
            placeholder = "?::json" if api.store == "postgresql" else "?"
            api.sql(f"update runs set {column} = {placeholder} where id = ?", json.dumps(value), run_id)

        # As an older server stored them: values the API now refuses.
        config = stored(ga["id"], "config")
        config["surrogate"]["warmup_samples"] = 200_000
        store(ga["id"], "config", config)
        config, state = stored(es["id"], "config"), stored(es["id"], "optimizer_state")
        config["cmaes"]["tolfun"] = state["settings"]["tolfun"] = 1e13
        store(es["id"], "config", config)
        store(es["id"], "optimizer_state", state)
    with TestClient(create_app(settings, clock=clock)) as client:  # a new server: nothing cached
        api = Api(client, store_location(settings.database_url), clock)
        assert [r["state"] for r in api.client.get("/api/v1/runs", headers=api.operator).json()] == ["running", "running"]
        for token in (rcx, function):
            lease = api.lease_ok(token)
            assert api.result(token, lease["lease_id"], 1.0).status_code == 200
        assert api.run(es["id"])["config"]["cmaes"]["tolfun"] == 1e13
        # A new run with such a value is still refused.
        assert api.client.post("/api/v1/runs", json={"surrogate": {"warmup_samples": 200_000}}, headers=api.operator).status_code == 422


def test_openapi_documents_every_endpoint(api):
    spec = api.client.get("/openapi.json").json()
    paths = set(spec["paths"])
    assert {
        "/api/v1/runs", "/api/v1/runs/{run_id}", "/api/v1/runs/{run_id}/generations",
        "/api/v1/runs/{run_id}/generations/{generation}/individuals", "/api/v1/runs/{run_id}/pause",
        "/api/v1/runs/{run_id}/resume", "/api/v1/runs/{run_id}/cancel", "/api/v1/runs/{run_id}/in-flight",
        "/api/v1/robots", "/api/v1/leases",
        "/api/v1/leases/{lease_id}/heartbeat", "/api/v1/leases/{lease_id}/result", "/api/v1/leases/{lease_id}/failure",
        "/api/v1/kinds", "/api/v1/kinds/{name}", "/api/v1/kinds/{name}/decode",
        "/api/v1/runs/{run_id}/fsm-structure", "/api/v1/runs/{run_id}/replay",
    } <= paths
    assert "HTTPBearer" in spec["components"]["securitySchemes"]
    # The run config is one schema per optimizer, keyed on "optimizer", each with its settings documented.
    body = spec["paths"]["/api/v1/runs"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    variants = {ref["$ref"].rsplit("/", 1)[-1] for ref in body.get("oneOf", body.get("anyOf", []))}
    assert variants == {"BitstringGaRunConfig", "CmaesRunConfig", "GpBoRunConfig", "SteadyStateRunConfig"}, body
    schemas = spec["components"]["schemas"]
    assert schemas["GAConfig"]["properties"]["mutation_probability"]["description"] == "chance that a bit flips, per bit"
    assert "sigma0" in schemas["CMAESConfig"]["properties"] and schemas["CmaesRunConfig"]["properties"]["optimizer"]["const"] == "cmaes"
    assert schemas["SteadyStateConfig"]["properties"]["crossover_probability"]["default"] == 0.1
    assert "expected improvement" in schemas["GPBOConfig"]["properties"]["exploration"]["description"]
    assert set(schemas["FsmStateView"]["properties"]) == {"number", "reachable", "variables", "transitions"}
    assert {"variable_meaning", "unit"} <= set(schemas["FsmTransitionView"]["properties"])
    assert {"variable_units", "condition_legend"} <= set(schemas["FsmView"]["properties"])
    assert api.client.get("/docs").status_code == 200


def test_the_migration_builds_exactly_the_models_schema(database_url, store):
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext
    from sqlalchemy import create_engine

    from server.store.migrate import upgrade
    from server.store.models import Base

    upgrade(database_url)
    engine = create_engine(database_url)
    try:
        with engine.connect() as connection:
            assert compare_metadata(MigrationContext.configure(connection), Base.metadata) == []
            if store == "sqlite":  # WAL is what lets dashboards read beside a writer; PostgreSQL has no such mode
                assert connection.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
    finally:
        engine.dispose()


def test_in_flight_shows_what_each_robot_holds_and_its_last_progress(api):
    alpha, beta = api.register_robot("alpha"), api.register_robot("beta")
    run = api.create_run(ga={"population_size": 4, "generations": 2}, seed=3)
    other = api.create_run(ga={"population_size": 4, "generations": 2}, seed=4)
    url = f"/api/v1/runs/{run['id']}/in-flight"
    assert api.client.get(url, headers=api.operator).json() == []

    first = api.lease_ok(alpha)
    second = api.lease_ok(beta)
    assert {first["run_id"], second["run_id"]} <= {run["id"], other["id"]}
    api.clock.advance(3)
    assert api.heartbeat(alpha, first["lease_id"], {"elapsed_s": 12.5, "rotation_count": 40}).status_code == 200
    assert api.heartbeat(beta, second["lease_id"], {"elapsed_s": "soon"}).status_code == 200

    def shown(run_id: int) -> dict[str, dict]:
        response = api.client.get(f"/api/v1/runs/{run_id}/in-flight", headers=api.operator)
        assert response.status_code == 200, response.text
        return {t["robot"]: t for t in response.json()}

    both = {**shown(run["id"]), **shown(other["id"])}
    assert set(both) == {"alpha", "beta"}
    held = both["alpha"]
    assert (held["lease_id"], held["trial_id"], held["attempt"]) == (first["lease_id"], first["trial_id"], 1)
    assert held["elapsed_s"] == 12.5 and held["progress"] == {"elapsed_s": 12.5, "rotation_count": 40}
    assert held["trial_seconds"] == 50.0 and held["generation"] == 0 and held["last_heartbeat_at"] is not None
    assert both["beta"]["elapsed_s"] is None, "a progress value that is not a number is shown, not trusted as time"

    assert api.result(alpha, first["lease_id"], 321).status_code == 200
    assert "alpha" not in {**shown(run["id"]), **shown(other["id"])}, "a finished trial leaves the list"

    assert api.client.get("/api/v1/runs/999/in-flight", headers=api.operator).status_code == 404
    assert api.client.get(url).status_code == 401
    assert api.client.get(url, headers=api.bearer(alpha)).status_code == 403


def test_creating_a_big_run_stores_its_generation_in_a_bounded_number_of_statements(api):
    """Issue 12, finding 4: a 10,000-individual run held the write lock 4.3 s with one insert an individual and one a trial.

    Its generation is now stored with bulk inserts, a chunk a transaction: the
    statements grow with the chunks, not the individuals (timings are in
    bench/big_run_lease_latency.py).
    """
    from sqlalchemy import event

    engine = api.client.app.state.db.write_engine
    statements: list[str] = []
    listener = lambda _conn, _cursor, statement, *_rest: statements.append(statement)  # noqa: E731
    counts = {}
    for population in (20, 2000):
        statements.clear()
        event.listen(engine, "before_cursor_execute", listener)
        try:
            run = api.create_run(ga={"population_size": population, "generations": 2})
        finally:
            event.remove(engine, "before_cursor_execute", listener)
        counts[population] = len(statements)
        queued = api.sql("select count(*) from trials where run_id = ? and state = 'queued'", run["id"])[0][0]
        assert queued == population
        stored = api.sql("select count(*), min(number), max(number) from individuals where run_id = ?", run["id"])[0]
        assert tuple(stored) == (population, 0, population - 1)
    # A hundred times the population: a few statements more for each chunk's transaction
    # (batches.STORED_PER_TRANSACTION), not 2 x 1980 more statements.
    from server.service.batches import STORED_PER_TRANSACTION

    chunks = -(-2000 // STORED_PER_TRANSACTION)
    assert counts[2000] <= counts[20] + 20 * chunks, counts


def test_a_generations_individuals_come_a_page_at_a_time_with_a_link_to_the_next(api):
    """Issue 12, finding 4: a 10,000-individual generation was one 14.5 MB response; now pages of at most 1,000."""
    run = api.create_run(ga={"population_size": 7, "generations": 2})
    url, seen, pages = f"/api/v1/runs/{run['id']}/generations/0/individuals?limit=3", [], 0
    while url:
        response = api.client.get(url, headers=api.operator)
        assert response.status_code == 200, response.text
        seen += [individual["index"] for individual in response.json()]
        pages += 1
        url = response.links.get("next", {}).get("url")
    assert (seen, pages) == (list(range(7)), 3)
    everything = api.client.get(f"/api/v1/runs/{run['id']}/generations/0/individuals", headers=api.operator)
    assert [i["index"] for i in everything.json()] == seen and "link" not in everything.headers  # 7 fit the default page of 500
    for bad in ("limit=0", "limit=1001", "cursor=-1", "cursor=9223372036854775808"):
        assert api.client.get(f"/api/v1/runs/{run['id']}/generations/0/individuals?{bad}", headers=api.operator).status_code == 422, bad


def test_the_operator_client_follows_the_pages_of_a_big_generation(live_server):
    from evohil.operator_client import OperatorClient

    from conftest import OPERATOR_TOKEN

    client = OperatorClient(live_server.url, OPERATOR_TOKEN)
    try:
        run = client.create_run({"ga": {"population_size": 1203, "generations": 2}, "noise": "off"})
        deadline = time.monotonic() + 60
        while (shown := client.run(run["id"]))["storing"] is not None:  # stored a chunk a transaction, after the answer
            assert shown["storing"]["of"] == 1203 and time.monotonic() < deadline, shown["storing"]
            time.sleep(0.05)
        individuals = client.individuals(run["id"], 0)  # three pages of the default 500
    finally:
        client.close()
    assert [i["index"] for i in individuals] == list(range(1203))
