"""The conductor (issue 25): a robot's request records and answers; telling, asking and breeding happen beside it.

Each test pins one promise: the result request does none of the optimizer's
work, a robot of another run leases while an optimizer is stuck in its tell,
a run left due by a crash is conducted by the next server exactly as it would
have been, one conductor at a time across servers, and a 204 says when a
trial is coming.
"""

from __future__ import annotations

import threading

import httpx
import pytest
from sqlalchemy import text

from conftest import OPERATOR_TOKEN, STORES, LiveServer
from evolution.bitstring_ga import BitStringGA
from server.schemas import TrialResult, parse_run_config
from server.service import conductor, queue, run_rows
from server.service import results
from server.service import runs
from server.service.robots import mark_robot_seen, register_robot
from server.store.db import Database
from server.store.migrate import upgrade
from server.store.models import Individual, Run, utcnow

pytestmark = pytest.mark.parametrize("store", STORES, indirect=True)

GA_RUN = {"robot_kind": "rcx-wallfollower", "ga": {"population_size": 4, "generations": 3}, "noise": "off", "seed": 7}
POLICY = queue.QueuePolicy(lease_seconds=600)


def _database(database_url: str) -> Database:
    upgrade(database_url)
    return Database(database_url)


def _measure_one(db: Database, robot_id: int, fitness: float = 10.0) -> int:
    """Lease the next trial and post its result, as the API's two requests do, with no conductor behind them; the run's id."""
    with db.write() as session:
        now = utcnow()
        leased = queue.lease_next_trial(session, mark_robot_seen(session, robot_id, now), POLICY, now)
    with db.write() as session:
        now = utcnow()
        results.record_result(session, mark_robot_seen(session, robot_id, now), leased.lease_id, TrialResult(fitness=fitness), now)
    return leased.run_id


def _robot_and_run(db: Database, robot_name: str, kind: str, config: dict) -> tuple[int, int]:
    """A robot of the kind and a run of the config: their ids."""
    with db.write() as session:
        robot_id = register_robot(session, robot_name, kind)[0].id
        return robot_id, runs.create_run(session, parse_run_config(config), default_max_attempts=3).id


def _generation_of(db: Database, run_id: int) -> tuple[int, str | None, list[str]]:
    with db.read() as session:
        run = session.get(Run, run_id)
        genomes = session.scalars(select_genomes(run_id)).all()
        return run.generation, run.optimizer_state_id, list(genomes)


def select_genomes(run_id: int):
    from sqlalchemy import select

    return select(Individual.genome).where(Individual.run_id == run_id).order_by(Individual.number)


def test_a_result_records_and_marks_the_run_due_and_the_conductor_tells_and_breeds(database_url):
    db = _database(database_url)
    try:
        robot_id, run_id = _robot_and_run(db, "r1", "rcx-wallfollower", GA_RUN)
        before = _generation_of(db, run_id)
        for _ in range(4):  # the whole first generation
            _measure_one(db, robot_id)
        # The robots' requests told nothing: same optimizer state, no new individual, and the run is due.
        assert _generation_of(db, run_id) == before
        with db.read() as session:
            assert session.get(Run, run_id).due_at is not None
            assert session.scalar(text("SELECT count(*) FROM trials WHERE awaiting_conductor")) == 4
        assert conductor.conduct_due_runs(db) == 1
        generation, state_id, genomes = _generation_of(db, run_id)
        assert generation == 1 and state_id != before[1] and len(genomes) == 8
        with db.read() as session:
            assert session.get(Run, run_id).due_at is None
            assert session.scalar(text("SELECT count(*) FROM trials WHERE awaiting_conductor")) == 0
        assert conductor.conduct_due_runs(db) == 0  # nothing is due now: conducting again does nothing
    finally:
        db.dispose()


def test_a_run_left_due_by_a_crash_is_bred_exactly_as_an_uninterrupted_one(database_url, tmp_path):
    """Two runs with the same seed: one conducted after each result, one whose results all landed while no conductor ran."""
    db = _database(database_url)
    try:
        with db.write() as session:
            # One robot each: a robot's next lease is then always its own run's.
            robots = [register_robot(session, name, "rcx-wallfollower")[0].id for name in ("r1", "r2")]
            steady, crashed = (
                runs.create_run(session, parse_run_config({**GA_RUN, "robots": {"names": [name]}}), default_max_attempts=3).id for name in ("r1", "r2")
            )
        for fitness in (3.0, 1.0, 4.0, 1.5):
            _measure_one(db, robots[0], fitness)
            conductor.conduct_due_runs(db)
        for fitness in (3.0, 1.0, 4.0, 1.5):
            _measure_one(db, robots[1], fitness)
        db.dispose()
        db = _database(database_url)  # a new process's handle: nothing of the first one's memory
        assert conductor.conduct_due_runs(db) == 1
        assert _generation_of(db, crashed)[2] == _generation_of(db, steady)[2]
    finally:
        db.dispose()


def test_a_robot_of_another_run_leases_while_an_optimizer_is_stuck_in_its_tell(settings, monkeypatch):
    """The tell blocks until the test lets it go: the result was answered already, and the other run's robot is served meanwhile."""
    in_tell, let_go = threading.Event(), threading.Event()
    told = BitStringGA.tell

    def stuck_tell(self, evaluations):
        in_tell.set()
        assert let_go.wait(60), "the test never let the tell go"
        return told(self, evaluations)

    monkeypatch.setattr(BitStringGA, "tell", stuck_tell)
    operator = {"Authorization": f"Bearer {OPERATOR_TOKEN}"}
    with LiveServer(settings) as server, httpx.Client(base_url=server.url, timeout=30) as http:
        tokens = {}
        for name, kind in (("rcx-1", "rcx-wallfollower"), ("fn-1", "function-nd")):
            response = http.post("/api/v1/robots", json={"name": name, "kind": kind, "robot_class": "simulated"}, headers=operator)
            assert response.status_code == 201, response.text
            tokens[name] = {"Authorization": f"Bearer {response.json()['token']}"}
        stuck_run = http.post("/api/v1/runs", json={**GA_RUN, "ga": {"population_size": 2, "generations": 3}}, headers=operator).json()["id"]
        other = {"robot_kind": "function-nd", "kind_options": {"dimension": 3}, "optimizer": "cmaes", "cmaes": {"popsize": 4, "max_generations": 10}, "noise": "off"}
        assert http.post("/api/v1/runs", json=other, headers=operator).status_code == 201
        for _ in range(2):
            lease = http.post("/api/v1/leases", headers=tokens["rcx-1"]).json()
            result = http.post(f"/api/v1/leases/{lease['lease_id']}/result", json={"fitness": 5.0, "raw": {}}, headers=tokens["rcx-1"])
            assert result.status_code == 200, result.text  # answered, whatever the conductor does next
        assert in_tell.wait(30), "the generation's last result did not reach the optimizer"
        try:
            # The optimizer is inside tell now: the other run's robot leases and reports all the same.
            for _ in range(3):
                lease = http.post("/api/v1/leases", headers=tokens["fn-1"])
                assert lease.status_code == 200, lease.text
                done = http.post(f"/api/v1/leases/{lease.json()['lease_id']}/result", json={"fitness": 1.0, "raw": {}}, headers=tokens["fn-1"])
                assert done.status_code == 200, done.text
            # The stuck run's robot is told a trial is coming, not that the run is idle.
            waiting = http.post("/api/v1/leases", headers=tokens["rcx-1"])
            assert waiting.status_code == 204 and waiting.headers.get("Retry-After") == "1"
            assert http.get(f"/api/v1/runs/{stuck_run}", headers=operator).json()["generation"] == 0
        finally:
            let_go.set()
        for _ in range(100):  # the conductor finishes the tell and breeds generation 1
            lease = http.post("/api/v1/leases", headers=tokens["rcx-1"])
            if lease.status_code == 200:
                break
            threading.Event().wait(0.1)
        assert lease.status_code == 200 and lease.json()["run_id"] == stuck_run
        assert http.get(f"/api/v1/runs/{stuck_run}", headers=operator).json()["generation"] == 1


def test_an_idle_robot_gets_no_retry_hint(api):
    token = api.register_robot("r1")
    response = api.lease(token)
    assert response.status_code == 204 and "Retry-After" not in response.headers


def test_one_conductor_at_a_time_a_run_claimed_elsewhere_is_left_to_its_claimant(database_url, store):
    if store != "postgresql":
        pytest.skip("across servers only PostgreSQL: a SQLite store has one server, whose per-run lock is the claim")
    db = _database(database_url)
    other_server = Database(database_url)
    try:
        with db.write() as session:
            robot_id = register_robot(session, "r1", "rcx-wallfollower")[0].id
            run_id = runs.create_run(session, parse_run_config(GA_RUN), default_max_attempts=3).id
        for _ in range(4):
            _measure_one(db, robot_id)
        here = conductor.Conductor(db)  # not started: the test calls it
        with other_server.write_engine.connect() as claimant:
            locked = claimant.execute(text("SELECT pg_try_advisory_lock(:c, :r)"), {"c": conductor.CONDUCTOR_LOCK_CLASS, "r": run_id}).scalar()
            claimant.commit()
            assert locked
            here.conduct([run_id])
            assert conductor.is_due(db, run_id) and _generation_of(db, run_id)[0] == 0  # left to the other server
            claimant.execute(text("SELECT pg_advisory_unlock(:c, :r)"), {"c": conductor.CONDUCTOR_LOCK_CLASS, "r": run_id})
            claimant.commit()
        here.conduct([run_id])
        assert not conductor.is_due(db, run_id) and _generation_of(db, run_id)[0] == 1
    finally:
        other_server.dispose()
        db.dispose()


def test_a_runs_claim_has_one_waiter_at_most_and_a_request_that_finds_one_leaves_it_the_run(database_url, monkeypatch):
    """Beside a slow conducting, each result's after-response conducting used to park a request thread on the claim (39 of 40).

    The holder has conducted and still holds the claim when a third request
    marks the run due again, as a result would, and finds the waiter: it
    leaves the run, and the mark is conducted all the same.
    """
    db = _database(database_url)
    in_conducting, let_go = threading.Event(), threading.Event()
    threads: list[threading.Thread] = []
    try:
        robot_id, run_id = _robot_and_run(db, "r1", "rcx-wallfollower", GA_RUN)
        for _ in range(4):
            _measure_one(db, robot_id)
        assert conductor.is_due(db, run_id)
        real_conduct_run = conductor.conduct_run
        conducted = []

        def slow_conduct_run(db_, run_id_):
            did = real_conduct_run(db_, run_id_)
            conducted.append(did)
            if not in_conducting.is_set():  # the first conducting is done; its thread keeps the claim a while
                in_conducting.set()
                assert let_go.wait(60), "the test never let the conducting go"
            return did

        monkeypatch.setattr(conductor, "conduct_run", slow_conduct_run)
        here = conductor.Conductor(db)  # not started: the test calls it
        holder = threading.Thread(target=here.conduct, args=([run_id],))
        threads.append(holder)
        holder.start()
        assert in_conducting.wait(30)
        waiter = threading.Thread(target=here.conduct, args=([run_id],))
        threads.append(waiter)
        waiter.start()
        for _ in range(300):  # until the waiter is blocked on the claim
            if run_id in here._claim_waited:
                break
            threading.Event().wait(0.01)
        assert run_id in here._claim_waited
        assert not conductor.is_due(db, run_id) and _generation_of(db, run_id)[0] == 1  # the holder's conducting is committed
        with db.write() as session:  # a new mark, after the holder's conducting: only a later reader of it can conduct it
            run_rows.mark_due(session, session.get(Run, run_id))
        third = threading.Thread(target=here.conduct, args=([run_id],))
        third.start()
        third.join(10)
        assert not third.is_alive(), "a third request waited on the claim beside the waiter"
        assert conductor.is_due(db, run_id) and conducted == [True]  # left to the waiter: not conducted by the third request
        let_go.set()
        for thread in threads:
            thread.join(30)
        assert not any(thread.is_alive() for thread in threads)
        assert not conductor.is_due(db, run_id) and _generation_of(db, run_id)[0] == 1
        assert here._claim_waited == set() and conducted.count(True) == 2, conducted  # the first generation's, then the new mark's
    finally:
        let_go.set()
        for thread in threads:
            thread.join(30)
        db.dispose()


def test_estimates_are_computed_once_per_set_of_trials(database_url, monkeypatch):
    from server.service import estimates

    calls = []
    computed = estimates.estimate_genomes
    monkeypatch.setattr(estimates, "estimate_genomes", lambda *a, **k: calls.append(1) or computed(*a, **k))
    db = _database(database_url)
    try:
        with db.write() as session:
            robot_id = register_robot(session, "r1", "rcx-wallfollower")[0].id
            config = {**GA_RUN, "noise": {"select_on": "estimate", "estimate": "shrunk", "remeasure_per_generation": 1}}
            run_id = runs.create_run(session, parse_run_config(config), default_max_attempts=3).id
        for _ in range(4):
            _measure_one(db, robot_id)
        calls.clear()
        conductor.conduct_due_runs(db)
        # The tell and the re-measurement's ranking ask for the same estimates: one fit serves both (and the rehearsal).
        assert len(calls) == 1
        with db.read() as session:
            estimates.run_estimates(session, session.get(Run, run_id))
        assert len(calls) == 1  # the page's view of the same trials: no new fit
    finally:
        db.dispose()


def test_the_optimizers_state_grows_by_rows_and_a_rebuild_from_the_last_snapshot_is_the_live_optimizer(database_url):
    """A steady-state run: each conducting appends its ask and tell; the state is written whole every SNAPSHOT_EVERY_OPS operations."""
    from server.service.optimizer_store import SNAPSHOT_EVERY_OPS, rebuild_optimizer

    db = _database(database_url)
    try:
        config = {"optimizer": "steady-state", "robot_kind": "biped-walk", "seed": 3, "steady_state": {"population_size": 6, "max_evaluations": 200}}
        robot_id, run_id = _robot_and_run(db, "b1", "biped-walk", config)
        snapshots = set()
        for k in range(60):
            _measure_one(db, robot_id, fitness=float(k % 7))
            conductor.conduct_due_runs(db)
            with db.read() as session:
                run = session.get(Run, run_id)
                snapshots.add(run.optimizer_snapshot_seq)
                assert run.optimizer_seq - run.optimizer_snapshot_seq < SNAPSHOT_EVERY_OPS
        with db.read() as session:
            run = session.get(Run, run_id)
            ops = session.scalar(text("SELECT count(*) FROM optimizer_ops WHERE run_id = :r"), {"r": run_id})
            assert ops == run.optimizer_seq and ops >= 2 * 60 - 6  # a tell and an ask per result once breeding runs
            assert len(snapshots) >= 2  # written whole now and then, not after every result
            live = db.optimizer_cache.peek((run_id, run.optimizer_state_id))
            assert live is not None
            assert rebuild_optimizer(session, run).state_dict() == live.state_dict()
    finally:
        db.dispose()


def test_a_replayed_ask_that_does_not_match_the_journal_is_refused_with_the_reason(database_url):
    from server.service.optimizer_store import rebuild_optimizer
    from server.store.models import OptimizerOp

    db = _database(database_url)
    try:
        robot_id, run_id = _robot_and_run(db, "r1", "rcx-wallfollower", GA_RUN)
        for _ in range(4):
            _measure_one(db, robot_id)
        conductor.conduct_due_runs(db)
        with db.write() as session:  # a journal that another optimizer wrote: its ask gave other numbers
            for row in session.query(OptimizerOp).filter(OptimizerOp.run_id == run_id):
                if "ask" in row.op:
                    row.op = {"ask": 1, "first": 99, "count": 4}
        with db.read() as session:
            with pytest.raises(RuntimeError, match="replaying the optimizer's journal"):
                rebuild_optimizer(session, session.get(Run, run_id))
    finally:
        db.dispose()


GP_RUN = {"optimizer": "gp-bo", "robot_kind": "function-nd", "kind_options": {"function": "sphere", "dimension": 2},
          "gp_bo": {"max_evaluations": 12, "initial_samples": 4, "random_candidates": 64, "local_candidates": 16}, "seed": 5}


def test_a_slow_tell_optimizer_is_told_what_was_rehearsed_and_results_landing_meanwhile_wait_for_the_next_round(database_url):
    """gp-bo declares slow_tell: a result that lands between the rehearsal and the write is not told under the write lock."""
    db = _database(database_url)
    try:
        robot_ids = []
        with db.write() as session:
            robot_ids = [register_robot(session, name, "function-nd")[0].id for name in ("r1", "r2")]
            run_id = runs.create_run(session, parse_run_config(GP_RUN), default_max_attempts=3).id
        _measure_one(db, robot_ids[0], 0.5)
        with db.read() as session:  # the conductor's rehearsal, on a snapshot: one result to tell
            plan = conductor.telling.rehearse_tell(session, session.get(Run, run_id), db.optimizer_cache, keep_original=True)
        assert plan is not None and len(plan.batches) == 1
        _measure_one(db, robot_ids[1], 0.25)  # lands meanwhile
        with db.write() as session:
            run = session.get(Run, run_id)
            run.due_at = None
            conductor.telling.apply_landed_results(session, run)
            conductor.telling.advance_step(session, run, plan, strict=True)  # no TellNotRehearsed: the rest waits
        with db.read() as session:
            told = session.scalars(select_told(run_id)).all()
            assert told == [True, False, False, False], "only the rehearsed result was told"
            assert session.get(Run, run_id).due_at is not None, "the run stays due for the result that landed meanwhile"
        assert conductor.conduct_due_runs(db) >= 1
        with db.read() as session:
            assert session.scalars(select_told(run_id)).all()[:2] == [True, True]
    finally:
        db.dispose()


def select_told(run_id: int):
    from sqlalchemy import select

    return select(Individual.told).where(Individual.run_id == run_id).order_by(Individual.number)
