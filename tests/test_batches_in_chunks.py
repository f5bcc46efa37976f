"""A batch bigger than one write transaction stores is stored a chunk a transaction (issue 25), on SQLite and PostgreSQL.

Storing a 10,000-individual generation in one transaction held SQLite's
write lock for 1.5 s, and every robot's lease waited behind it.  Each test
pins one promise: robots lease between the chunks, the run is exactly the
run stored in one piece, a restart or a SIGKILL mid-way stores the same
candidates from where it stopped, and a cancelled run stores no more.
"""

from __future__ import annotations

import time

import pytest
from sqlalchemy import select

from conftest import STORES
from evolution.bitstring_ga import BitStringGA
from evohil.operator_client import OperatorClient
from processes import OPERATOR_TOKEN, ServerProcess, sql, wait_for
from robot_kinds import get_kind
from server.schemas import TrialResult, parse_run_config
from server.service import batches, conductor, optimizer_store, queue, results, runs
from server.service.robots import mark_robot_seen, register_robot
from server.store.db import Database
from server.store.migrate import upgrade
from server.store.models import Individual, OptimizerOp, Run, Trial, utcnow

pytestmark = pytest.mark.parametrize("store", STORES, indirect=True)

CHUNK = 3
GA_RUN = {"robot_kind": "rcx-wallfollower", "ga": {"population_size": 8, "generations": 3}, "noise": "off", "seed": 5}
POLICY = queue.QueuePolicy(lease_seconds=600)


def _database(database_url: str) -> Database:
    upgrade(database_url)
    return Database(database_url)


def _create(db: Database, config: dict = GA_RUN) -> tuple[int, int]:
    with db.write() as session:
        robot_id = register_robot(session, f"r{time.monotonic_ns()}", "rcx-wallfollower")[0].id
        return robot_id, runs.create_run(session, parse_run_config(config), default_max_attempts=3).id


def _stored(db: Database, run_id: int) -> list[tuple]:
    """Every individual with its first trial's seed, in the optimizer's order."""
    with db.read() as session:
        rows = session.execute(
            Individual.__table__.select()
            .with_only_columns(Individual.number, Individual.generation, Individual.genome, Individual.operator, Trial.trial_seed)
            .join_from(Individual, Trial, Trial.individual_id == Individual.id)
            .where(Individual.run_id == run_id)
            .order_by(Individual.number, Trial.id)
        )
        return [tuple(row) for row in rows]


def _storing(db: Database, run_id: int) -> tuple[int | None, int | None]:
    with db.read() as session:
        run = session.get(Run, run_id)
        return run.storing_ask_first, run.storing_ask_count


def _lease(db: Database, robot_id: int):
    """The robot's next trial, as the lease request takes it (None: nothing queued)."""
    with db.write() as session:
        now = utcnow()
        return queue.lease_next_trial(session, mark_robot_seen(session, robot_id, now), POLICY, now)


def _post(db: Database, robot_id: int, leased) -> None:
    """The trial's result, as the result request stores it, with no conductor behind it; fitness: the genome's ones."""
    with db.write() as session:
        now = utcnow()
        fitness = float(leased.genome.count("1"))
        results.record_result(session, mark_robot_seen(session, robot_id, now), leased.lease_id, TrialResult(fitness=fitness), now)


def _run_to_the_end(db: Database, robot_id: int, run_id: int) -> None:
    """Lease and post every trial, conducting after each result."""
    for _ in range(200):
        conductor.conduct_due_runs(db)
        if (leased := _lease(db, robot_id)) is None:
            break
        _post(db, robot_id, leased)
    with db.read() as session:
        assert session.get(Run, run_id).state.is_finished()


def test_robots_lease_between_the_chunks_and_the_run_is_the_one_stored_in_one_piece(database_url, monkeypatch):
    db = _database(database_url)
    try:
        whole_robot, whole = _create(db)  # 8 candidates, fewer than the chunk: stored in one piece
        _run_to_the_end(db, whole_robot, whole)

        monkeypatch.setattr(batches, "STORED_PER_TRANSACTION", CHUNK)
        robot_id, run_id = _create(db)
        assert len(_stored(db, run_id)) == CHUNK and _storing(db, run_id) == (0, 8)
        assert conductor.is_due(db, run_id), "the conductor is to store the rest"
        leased = _lease(db, robot_id)  # before the rest is stored
        assert leased is not None and leased.run_id == run_id
        with db.read() as session:
            assert batches.storing_progress(session, session.get(Run, run_id)) == (CHUNK, 8)
            assert batches.unstored_candidates(session, session.get(Run, run_id)) == 8 - CHUNK

        assert conductor.conduct_run(db, run_id)
        assert len(_stored(db, run_id)) == 2 * CHUNK and _storing(db, run_id) == (0, 8)
        assert conductor.conduct_run(db, run_id)
        assert len(_stored(db, run_id)) == 8 and _storing(db, run_id) == (None, None)

        _post(db, robot_id, leased)
        _run_to_the_end(db, robot_id, run_id)
        # Every generation after the first was stored in chunks too, and all of it is the same run.
        assert _stored(db, run_id) == _stored(db, whole)
        assert len(_stored(db, run_id)) == 8 * 3
    finally:
        db.dispose()


def test_a_restart_mid_way_stores_the_same_candidates_from_where_it_stopped(database_url, monkeypatch):
    """The new process has none of the first one's memory: it asks the rebuilt optimizer again, and no snapshot came after the ask."""
    monkeypatch.setattr(batches, "STORED_PER_TRANSACTION", CHUNK)
    monkeypatch.setattr(optimizer_store, "SNAPSHOT_EVERY_OPS", 1)  # a snapshot at every save that may take one
    db = _database(database_url)
    try:
        steady_robot, steady = _create(db)
        _run_to_the_end(db, steady_robot, steady)

        robot_id, run_id = _create(db)
        for generation in range(3):
            db.dispose()
            db = _database(database_url)  # a restart after the batch's first chunk
            with db.read() as session:
                run = session.get(Run, run_id)
                assert run.storing_ask_first == 8 * generation and run.optimizer_snapshot_seq < run.optimizer_seq, "snapshot after the ask"
            while conductor.is_due(db, run_id) and _storing(db, run_id)[0] is not None:
                conductor.conduct_run(db, run_id)
            for _ in range(8):  # the generation's results, with no conductor behind them
                _post(db, robot_id, _lease(db, robot_id))
            conductor.conduct_run(db, run_id)  # it tells and asks, and stores the next batch's first chunk only
        assert _stored(db, run_id) == _stored(db, steady)
    finally:
        db.dispose()


def test_a_run_cancelled_while_its_batch_is_stored_stores_no_more(database_url, monkeypatch):
    monkeypatch.setattr(batches, "STORED_PER_TRANSACTION", CHUNK)
    db = _database(database_url)
    try:
        _robot_id, run_id = _create(db)
        with db.write() as session:
            runs.cancel_run(session, run_id)
        conductor.conduct_due_runs(db)
        assert len(_stored(db, run_id)) == CHUNK and _storing(db, run_id) == (None, None)
        assert not conductor.is_due(db, run_id)
    finally:
        db.dispose()


def test_a_journal_that_does_not_give_the_same_candidates_again_ends_the_run_with_the_reason(database_url, monkeypatch):
    monkeypatch.setattr(batches, "STORED_PER_TRANSACTION", CHUNK)
    db = _database(database_url)
    try:
        _robot_id, run_id = _create(db)
        with db.write() as session:  # the first ask's record no longer matches what the optimizer asks
            op = session.scalar(select(OptimizerOp).where(OptimizerOp.run_id == run_id, OptimizerOp.seq == 1))
            op.op = {**op.op, "first": 1000}
        db.dispose()
        db = _database(database_url)  # no candidates in memory: they are asked again
        conductor.conduct_due_runs(db)
        with db.read() as session:
            run = session.get(Run, run_id)
            assert run.state.value == "failed" and "failed while its batch was stored" in run.end_reason, run.end_reason
            assert run.storing_ask_first is None
        assert len(_stored(db, run_id)) == CHUNK
    finally:
        db.dispose()


def test_the_first_batch_is_checked_against_the_budget_whole(database_url, monkeypatch):
    monkeypatch.setattr(batches, "STORED_PER_TRANSACTION", CHUNK)
    db = _database(database_url)
    try:
        with pytest.raises(runs.InvalidInput, match="its first batch alone needs 8"):
            _create(db, {**GA_RUN, "max_real_trials": 6})
        with db.read() as session:
            assert session.query(Run).count() == 0, "a refused run leaves nothing"
    finally:
        db.dispose()


POPULATION = 10_000  # the most a run may have: 20 chunks, about 0.8 s of storing on SQLite here, long enough to be killed inside


@pytest.mark.e2e
def test_a_sigkill_while_a_big_batch_is_stored_loses_nothing_and_the_restart_stores_the_rest(tmp_path, database_url):
    server = ServerProcess(tmp_path, database_url)
    server.start()
    try:
        operator = OperatorClient(server.url, OPERATOR_TOKEN)
        config = {"ga": {"population_size": POPULATION, "generations": 2}, "noise": "off", "seed": 3}
        run_id = operator.create_run(config)["id"]
        operator.close()
        count = "select count(*) from individuals where run_id = ?"
        wait_for(lambda: sql(server.database_url, count, run_id)[0][0] > batches.STORED_PER_TRANSACTION, timeout=60, what="a chunk after the first")
        server.kill()
        stored_at_kill = sql(server.database_url, count, run_id)[0][0]
        assert stored_at_kill < POPULATION, "killed after the storing ended: the test kills too late"
        assert stored_at_kill % batches.STORED_PER_TRANSACTION == 0, "a chunk half stored"
        assert sql(server.database_url, "select count(*) from trials where run_id = ?", run_id) == [(stored_at_kill,)]

        server.start()
        wait_for(lambda: sql(server.database_url, "select storing_ask_first from runs where id = ?", run_id) == [(None,)], timeout=120, what="the rest stored")
        kind = get_kind("rcx-wallfollower")
        expected = [c.genome for c in BitStringGA(parse_run_config(config).ga, kind.genome_space({}), kind.direction({}), 3).ask(POPULATION)]
        stored = sql(server.database_url, "select genome from individuals where run_id = ? order by number", run_id)
        space = kind.genome_space({})
        assert [space.key(space.validate(genome)) for genome in expected] == [genome for (genome,) in stored]
        seeds = sql(server.database_url, "select count(*), count(distinct trial_seed) from trials where run_id = ?", run_id)
        assert seeds == [(POPULATION, POPULATION)], "one trial each, each with its own start pose"
    finally:
        server.stop()
