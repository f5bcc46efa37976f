"""A run's optimizer in the database: a snapshot now and then, and every ask and tell since as a row (issue 25).

Saving the whole ``state_dict()`` after every tell rewrote 1.4 MB per
result for a steady-state run of 400 FSMs.  Now each conducting appends
the asks and tells it made (``optimizer_ops``: a few hundred bytes), and
the state is written whole only every SNAPSHOT_EVERY_OPS operations.  The
optimizer is rebuilt by loading the last snapshot and replaying the
operations after it, which the seam's rules make exact: ``from_state_dict``
gives an optimizer whose every future ask equals the original's, and
randomness comes only from the seed (evolution/optimizer.py).  A
replayed ask that does not give the candidates the journal recorded raises,
and the run ends with the reason.

The live optimizer stays in the database handle's cache, keyed by a random
id written with each save (``runs.optimizer_state_id``), so the rebuild
runs only after a restart, on another server of a fleet, or when the cache
lost it.
"""

from __future__ import annotations

import uuid
from typing import Any, Iterable, Sequence

from sqlalchemy import insert, select
from sqlalchemy.orm import Session

from robot_kinds import get_kind
from evolution.optimizer import Candidate, Evaluation, Optimizer
from evolution.registry import optimizer_class
from server.store.models import OptimizerOp, Run

OPTIMIZER_CACHE_KEY = "optimizer_cache"
# Operations between snapshots: a rebuild replays at most this many (a steady-state
# run's ask or tell is a few ms; a model-based optimizer's tell may be seconds).
SNAPSHOT_EVERY_OPS = 64


class JournaledOptimizer:
    """An optimizer whose asks and tells are written down, for ``save_optimizer`` to append.

    Anything else (``stop()``, ``generation``, ...) is the optimizer's own.
    """

    def __init__(self, optimizer: Optimizer, ops: list[dict[str, Any]] | None = None) -> None:
        self.optimizer = optimizer
        self.ops: list[dict[str, Any]] = list(ops or [])
        self.last_asked: list[Candidate] = []

    def ask(self, n: int) -> list[Candidate]:
        asked = self.optimizer.ask(n)
        self.ops.append(ask_op(n, asked))
        self.last_asked = asked
        return asked

    def tell(self, results: Sequence[Evaluation]) -> None:
        self.optimizer.tell(results)
        self.ops.append(tell_op(results))

    def __getattr__(self, name: str) -> Any:
        return getattr(self.optimizer, name)


def ask_op(n: int, asked: Sequence[Candidate]) -> dict[str, Any]:
    return {"ask": n, "first": asked[0].number if asked else None, "count": len(asked)}


def tell_op(results: Sequence[Evaluation]) -> dict[str, Any]:
    return {"tell": [[r.number, r.fitness] for r in results]}


def replay(optimizer: Optimizer, op: dict[str, Any]) -> None:
    if "tell" in op:
        optimizer.tell([Evaluation(int(number), fitness) for number, fitness in op["tell"]])
        return
    asked = optimizer.ask(op["ask"])
    got = {"first": asked[0].number if asked else None, "count": len(asked)}
    if got != {"first": op["first"], "count": op["count"]}:
        raise RuntimeError(f"replaying the optimizer's journal: ask({op['ask']}) gave {got}, the journal recorded {op}")


def load_optimizer(session: Session, run: Run, cache: Any = None) -> Optimizer:
    """The run's optimizer as of its last save: the live one from ``cache`` (the session's if None), else rebuilt."""
    cache = session.info.get(OPTIMIZER_CACHE_KEY) if cache is None else cache
    key = (run.id, run.optimizer_state_id)
    optimizer = cache.take(key) if cache is not None and run.optimizer_state_id is not None else None
    if optimizer is None:
        optimizer = rebuild_optimizer(session, run)
    return optimizer


def rebuild_optimizer(session: Session, run: Run) -> Optimizer:
    """From the last snapshot and the operations after it, ignoring every cache."""
    optimizer = _from_snapshot(run)
    for op in _ops_since_snapshot(session, run):
        replay(optimizer, op)
    return optimizer


def _from_snapshot(run: Run) -> Optimizer:
    return optimizer_class(run.optimizer).from_state_dict(run.optimizer_state, get_kind(run.robot_kind).genome_space(run.config.get("kind_options", {})))


def _ops_since_snapshot(session: Session, run: Run) -> Iterable[dict[str, Any]]:
    return session.scalars(
        select(OptimizerOp.op).where(OptimizerOp.run_id == run.id, OptimizerOp.seq > run.optimizer_snapshot_seq).order_by(OptimizerOp.seq)
    )


def save_optimizer(session: Session, run: Run, optimizer: JournaledOptimizer) -> None:
    """Append what it was asked and told in this transaction; a whole snapshot once enough has piled up.

    Not while a batch is being stored in chunks (``runs.storing_ask_first``):
    the rest of it is asked again from the journal after a crash, so the
    snapshot must come from before that ask.
    """
    if optimizer.ops:
        session.execute(insert(OptimizerOp), [{"run_id": run.id, "seq": run.optimizer_seq + 1 + k, "op": op} for k, op in enumerate(optimizer.ops)])
        run.optimizer_seq += len(optimizer.ops)
    storing = run.storing_ask_first is not None
    if not storing and run.optimizer_seq - run.optimizer_snapshot_seq >= SNAPSHOT_EVERY_OPS:
        run.optimizer_state = optimizer.optimizer.state_dict()
        run.optimizer_snapshot_seq = run.optimizer_seq
    run.optimizer_state_id = uuid.uuid4().hex
    cache = session.info.get(OPTIMIZER_CACHE_KEY)
    if cache is not None:
        cache.put((run.id, run.optimizer_state_id), optimizer.optimizer)
        if storing and optimizer.last_asked and optimizer.last_asked[0].number == run.storing_ask_first:
            cache.put(_asked_key(run), optimizer.last_asked)


def _asked_key(run: Run) -> tuple:
    # The state id is new with every save, so an ask rolled back (a refused run whose id is reused) is never found.
    return (run.id, run.optimizer_state_id, "asked")


def asked_candidates(session: Session, run: Run) -> list[Candidate]:
    """The candidates of the ask being stored in chunks: kept from the ask, else asked again of the rebuilt optimizer.

    Asked again, they are the same candidates (the seam's replay rule); the
    snapshot is from before the ask (``save_optimizer``).
    """
    cache = session.info.get(OPTIMIZER_CACHE_KEY)
    asked = cache.peek(_asked_key(run)) if cache is not None else None
    if asked is not None:
        return asked
    optimizer = _from_snapshot(run)
    for op in _ops_since_snapshot(session, run):
        if "ask" in op and op["first"] == run.storing_ask_first:
            asked = optimizer.ask(op["ask"])
            if len(asked) != run.storing_ask_count or asked[0].number != run.storing_ask_first:
                raise RuntimeError(f"asking the optimizer again for the batch being stored: ask({op['ask']}) gave {len(asked)} from {asked[0].number if asked else None}, the journal recorded {op}")
            if cache is not None:
                cache.put(_asked_key(run), asked)
            return asked
        replay(optimizer, op)
    raise RuntimeError(f"the optimizer's journal has no ask of candidate {run.storing_ask_first} after its snapshot")


def forget_asked(session: Session, run: Run) -> None:
    cache = session.info.get(OPTIMIZER_CACHE_KEY)
    if cache is not None:
        cache.take(_asked_key(run))
