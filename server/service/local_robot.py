"""A robot in this process: lease every queued trial of a kind, measure it with a function, record the result.

No HTTP and no daemon: the same queue and run-service calls the API makes,
one transaction each.  The benchmarks and the golden-figure checks use it to
run whole evolutions fast and deterministically (one robot, trials in queue
order).
"""

from __future__ import annotations

from typing import Any, Callable

from server.schemas import TrialResult
from server.service import queue
from server.service.runs import run_kind
from server.store.db import Database
from server.store.models import Robot, utcnow

# (genome in the kind's JSON form, the trial's seed, its length in seconds) -> fitness
Measure = Callable[[Any, int, float], float]


def measure_queued_trials(db: Database, robot_id: int, measure: Measure, after_each: Callable[[], None] | None = None) -> int:
    """Measure until the queue has nothing for this robot; returns the number of trials measured."""
    policy = queue.QueuePolicy(lease_seconds=3600)
    measured = 0
    while True:
        with db.write() as session:
            leased = queue.lease_next_trial(session, session.get(Robot, robot_id), policy, utcnow())
            if leased is None:
                return measured
            lease_id = leased.lease.id
            trial = (run_kind(leased.run).genome_value(leased.individual.genome), leased.trial.trial_seed, leased.trial.trial_seconds)
        fitness = measure(*trial)
        with db.write() as session:
            queue.record_result(session, session.get(Robot, robot_id), lease_id, TrialResult(fitness=float(fitness)), utcnow())
        measured += 1
        if after_each is not None:
            after_each()
