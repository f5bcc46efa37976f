"""Robots of a class, runs that accept only some robots, and the fleet's management (issue 14).

A simulated daemon holding a hardware robot's token ran its trials into live
hardware runs, and nothing showed it.  Now a robot is hardware or simulated,
a daemon says what its backend is, and a run can name the robots it accepts.
"""

from __future__ import annotations

import pytest

from conftest import KIND, STORES

pytestmark = pytest.mark.parametrize("store", STORES, indirect=True)

SIMULATOR = {"backend": "sim-maze", "simulated": True}
HARDWARE = {"backend": "rcx", "simulated": False}
# Issue 28: what the rcx backend declares once connected, to the RCX emulator and to a brick.
EMULATOR = {**HARDWARE, "firmware": "emulator: evohil sim rcx (firmware 0003.e009), NQC bridge v3, bridge.nqc sha256:0123456789abcdef"}
BRICK = {**HARDWARE, "firmware": "RCX firmware 0003.0009, NQC bridge v3, bridge.nqc sha256:0123456789abcdef"}


def register(api, name: str, robot_class: str = "hardware", kind: str = KIND) -> str:
    response = api.client.post("/api/v1/robots", json={"name": name, "kind": kind, "robot_class": robot_class}, headers=api.operator)
    assert response.status_code == 201, response.text
    assert response.json()["robot_class"] == robot_class
    return response.json()["token"]


def lease(api, token: str, declared: dict | None = None):
    return api.client.post("/api/v1/leases", json=declared, headers=api.bearer(token)) if declared else api.lease(token)


def test_a_simulator_daemon_holding_a_hardware_robots_token_is_refused_and_measures_nothing(api):
    hardware = register(api, "rcx-1")
    api.create_run()
    before = api.snapshot()
    refused = lease(api, hardware, SIMULATOR)
    assert refused.status_code == 403, refused.text
    assert "registered as hardware, and sim-maze is a simulator" in refused.json()["detail"]
    assert "--class simulated" in refused.json()["detail"]  # says how to put it right
    after = api.snapshot()
    assert after["trials"] == before["trials"] and after["leases"] == before["leases"]
    assert lease(api, hardware, HARDWARE).status_code == 200  # its own backend is welcome


def test_a_hardware_daemon_holding_a_simulated_robots_token_is_refused(api):
    simulated = register(api, "sim-1", "simulated")
    api.create_run()
    refused = lease(api, simulated, HARDWARE)
    assert refused.status_code == 403 and "registered as simulated, and rcx drives real hardware" in refused.json()["detail"]
    assert lease(api, simulated, SIMULATOR).status_code == 200


def test_a_daemon_talking_to_the_emulator_is_refused_for_a_hardware_robot_and_told_to_register_an_emulated_one(api):
    hardware = register(api, "rcx-1")
    api.create_run()
    before = api.snapshot()
    refused = lease(api, hardware, EMULATOR)
    assert refused.status_code == 403, refused.text
    assert "registered as hardware, and rcx is talking to evohil's emulator" in refused.json()["detail"]
    assert "--class emulated" in refused.json()["detail"]
    after = api.snapshot()
    # Nothing leased, nothing stored as a hardware trial: only the robot's record of the refusal (issue 28) changed.
    assert {t: rows for t, rows in after.items() if t != "robots"} == {t: rows for t, rows in before.items() if t != "robots"}
    (robot,) = api.client.get("/api/v1/robots", headers=api.operator).json()
    assert robot["last_seen_at"] is None and robot["last_refused_at"] is not None and robot["last_refusal"] == refused.json()["detail"]
    assert lease(api, hardware, BRICK).status_code == 200  # a real brick is welcome


def test_an_emulated_robot_takes_the_emulators_daemon_only(api):
    emulated = register(api, "rcx-emu", "emulated")
    api.create_run()
    assert lease(api, emulated, BRICK).status_code == 403 and "registered as emulated, and rcx is talking to a real robot" in lease(api, emulated, BRICK).text
    refused = lease(api, emulated, SIMULATOR)
    assert refused.status_code == 403 and "registered as emulated, and sim-maze is a simulator" in refused.json()["detail"]
    # Before it connects the daemon cannot know what answers: its session claim is taken, its lease requests say.
    claim = {**HARDWARE, "session": "a" * 32}
    assert api.client.post("/api/v1/sessions", json=claim, headers=api.bearer(emulated)).status_code == 200
    granted = lease(api, emulated, {**EMULATOR, "session": "a" * 32})
    assert granted.status_code == 200, granted.text
    assert api.result(emulated, granted.json()["lease_id"], 7.0).status_code == 200
    (record,) = [r for r in api.client.get(f"/api/v1/runs/{granted.json()['run_id']}/trials", headers=api.operator).json() if r["outcome"] == "completed"]
    assert (record["robot_class"], record["firmware"]) == ("emulated", EMULATOR["firmware"])


def test_a_run_that_requires_hardware_is_never_measured_by_an_emulated_robot(api):
    emulated, hardware = register(api, "rcx-emu", "emulated"), register(api, "rcx-1")
    lab = api.create_run(name="lab only", robots={"robot_class": "hardware"})
    assert lease(api, emulated, EMULATOR).status_code == 204  # trials are queued, none for an emulator
    assert lease(api, hardware, BRICK).json()["run_id"] == lab["id"]
    bench = api.create_run(name="emulators only", robots={"robot_class": "emulated"})
    assert lease(api, emulated, EMULATOR).json()["run_id"] == bench["id"]
    named = api.client.post("/api/v1/runs", json={"robots": {"names": ["rcx-emu"], "robot_class": "hardware"}}, headers=api.operator)
    assert named.status_code == 422 and "rcx-emu is emulated, and the run accepts only hardware robots" in named.json()["detail"]
    emulated_on_lab = api.sql(
        "select count(*) from leases l join trials t on t.id = l.trial_id join robots r on r.id = l.robot_id where t.run_id = ? and r.robot_class = 'emulated'",
        lab["id"],
    )
    assert emulated_on_lab == [(0,)]


def test_a_run_restricted_to_two_robots_never_leases_to_a_third(api):
    a, b, c = register(api, "a"), register(api, "b"), register(api, "c")
    run = api.create_run(ga={"population_size": 6, "generations": 2}, robots={"names": ["a", "b"]})
    assert run["config"]["robots"] == {"robot_class": None, "names": ["a", "b"]}
    leased_by = []
    for _ in range(3):
        assert lease(api, c, HARDWARE).status_code == 204  # trials are queued, none for c
        for name, token in (("a", a), ("b", b)):
            granted = lease(api, token, HARDWARE)
            assert granted.status_code == 200 and granted.json()["run_id"] == run["id"]
            leased_by.append(name)
            assert api.result(token, granted.json()["lease_id"], 10.0).status_code == 200
    assert leased_by == ["a", "b"] * 3
    robots = api.sql("select distinct r.name from leases l join robots r on r.id = l.robot_id")
    assert sorted(name for (name,) in robots) == ["a", "b"]


def test_a_run_that_requires_hardware_is_never_measured_by_a_simulated_robot(api):
    simulated, hardware = register(api, "sim-1", "simulated"), register(api, "rcx-1")
    unrestricted = api.create_run(name="anyone")
    lab = api.create_run(name="lab only", robots={"robot_class": "hardware"})
    # The simulated robot takes the unrestricted run's trials, only those.
    for _ in range(10):
        granted = lease(api, simulated, SIMULATOR).json()
        assert granted["run_id"] == unrestricted["id"]
        api.result(simulated, granted["lease_id"], 1.0)
    assert lease(api, hardware, HARDWARE).status_code == 200
    simulated_on_lab = api.sql(
        "select count(*) from leases l join trials t on t.id = l.trial_id join robots r on r.id = l.robot_id where t.run_id = ? and r.robot_class = 'simulated'",
        lab["id"],
    )
    assert simulated_on_lab == [(0,)]


@pytest.mark.parametrize(
    "robots, fragment",
    [
        ({"names": ["ghost"]}, "no robot named 'ghost'"),
        ({"names": ["fn-1"]}, "fn-1 is a function-nd robot"),
        ({"names": ["sim-1"], "robot_class": "hardware"}, "sim-1 is simulated, and the run accepts only hardware robots"),
        ({"names": []}, "robots.names"),
        ({"robot_class": "quantum"}, "robots.robot_class"),
    ],
)
def test_a_restriction_that_names_the_wrong_robots_is_refused_up_front(api, robots, fragment):
    register(api, "sim-1", "simulated")
    register(api, "fn-1", kind="function-nd")
    response = api.client.post("/api/v1/runs", json={"robots": robots}, headers=api.operator)
    assert response.status_code == 422 and fragment in response.json()["detail"], response.text
    assert api.sql("select count(*) from runs") == [(0,)]


def test_revoked_and_rotated_tokens_stop_working_at_once(api):
    old = register(api, "rcx-1")
    other = register(api, "rcx-2")
    api.create_run()
    assert lease(api, old, HARDWARE).status_code == 200
    rotated = api.client.post("/api/v1/robots/rcx-1/rotate-token", headers=api.operator)
    assert rotated.status_code == 200
    new = rotated.json()["token"]
    assert new != old and lease(api, old, HARDWARE).status_code == 401
    assert lease(api, new, HARDWARE).status_code == 200
    revoked = api.client.post("/api/v1/robots/rcx-1/revoke", headers=api.operator)
    assert revoked.status_code == 200 and revoked.json()["revoked_at"] is not None
    assert lease(api, new, HARDWARE).status_code == 401
    again = api.client.post("/api/v1/robots/rcx-1/rotate-token", headers=api.operator)
    assert again.status_code == 409 and "revoked" in again.json()["detail"]
    assert lease(api, other, HARDWARE).status_code == 200  # the rest of the fleet is untouched
    assert api.client.post("/api/v1/robots/nobody/revoke", headers=api.operator).status_code == 404


def test_fleet_management_is_for_the_operator_only(api):
    token = register(api, "rcx-1")
    for method, path in (("get", "/api/v1/robots"), ("post", "/api/v1/robots/rcx-1/revoke"), ("post", "/api/v1/robots/rcx-1/rotate-token")):
        assert getattr(api.client, method)(path).status_code == 401, path
        assert getattr(api.client, method)(path, headers=api.bearer(token)).status_code == 403, path
        assert getattr(api.client, method)(path, headers=api.bearer("evr_nobody")).status_code == 401, path
    assert lease(api, token, HARDWARE).status_code in (200, 204)  # none of those changed the robot


def test_the_fleet_list_counts_how_each_robots_leases_ended(api):
    token = register(api, "rcx-1")
    register(api, "sim-1", "simulated")
    api.create_run()
    done = lease(api, token, HARDWARE).json()
    api.result(token, done["lease_id"], 5.0)
    failed = lease(api, token, HARDWARE).json()
    api.failure(token, failed["lease_id"], "bumper stuck")
    lease(api, token, HARDWARE)
    api.clock.advance(3600)
    api.reap()
    fleet = {r["name"]: r for r in api.client.get("/api/v1/robots", headers=api.operator).json()}
    assert (fleet["rcx-1"]["trials_done"], fleet["rcx-1"]["trials_failed"], fleet["rcx-1"]["leases_expired"]) == (1, 1, 1)
    assert fleet["rcx-1"]["robot_class"] == "hardware" and fleet["sim-1"]["robot_class"] == "simulated"
    assert fleet["sim-1"]["last_seen_at"] is None


def test_a_daemon_that_declares_nothing_is_still_served(api):
    """Daemons from before issue 14 send no declaration; they keep working (the class cannot be checked for them)."""
    token = register(api, "rcx-1")
    api.create_run()
    assert api.lease(token).status_code == 200


def test_revoking_a_robot_does_not_stall_a_run_waiting_for_its_calibration_trial(api):
    """Review: a reference trial pinned to a revoked robot stayed queued for good, and a steady-state run,
    counting it as out, bred nothing more while it waited."""
    from test_fsm_runs import KIND as FSM_KIND, reference_fsm

    a, b = register(api, "a", kind=FSM_KIND), register(api, "b", kind=FSM_KIND)
    noise = {"reference_genome": reference_fsm(), "calibrate_every": 1, "report": "single-trial", "estimate": "mean"}
    run = api.create_run(optimizer="steady-state", robot_kind=FSM_KIND, seed=1, steady_state={"population_size": 2, "max_evaluations": 6}, noise=noise)
    first = lease(api, a, HARDWARE).json()
    assert api.result(a, first["lease_id"], 1.0).status_code == 200
    assert api.client.post("/api/v1/robots/a/revoke", headers=api.operator).status_code == 200
    for _ in range(200):
        granted = lease(api, b, HARDWARE)
        if granted.status_code == 204:
            break
        assert api.result(b, granted.json()["lease_id"], 2.0).status_code == 200
    assert api.run(run["id"])["state"] == "completed"
    assert api.sql("select count(*) from trials where pinned_robot_id is not null and state = 'queued'") == [(0,)]


def test_every_attempt_is_listed_with_its_provenance(api):
    token = register(api, "rcx-1")
    run = api.create_run(ga={"population_size": 4, "generations": 1})
    declared = {**HARDWARE, "backend_version": "0.1.0", "host": "lab-pc-3", "firmware": "NQC bridge v3, bridge.nqc sha256:0123456789abcdef"}
    measured = lease(api, token, declared).json()
    result = {"fitness": 42.0, "raw": {}, "battery_start_v": 8.1, "battery_end_v": 7.9}
    assert api.client.post(f"/api/v1/leases/{measured['lease_id']}/result", json=result, headers=api.bearer(token)).status_code == 200
    failed = lease(api, token, declared).json()
    api.failure(token, failed["lease_id"], "cable pulled")
    old_daemon = api.lease(token).json()  # declares nothing
    records = api.client.get(f"/api/v1/runs/{run['id']}/trials", headers=api.operator).json()
    assert [r["lease_id"] for r in records] == [measured["lease_id"], failed["lease_id"], old_daemon["lease_id"]]
    first = records[0]
    assert (first["outcome"], first["fitness"], first["robot"], first["robot_class"]) == ("completed", 42.0, "rcx-1", "hardware")
    assert (first["backend"], first["backend_version"], first["daemon_host"], first["firmware"]) == ("rcx", "0.1.0", "lab-pc-3", declared["firmware"])
    assert (first["battery_start_v"], first["battery_end_v"]) == (8.1, 7.9) and first["ended_at"] is not None
    assert (records[1]["outcome"], records[1]["fitness"], records[1]["backend"]) == ("failed", None, "rcx")
    assert (records[2]["outcome"], records[2]["backend"], records[2]["battery_start_v"]) == ("active", None, None)
    # A page at a time, as the individuals are.
    page = api.client.get(f"/api/v1/runs/{run['id']}/trials?limit=2", headers=api.operator)
    assert [r["lease_id"] for r in page.json()] == [measured["lease_id"], failed["lease_id"]] and 'rel="next"' in page.headers["link"]
    assert api.client.get(f"/api/v1/runs/{run['id']}/trials", headers=api.bearer(token)).status_code == 403


def test_each_individual_names_who_measured_its_real_trials(api):
    hardware, simulated = register(api, "rcx-1"), register(api, "sim-1", "simulated")
    run = api.create_run(ga={"population_size": 2, "generations": 1})
    declared = {**HARDWARE, "firmware": "NQC bridge v2, bridge.nqc sha256:0123456789abcdef"}
    first = lease(api, hardware, declared).json()
    api.result(hardware, first["lease_id"], 7.0)
    second = lease(api, simulated, SIMULATOR).json()
    api.failure(simulated, second["lease_id"], "tipped over")  # a failed attempt measured nothing
    again = lease(api, simulated, SIMULATOR).json()
    api.result(simulated, again["lease_id"], 9.0)
    individuals = api.client.get(f"/api/v1/runs/{run['id']}/generations/0/individuals", headers=api.operator).json()
    by_id = {i["id"]: i["measured_by"] for i in individuals}
    one = api.client.get(f"/api/v1/runs/{run['id']}/individuals/{individuals[0]['id']}", headers=api.operator).json()
    assert one["measured_by"] == by_id[individuals[0]["id"]]
    measurements = sorted((m for ms in by_id.values() for m in ms), key=lambda m: m["lease_id"])
    assert [(m["robot"], m["robot_class"], m["backend"], m["fitness"]) for m in measurements] == [
        ("rcx-1", "hardware", "rcx", 7.0), ("sim-1", "simulated", "sim-maze", 9.0)
    ]
    assert measurements[0]["firmware"] == declared["firmware"] and measurements[1]["lease_id"] == again["lease_id"]
    # The reported best names every real trial its estimate pools; the run's other bests name none.
    shown = api.run(run["id"])
    assert [m["lease_id"] for m in shown["best"]["measured_by"]] == [again["lease_id"]]  # fitness 9.0, the best of the two
    assert shown["best_single_trial"]["measured_by"] is None


@pytest.mark.parametrize("battery", [-1.0, 1e9, "8.1", True])
def test_a_battery_reading_that_is_not_a_voltage_is_refused(api, battery):
    token = register(api, "rcx-1")
    api.create_run()
    granted = lease(api, token, HARDWARE).json()
    before = api.snapshot()
    response = api.client.post(f"/api/v1/leases/{granted['lease_id']}/result", json={"fitness": 1.0, "battery_start_v": battery}, headers=api.bearer(token))
    assert response.status_code == 422 and "battery_start_v" in response.json()["detail"]
    assert api.snapshot() == before


# ---- one daemon session per robot -----------------------------------------------------

FIRST = {**HARDWARE, "session": "first-daemon-0001", "host": "lab-pc-1"}
SECOND = {**HARDWARE, "session": "second-daemon-002", "host": "lab-pc-2"}


def test_a_second_daemon_session_for_one_robot_gets_409_until_the_first_ends_cleanly(api):
    token = register(api, "rcx-1")
    other = register(api, "rcx-2")
    api.create_run()
    first = lease(api, token, FIRST)
    assert first.status_code == 200
    before = api.snapshot()
    refused = lease(api, token, SECOND)
    assert refused.status_code == 409, refused.text
    detail = refused.json()["detail"]
    assert "already driven by another daemon session (on lab-pc-1" in detail and "Stop that daemon first" in detail
    assert api.snapshot() == before  # the refusal changed nothing
    assert api.lease(token).status_code == 409  # a daemon that names no session is refused too
    assert lease(api, other, SECOND).status_code == 200  # the session is per robot, not per daemon
    fleet = {r["name"]: r for r in api.client.get("/api/v1/robots", headers=api.operator).json()}
    assert fleet["rcx-1"]["session_host"] == "lab-pc-1" and fleet["rcx-1"]["session_started_at"] is not None
    # The first daemon finishes its trial and ends its session on shutdown: the second may start at once.
    api.result(token, first.json()["lease_id"], 2.0)
    ended = api.client.delete("/api/v1/sessions/first-daemon-0001", headers=api.bearer(token))
    assert ended.status_code == 204, ended.text
    assert lease(api, token, SECOND).status_code == 200
    fleet = {r["name"]: r for r in api.client.get("/api/v1/robots", headers=api.operator).json()}
    assert fleet["rcx-1"]["session_host"] == "lab-pc-2"


def test_a_session_keeps_its_start_and_lapses_a_lease_period_after_its_daemon_went_silent(api):
    token = register(api, "rcx-1")
    api.create_run()
    granted = lease(api, token, FIRST).json()
    started = api.client.get("/api/v1/robots", headers=api.operator).json()[0]["session_started_at"]
    api.result(token, granted["lease_id"], 3.0)
    api.clock.advance(20)  # within the 30 s lease period: the session is extended, its start kept
    assert lease(api, token, FIRST).status_code == 200
    assert api.client.get("/api/v1/robots", headers=api.operator).json()[0]["session_started_at"] == started
    # A trial longer than the lease period: its heartbeats keep the session, and its result does.
    long_trial = lease(api, token, FIRST).json()
    for _ in range(3):
        api.clock.advance(20)
        assert api.heartbeat(token, long_trial["lease_id"]).status_code == 200
        assert lease(api, token, SECOND).status_code == 409
    api.clock.advance(20)
    api.result(token, long_trial["lease_id"], 4.0)  # 80 s into the trial: between two trials, the robot is still FIRST's
    api.clock.advance(20)
    assert lease(api, token, SECOND).status_code == 409
    # The daemon died: a lease period after it last spoke, the robot is free.
    api.clock.advance(11)
    assert lease(api, token, SECOND).status_code == 200


def test_a_session_is_not_granted_while_a_trial_of_the_robot_is_in_flight(api):
    """Review: a daemon from before sessions mid-trial, or one that ended its session with a trial still
    running, left the robot free for a new session at once."""
    token = register(api, "rcx-1")
    api.create_run()
    old = api.lease_ok(token)  # a daemon that names no session
    assert lease(api, token, FIRST).status_code == 409
    api.result(token, old["lease_id"], 1.0)
    running = lease(api, token, FIRST).json()
    assert lease(api, token, SECOND).status_code == 409  # FIRST's trial runs on the robot
    assert api.client.delete("/api/v1/sessions/first-daemon-0001", headers=api.bearer(token)).status_code == 204
    # Ending the session hands its trial in flight back (issue 29): the robot is free, and the trial queued again.
    assert api.sql("select state from leases where id = ?", running["lease_id"]) == [("expired",)]
    assert lease(api, token, SECOND).status_code == 200


def test_a_daemon_claims_its_robot_before_it_touches_it(api):
    token = register(api, "rcx-1")
    claim = api.client.post("/api/v1/sessions", json=FIRST, headers=api.bearer(token))
    assert claim.status_code == 200, claim.text
    assert (claim.json()["session"], claim.json()["robot"]) == ("first-daemon-0001", "rcx-1")
    refused = api.client.post("/api/v1/sessions", json=SECOND, headers=api.bearer(token))
    assert refused.status_code == 409 and "on lab-pc-1" in refused.json()["detail"]
    simulator = api.client.post("/api/v1/sessions", json={**SIMULATOR, "session": "third-daemon-03"}, headers=api.bearer(token))
    assert simulator.status_code == 403  # a simulator for a hardware robot: refused before it runs anything
    missing = api.client.post("/api/v1/sessions", json=HARDWARE, headers=api.bearer(token))
    assert missing.status_code == 422 and missing.json()["errors"][0]["loc"] == ["body", "session"]
    assert api.client.post("/api/v1/sessions", json=FIRST, headers=api.operator).status_code == 403


def test_only_the_robot_itself_may_end_its_session(api):
    token = register(api, "rcx-1")
    other = register(api, "rcx-2")
    api.create_run()
    assert lease(api, token, FIRST).status_code == 200
    path = "/api/v1/sessions/first-daemon-0001"
    assert api.client.delete(path).status_code == 401
    assert api.client.delete(path, headers=api.operator).status_code == 403
    assert api.client.delete(path, headers=api.bearer(other)).status_code == 204  # rcx-2 holds no such session: nothing ends
    assert lease(api, token, SECOND).status_code == 409
    assert api.client.delete("/api/v1/sessions/bad id!", headers=api.bearer(token)).status_code == 422
    bad = api.client.post("/api/v1/leases", json={**HARDWARE, "session": "short"}, headers=api.bearer(token))
    assert bad.status_code == 422 and bad.json()["errors"][0]["loc"] == ["body", "session"]


def test_a_daemon_restarted_after_a_crash_gives_back_the_trial_its_previous_run_left_active(api):
    """Review: the crashed run's lease stayed active until its deadline, burning an attempt and showing as in flight."""
    token = register(api, "rcx-1")
    api.create_run()
    crashed = lease(api, token, FIRST).json()
    again = api.client.post("/api/v1/sessions", json={**FIRST, "starting": True}, headers=api.bearer(token))
    assert again.status_code == 200 and again.json()["leases_given_back"] == [crashed["lease_id"]]
    assert api.sql("select state, failure_reason from leases where id = ?", crashed["lease_id"]) == [
        ("failed", "the robot's daemon restarted before it finished this trial")
    ]
    assert api.sql("select state from trials where id = ?", crashed["trial_id"]) == [("queued",)]
    # A daemon that is only keeping its session (the robot was unreachable a while) gives nothing back.
    running = lease(api, token, FIRST).json()
    kept = api.client.post("/api/v1/sessions", json={**FIRST, "starting": False}, headers=api.bearer(token))
    assert kept.json()["leases_given_back"] == [] and api.sql("select state from leases where id = ?", running["lease_id"]) == [("active",)]


def test_a_refused_daemon_s_robot_shows_when_and_why_it_was_refused_not_never_seen(api):
    hardware = register(api, "rcx-1")
    api.create_run()
    claim = {**SIMULATOR, "session": "b" * 32}
    refused = api.client.post("/api/v1/sessions", json=claim, headers=api.bearer(hardware))
    assert refused.status_code == 403
    (robot,) = api.client.get("/api/v1/robots", headers=api.operator).json()
    assert robot["last_seen_at"] is None and robot["last_refusal"] == refused.json()["detail"] and robot["last_refused_at"] is not None
    # Its own backend is welcome: seen after the refusal, which stays on record.
    assert lease(api, hardware, HARDWARE).status_code == 200
    (robot,) = api.client.get("/api/v1/robots", headers=api.operator).json()
    assert robot["last_seen_at"] >= robot["last_refused_at"] and robot["last_refusal"] == refused.json()["detail"]


def test_an_archived_robot_is_revoked_and_off_the_default_fleet_list(api):
    token = register(api, "rcx-1")
    register(api, "rcx-2")
    api.create_run()
    names = lambda archived=None: [r["name"] for r in api.client.get("/api/v1/robots" + (f"?archived={archived}" if archived else ""), headers=api.operator).json()]  # noqa: E731
    archived = api.client.post("/api/v1/robots/rcx-1/archive", headers=api.operator)
    assert archived.status_code == 200 and archived.json()["archived_at"] is not None and archived.json()["revoked_at"] is not None
    assert api.lease(token).status_code == 401  # an archived robot measures nothing
    assert names() == ["rcx-2"] and names("include") == ["rcx-1", "rcx-2"] and names("only") == ["rcx-1"]
    again = api.client.post("/api/v1/robots/rcx-1/archive", headers=api.operator)
    assert again.status_code == 200 and again.json()["archived_at"] == archived.json()["archived_at"]  # archiving twice changes nothing
    back = api.client.post("/api/v1/robots/rcx-1/unarchive", headers=api.operator)
    assert back.status_code == 200 and back.json()["archived_at"] is None and back.json()["revoked_at"] is not None  # listed again, still revoked
    assert names() == ["rcx-1", "rcx-2"]
    assert api.client.post("/api/v1/robots/nobody/archive", headers=api.operator).status_code == 404
    assert api.client.get("/api/v1/robots?archived=all", headers=api.operator).status_code == 422
    live = register(api, "rcx-3")
    assert api.client.post("/api/v1/robots/rcx-2/archive", headers=api.bearer(live)).status_code == 403  # a robot token archives nothing
    assert [r["archived_at"] for r in api.client.get("/api/v1/robots", headers=api.operator).json() if r["name"] == "rcx-2"] == [None]
    taken = api.client.post("/api/v1/robots", json={"name": "rcx-1", "kind": KIND}, headers=api.operator)
    assert taken.status_code == 409 and "already registered" in taken.json()["detail"]


def test_only_an_ended_run_is_archived_and_it_leaves_the_default_run_list_with_nothing_deleted(api):
    first, second = api.create_run(), api.create_run()
    ids = lambda archived=None: [r["id"] for r in api.client.get("/api/v1/runs" + (f"?archived={archived}" if archived else ""), headers=api.operator).json()]  # noqa: E731
    before = api.snapshot()
    running = api.client.post(f"/api/v1/runs/{first['id']}/archive", headers=api.operator)
    assert running.status_code == 409 and "only an ended run is archived" in running.json()["detail"]
    assert api.snapshot() == before
    assert api.client.post(f"/api/v1/runs/{first['id']}/cancel", headers=api.operator).status_code == 200
    archived = api.client.post(f"/api/v1/runs/{first['id']}/archive", headers=api.operator)
    assert archived.status_code == 200 and archived.json()["archived_at"] is not None and archived.json()["state"] == "cancelled"
    assert ids() == [second["id"]] and ids("include") == [first["id"], second["id"]] and ids("only") == [first["id"]]
    shown = api.client.get(f"/api/v1/runs/{first['id']}", headers=api.operator)
    assert shown.status_code == 200 and shown.json()["archived_at"] == archived.json()["archived_at"]  # still there by its id
    assert api.client.post(f"/api/v1/runs/{first['id']}/unarchive", headers=api.operator).json()["archived_at"] is None
    assert ids() == [first["id"], second["id"]]
    assert api.client.post("/api/v1/runs/999/archive", headers=api.operator).status_code == 404
    # An archived run is not re-measured out of sight: unarchive it first.
    api.client.post(f"/api/v1/runs/{first['id']}/archive", headers=api.operator)
    refused = api.client.post(f"/api/v1/runs/{first['id']}/remeasure", json={"trials": 2, "individual_id": 1}, headers=api.operator)
    assert refused.status_code == 409 and "is archived: unarchive it" in refused.json()["detail"]
