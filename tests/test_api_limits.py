"""Bad or oversized input gets a clear 4xx and changes nothing (findings of the hardening review, issue 12)."""

from __future__ import annotations

import json

import pytest

from conftest import STORES
from server.api.deps import STORE_ID_MAX

# Finding 2 was SQLite's; PostgreSQL's INTEGER ids overflowed at 2**31 (found by bench/api_fuzz.py).
pytestmark = pytest.mark.parametrize("store", STORES, indirect=True)


def test_elitism_not_below_population_size_is_422_not_500(api):
    response = api.client.post("/api/v1/runs", json={"ga": {"elitism": 10}}, headers=api.operator)
    assert response.status_code == 422 and "elitism must be in [0, population_size)" in response.text
    assert api.sql("select count(*) from runs") == [(0,)]


@pytest.mark.parametrize(
    "method, path",
    [
        ("get", "/api/v1/runs/9223372036854775808"),
        ("get", "/api/v1/runs/9223372036854775806"),
        ("get", "/api/v1/runs/2147483648"),
        ("get", "/api/v1/runs/1/generations/9223372036854775808/individuals"),
        ("get", "/api/v1/runs/1/generations/0/individuals?cursor=1000000000000000"),
        ("get", "/api/v1/runs/1/individuals/99999999999999999999"),
        ("post", "/api/v1/runs/9223372036854775808/pause"),
        ("post", "/api/v1/runs/2147483648/cancel"),
        ("get", "/api/v1/runs/0"),
    ],
)
def test_operator_path_ids_outside_the_store_range_are_422_not_500(api, method, path):
    response = getattr(api.client, method)(path, headers=api.operator)
    assert response.status_code == 422, response.text


def test_lease_ids_outside_the_store_range_are_422_not_500(api):
    token = api.register_robot("r1")
    before = api.snapshot()
    for path in ("/api/v1/leases/99999999999999999999/result", "/api/v1/leases/9223372036854775808/heartbeat", "/api/v1/leases/2147483648/failure"):
        body = {"fitness": 1.0, "raw": {}} if path.endswith("result") else {"reason": "x"} if path.endswith("failure") else {}
        response = api.client.post(path, json=body, headers=api.bearer(token))
        assert response.status_code == 422, response.text
    assert api.snapshot() == before
    assert api.client.get(f"/api/v1/runs/{STORE_ID_MAX}", headers=api.operator).status_code == 404
    assert api.client.post(f"/api/v1/leases/{STORE_ID_MAX}/heartbeat", json={}, headers=api.bearer(token)).status_code == 404


def nested(depth: int) -> dict:
    value: dict = {"x": 1}
    for _ in range(depth - 1):
        value = {"x": value}
    return value


def test_a_deeply_nested_progress_is_refused_and_the_in_flight_view_keeps_working(api):
    token = api.register_robot("r1")
    run = api.create_run()
    lease = api.lease_ok(token)
    response = api.heartbeat(token, lease["lease_id"], nested(300))
    assert response.status_code == 422 and "nested deeper" in response.text
    assert api.heartbeat(token, lease["lease_id"], {"elapsed_s": 3.0, "rotation_count": 17}).status_code == 200
    shown = api.client.get(f"/api/v1/runs/{run['id']}/in-flight", headers=api.operator)
    assert shown.status_code == 200 and shown.json()[0]["progress"] == {"elapsed_s": 3.0, "rotation_count": 17}


def test_progress_and_raw_refuse_nan_and_oversized_json(api):
    token = api.register_robot("r1")
    api.create_run()
    lease = api.lease_ok(token)
    before = api.snapshot()
    nan_progress = api.client.post(
        f"/api/v1/leases/{lease['lease_id']}/heartbeat", content='{"progress": {"elapsed_s": NaN}}',
        headers={**api.bearer(token), "Content-Type": "application/json"},
    )
    assert nan_progress.status_code == 422 and "NaN" in nan_progress.text
    assert api.heartbeat(token, lease["lease_id"], {"log": "x" * 5000}).status_code == 422
    assert api.result(token, lease["lease_id"], 1.0, {"trace": "x" * 70_000}).status_code == 422
    assert api.result(token, lease["lease_id"], 1.0, nested(20)).status_code == 422
    assert api.snapshot() == before


def test_a_body_over_the_limit_gets_413_and_changes_nothing(api):
    token = api.register_robot("r1")
    api.create_run()
    lease = api.lease_ok(token)
    before = api.snapshot()
    body = json.dumps({"fitness": 1.0, "raw": {"blob": "x" * (300 * 1024)}})
    response = api.client.post(f"/api/v1/leases/{lease['lease_id']}/result", content=body, headers={**api.bearer(token), "Content-Type": "application/json"})
    assert response.status_code == 413 and "larger than 262144 bytes" in response.json()["detail"]

    def chunks():
        for _ in range(30):
            yield b" " * 10_240  # no Content-Length: counted as it arrives
        yield body.encode()

    chunked = api.client.post(f"/api/v1/leases/{lease['lease_id']}/result", content=chunks(), headers={**api.bearer(token), "Content-Type": "application/json"})
    assert chunked.status_code == 413
    assert api.snapshot() == before


def test_the_page_and_the_api_send_security_headers(api):
    page = api.client.get("/")
    assert page.headers["x-frame-options"] == "DENY" and page.headers["x-content-type-options"] == "nosniff"
    assert page.headers["referrer-policy"] == "no-referrer"
    assert "frame-ancestors 'none'" in page.headers["content-security-policy"] and "default-src 'self'" in page.headers["content-security-policy"]
    assert api.client.get("/healthz").headers["x-content-type-options"] == "nosniff"


@pytest.mark.parametrize("fitness", ["12", True, None])
def test_a_fitness_that_is_not_a_json_number_is_refused_not_coerced(api, fitness):
    token = api.register_robot("r1")
    api.create_run()
    lease = api.lease_ok(token)
    before = api.snapshot()
    assert api.result(token, lease["lease_id"], fitness).status_code == 422
    assert api.snapshot() == before
    assert api.result(token, lease["lease_id"], 12).status_code == 200  # an integer is a number


def test_options_and_a_405_name_every_method_a_path_takes(api):
    """Issue 12, finding 6: OPTIONS /api/v1/robots said "Allow: POST" (the first route's) although GET exists too."""
    before = api.snapshot()
    for path, allowed in (
        ("/api/v1/robots", "GET, OPTIONS, POST"),
        ("/api/v1/runs/1", "GET, OPTIONS"),
        ("/api/v1/leases/3/heartbeat", "OPTIONS, POST"),
    ):
        response = api.client.options(path)
        assert (response.status_code, response.headers["allow"]) == (204, allowed), path
        assert response.headers["x-content-type-options"] == "nosniff"
    wrong = api.client.delete("/api/v1/robots", headers=api.operator)
    assert (wrong.status_code, wrong.headers["allow"]) == (405, "GET, OPTIONS, POST")
    assert api.client.options("/api/v1/nothing-here").status_code == 404
    assert api.snapshot() == before


def test_every_refusal_has_the_one_error_model(api):
    """Issue 12, finding 6: a domain 422 was {"detail": "<string>"} where the schema promised FastAPI's list; 404s and 405s were Starlette's."""
    robot = api.register_robot("r1")
    run = api.create_run()
    api.client.post(f"/api/v1/runs/{run['id']}/cancel", headers=api.operator)
    refusals = {
        "no token": (api.client.get("/api/v1/runs"), 401, "unauthenticated"),
        "a robot on an operator route": (api.client.get("/api/v1/runs", headers=api.bearer(robot)), 403, "forbidden"),
        "no such run": (api.client.get("/api/v1/runs/77", headers=api.operator), 404, "not_found"),
        "no such path": (api.client.get("/api/v1/nothing-here", headers=api.operator), 404, "not_found"),
        "a method the path does not take": (api.client.delete("/api/v1/robots", headers=api.operator), 405, "method_not_allowed"),
        "a run already cancelled": (api.client.post(f"/api/v1/runs/{run['id']}/pause", headers=api.operator), 409, "conflict"),
        "a name taken": (api.client.post("/api/v1/robots", json={"name": "r1", "kind": "rcx-wallfollower"}, headers=api.operator), 409, "conflict"),
        "a body over the limit": (api.client.post("/api/v1/runs", content=b" " * 300_000, headers={**api.operator, "Content-Type": "application/json"}), 413, "body_too_large"),
        "a field out of range": (api.client.post("/api/v1/runs", json={"ga": {"population_size": 1}}, headers=api.operator), 422, "invalid_input"),
        "a domain rule": (api.client.post("/api/v1/runs", json={"optimizer": "cmaes"}, headers=api.operator), 422, "invalid_input"),
        "a body that is not UTF-8": (api.client.post("/api/v1/runs", content=b'{"name": "\xff\xfe"}', headers={**api.operator, "Content-Type": "application/json"}), 422, "invalid_input"),
        "a genome the kind refuses": (
            api.client.post("/api/v1/kinds/rcx-wallfollower/decode", json={"genome": "01"}, headers=api.operator), 422, "invalid_input"),
    }
    for why, (response, status, code) in refusals.items():
        body = response.json()
        assert (response.status_code, body["code"]) == (status, code), f"{why}: {response.text}"
        assert set(body) == {"code", "detail", "errors"} and isinstance(body["detail"], str) and body["detail"], why
    field = refusals["a field out of range"][0].json()
    assert field["detail"] == "ga.population_size: Input should be greater than or equal to 2"
    assert field["errors"] == [{"loc": ["body", "bitstring-ga", "ga", "population_size"], "msg": "Input should be greater than or equal to 2", "type": "greater_than_equal"}]
    assert refusals["a genome the kind refuses"][0].json()["errors"][0]["loc"] == ["body", "genome"]
    assert refusals["no token"][0].headers["www-authenticate"] == "Bearer"


def test_the_openapi_document_declares_every_refusal_and_the_kinds(api):
    document = api.client.get("/openapi.json").json()
    kinds = sorted(k["name"] for k in api.client.get("/api/v1/kinds", headers=api.operator).json())
    for path, operations in document["paths"].items():
        for method, operation in operations.items():
            declared = set(operation["responses"])
            if path.startswith("/api/"):
                assert {"401", "403"} <= declared, (method, path)
            if "_id}" in path:  # a stored thing's id (a kind's name is an enum: 422)
                assert {"404", "422"} <= declared, (method, path)
            if "requestBody" in operation:
                assert "422" in declared, (method, path)
            assert {"400", "413"} <= declared, (method, path)  # uvicorn's for a request it cannot parse; the body limit, met before routing
            for status, response in operation["responses"].items():
                if status.startswith("4") and status != "400":
                    assert response["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/ErrorResponse"}, (method, path, status)
    assert document["components"]["schemas"]["RobotCreate"]["properties"]["kind"]["enum"] == kinds
    assert "rcx-wallfollower [-1500, 1500]" in document["components"]["schemas"]["TrialResult"]["properties"]["fitness"]["description"]
    # The limits a lab can use are in the schema, where a client reads them.
    ga = document["components"]["schemas"]["GAConfig"]["properties"]["population_size"]
    assert (ga["minimum"], ga["maximum"]) == (2, 10_000)
    assert document["components"]["schemas"]["SamplingSettings"]["properties"]["warmup_samples"]["maximum"] == 100_000


def test_text_with_a_nul_is_refused_not_a_500_on_postgresql(api):
    """bench/api_fuzz.py: a failure's reason with U+0000 answered 500 on PostgreSQL, whose text columns cannot hold it."""
    token = api.register_robot("r1")
    api.create_run()
    lease = api.lease_ok(token)
    before = api.snapshot()
    refused = api.client.post(f"/api/v1/leases/{lease['lease_id']}/failure", json={"reason": "bumper\x00stuck"}, headers=api.bearer(token))
    assert refused.status_code == 422 and "must not contain NUL" in refused.json()["detail"], refused.text
    assert api.client.post("/api/v1/runs", json={"name": "wall\x00follower"}, headers=api.operator).status_code == 422
    assert api.snapshot() == before
    assert api.client.post(f"/api/v1/leases/{lease['lease_id']}/failure", json={"reason": "bumper stuck"}, headers=api.bearer(token)).status_code == 200


def test_a_big_body_on_a_route_without_one_gets_the_declared_413(api):
    """Review: the body limit is met before routing, so a bodiless POST (and a GET) answer 413 too; every operation declares it."""
    response = api.client.post("/api/v1/leases", content=b"x" * 300_000, headers=api.operator)
    assert (response.status_code, response.json()["code"]) == (413, "body_too_large")


def test_text_that_is_not_unicode_is_refused_and_never_breaks_a_view(api):
    """Review: a lone surrogate ("\\ud800" is valid JSON) in progress or raw was stored, then /in-flight and /replay answered 500;
    one in an option's name made the refusal itself fail to encode."""
    token = api.register_robot("r1")
    run = api.create_run()
    lease = api.lease_ok(token)
    before = api.snapshot()
    for path, body in (
        (f"/api/v1/leases/{lease['lease_id']}/heartbeat", '{"progress": {"elapsed_s": "\\ud800"}}'),
        (f"/api/v1/leases/{lease['lease_id']}/heartbeat", '{"progress": {"\\udfff": 1}}'),
        (f"/api/v1/leases/{lease['lease_id']}/result", '{"fitness": 1.0, "raw": {"replay": {"a": "\\ud800"}}}'),
    ):
        response = api.client.post(path, content=body, headers={**api.bearer(token), "Content-Type": "application/json"})
        assert response.status_code == 422 and "not Unicode" in response.json()["detail"], (path, response.text)
    assert api.snapshot() == before
    refused = api.client.post("/api/v1/runs", content='{"kind_options": {"\\ud800": 1}}', headers={**api.operator, "Content-Type": "application/json"})
    assert refused.status_code == 422 and refused.json()["code"] == "invalid_input", refused.text
    assert api.client.get(f"/api/v1/runs/{run['id']}/in-flight", headers=api.operator).status_code == 200


def test_malformed_json_is_named_as_such(api):
    headers = {**api.operator, "Content-Type": "application/json"}
    truncated = api.client.post("/api/v1/runs", content='{"name": ', headers=headers).json()
    assert truncated["code"] == "invalid_input" and truncated["detail"].startswith("body: JSON decode error at character "), truncated
    deep = api.client.post("/api/v1/runs", content='{"kind_options": ' + "[" * 5000 + "]" * 5000 + "}", headers=headers)
    assert deep.status_code == 422 and "nested too deeply" in deep.json()["detail"], deep.text


@pytest.mark.parametrize(
    "path, body, sentence",
    [
        ("/api/v1/runs", {"ga": {"mutaton_probability": 0.1}}, "ga.mutaton_probability: unknown field; did you mean 'mutation_probability'?"),
        ("/api/v1/runs", {"sed": 3}, "sed: unknown field; did you mean 'seed'?"),
        ("/api/v1/runs", {"optimizer": "cmaes", "robot_kind": "function-nd", "cmaes": {"sigma": 1.0}}, "cmaes.sigma: unknown field; did you mean 'sigma0'?"),
        ("/api/v1/runs", {"start_pose": {"polcy": "none"}}, "start_pose.polcy: unknown field; did you mean 'policy'?"),
        ("/api/v1/runs", {"robots": {"zzz": 1}}, "robots.zzz: unknown field; the fields here are: robot_class, names"),
        ("/api/v1/robots", {"name": "rcx-1", "kind": "rcx-wallfollower", "robot_clas": "simulated"}, "robot_clas: unknown field; did you mean 'robot_class'?"),
    ],
)
def test_an_unknown_field_is_named_with_the_closest_known_one(api, path, body, sentence):
    """Issue 15: a typo in a run config got pydantic's 'Extra inputs are not permitted', with no hint."""
    response = api.client.post(path, json=body, headers=api.operator)
    assert response.status_code == 422 and sentence in response.json()["detail"], response.text
    assert api.sql("select count(*) from runs") == [(0,)] and api.sql("select count(*) from robots") == [(0,)]
