"""The server's log says what happened in the lab (issue 15): domain events at INFO, with ids, one line each.

Before, it held uvicorn's access lines only: nothing about runs, generations or robots.
"""

from __future__ import annotations

import datetime as dt
import json
import logging

import httpx
import pytest

from conftest import STORES, as_datetime
from evohil.operator_client import OperatorClient
from processes import OPERATOR_TOKEN, ServerProcess
from server.events import EventFormatter


def record(name: str, **fields) -> logging.LogRecord:
    made = logging.LogRecord("evohil.events", logging.INFO, __file__, 1, name, (), None)
    made.evohil_event, made.evohil_fields = name, fields
    return made


def test_an_event_is_one_key_value_line_or_one_json_object():
    line = EventFormatter("keyvalue").format(record("result", run_id=3, trial_id=17, fitness=512.0, reason="cable pulled", late=False))
    assert line.split(" ", 2)[1:] == ["INFO", 'event=result run_id=3 trial_id=17 fitness=512.0 reason="cable pulled" late=false']
    parsed = json.loads(EventFormatter("json").format(record("result", run_id=3, fitness=512.0)))
    assert (parsed["event"], parsed["run_id"], parsed["fitness"], parsed["level"]) == ("result", 3, 512.0, "INFO") and parsed["at"].endswith("Z")
    plain = json.loads(EventFormatter("json").format(logging.LogRecord("evohil.server", logging.WARNING, __file__, 1, "expired %d lease(s)", (2,), None)))
    assert plain["message"] == "expired 2 lease(s)" and "event" not in plain
    with pytest.raises(ValueError, match="log format must be one of keyvalue, json"):
        EventFormatter("xml")


@pytest.mark.parametrize("store", STORES, indirect=True)
def test_runs_trials_and_robots_are_logged_once_committed_with_their_ids(api, caplog):
    caplog.set_level(logging.INFO, logger="evohil.events")
    token = api.register_robot("rcx-1")
    run = api.create_run(ga={"population_size": 2, "generations": 2})
    first = api.lease_ok(token)
    api.result(token, first["lease_id"], 12.0)
    second = api.lease_ok(token)
    api.failure(token, second["lease_id"], "cable pulled")
    expiring = api.lease_ok(token)
    api.clock.advance(3600)
    api.reap()
    assert api.client.post(f"/api/v1/leases/{first['lease_id']}/failure", json={"reason": "late"}, headers=api.bearer(token)).status_code == 409
    logged = [(r.evohil_event, r.evohil_fields) for r in caplog.records if hasattr(r, "evohil_event")]
    names = [name for name, _ in logged]
    assert names[:3] == ["robot-registered", "run-created", "batch-asked"]
    assert ("result", {"run_id": run["id"], "trial_id": first["trial_id"], "lease_id": first["lease_id"], "fitness": 12.0, "late": False}) in logged
    failed = next(fields for name, fields in logged if name == "robot-failure")
    assert (failed["lease_id"], failed["reason"]) == (second["lease_id"], "cable pulled")
    expired = next(fields for name, fields in logged if name == "lease-expired")
    assert expired["lease_id"] == expiring["lease_id"] and expired["robot_id"] == 1
    assert names.count("robot-failure") == 1  # the refused late failure (409) rolled back: nothing logged for it


def test_the_server_process_logs_events_as_json_and_no_access_lines_by_default(tmp_path):
    server = ServerProcess(tmp_path)
    server.env["EVOHIL_LOG_FORMAT"] = "json"
    server.start()
    try:
        op = OperatorClient(server.url, OPERATOR_TOKEN)
        token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
        run = op.create_run({"ga": {"population_size": 2, "generations": 1}})
        claim = {"backend": "sim-maze", "simulated": True, "host": "lab-pc-5", "session": "log-test-session"}
        assert httpx.post(f"{server.url}/api/v1/sessions", json=claim, headers={"Authorization": f"Bearer {token}"}).status_code == 200
        op.close()
    finally:
        server.stop()
    lines = [json.loads(line) for line in (tmp_path / "server.log").read_text().splitlines() if line.startswith("{")]
    events = {line["event"]: line for line in lines if "event" in line}
    assert events["run-created"]["run_id"] == run["id"] and events["run-created"]["optimizer"] == "bitstring-ga"
    assert events["robot-registered"]["robot"] == "sim-1" and events["robot-registered"]["robot_class"] == "simulated"
    assert events["daemon-session-started"]["host"] == "lab-pc-5"
    assert "POST /api/v1/runs" not in (tmp_path / "server.log").read_text()  # uvicorn's access log is off


@pytest.mark.parametrize("store", STORES, indirect=True)
def test_a_robot_s_first_contact_is_logged_once_and_kept(api, caplog):
    caplog.set_level(logging.INFO, logger="evohil.events")
    token = api.register_robot("rcx-1")
    api.create_run(ga={"population_size": 2, "generations": 2})
    before = api.client.get("/api/v1/robots", headers=api.operator).json()[0]
    assert before["first_seen_at"] is None and before["last_seen_at"] is None
    first = api.lease_ok(token)
    api.clock.advance(5)
    api.result(token, first["lease_id"], 12.0)
    api.clock.advance(5)
    api.lease_ok(token)
    seen = [r.evohil_fields for r in caplog.records if getattr(r, "evohil_event", None) == "robot-first-seen"]
    assert seen == [{"robot": "rcx-1", "robot_id": 1, "kind": "rcx-wallfollower", "robot_class": "hardware"}]
    after = api.client.get("/api/v1/robots", headers=api.operator).json()[0]
    assert as_datetime(after["last_seen_at"]) - as_datetime(after["first_seen_at"]) == dt.timedelta(seconds=10)
