"""A robot in this process: lease every queued trial of a kind, measure it with a function, record the result.

No HTTP and no daemon: the same queue and run-service calls the API makes,
one transaction each, and the conductor's work right after each result.  The benchmarks and the golden-figure checks use it to
run whole evolutions fast and deterministically (one robot, trials in queue
order).
"""

from __future__ import annotations

from typing import Any, Callable

from server.schemas import TrialResult
from server.service import queue
from server.service import results
from server.service.conductor import conduct_due_runs
from server.service.robots import mark_robot_seen
from server.store.db import Database
from server.store.models import utcnow

# (genome in the kind's JSON form, the trial's seed, its length in seconds) -> fitness
Measure = Callable[[Any, int, float], float]


def measure_queued_trials(db: Database, robot_id: int, measure: Measure, after_each: Callable[[], None] | None = None) -> int:
    """Measure until the queue has nothing for this robot; returns the number of trials measured."""
    return measure_round_robin(db, [(robot_id, measure)], after_each)


def measure_round_robin(db: Database, robots: list[tuple[int, Measure]], after_each: Callable[[], None] | None = None) -> int:
    """Several robots take turns, one trial each, until none of them gets a trial; returns the trials measured.

    Each robot measures with its own function, so simulated robots can
    differ (sim_fallback/maze/drift.py).
    """
    policy = queue.QueuePolicy(lease_seconds=3600)
    measured = 0
    while True:
        leased_any = False
        for robot_id, measure in robots:
            with db.write() as session:
                now = utcnow()
                leased = queue.lease_next_trial(session, mark_robot_seen(session, robot_id, now), policy, now)
                if leased is None:
                    continue
                lease_id = leased.lease_id
                trial = (leased.run_kind.genome_value(leased.genome), leased.trial_seed, leased.trial_seconds)
            leased_any = True
            fitness = measure(*trial)
            with db.write() as session:
                now = utcnow()
                results.record_result(session, mark_robot_seen(session, robot_id, now), lease_id, TrialResult(fitness=float(fitness)), now)
            conduct_due_runs(db)  # as a server's conductor would, right after the result
            measured += 1
            if after_each is not None:
                after_each()
        if not leased_any:
            return measured
