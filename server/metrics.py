"""Prometheus metrics at ``/metrics`` (prometheus-client), one registry per app.

Two sources, chosen per metric for what stays true with several servers:

* **From the database, at scrape time** (every server reports the fleet's
  figure, so a scrape of any one is right): queue depth per robot kind,
  leases in flight, and the leases ended so far by how they ended —
  results, robot-reported failures and expiries.  These are counts of
  rows, exposed as gauges (queue, in flight) and counters (ended leases:
  rows are never deleted, so the count only grows).
* **In this process** (sum them over the servers): request latency by route
  and the duration of the trials whose results this process recorded.

A robot's failure reason is free text, so failures are not labelled by it
(unbounded label values would swamp Prometheus); ``trial_events`` keeps the
reasons.
"""

from __future__ import annotations

import time
from typing import Iterable

from prometheus_client import CollectorRegistry, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector
from sqlalchemy import func, select
from starlette.types import ASGIApp, Receive, Scope, Send

from server.store.db import Database
from server.store.models import Lease, Trial
from server.store.states import LeaseState, TrialState

# A real trial is seconds to minutes (50 s on an RCX); simulated ones far less.
TRIAL_SECONDS_BUCKETS = (0.1, 0.5, 1, 2, 5, 10, 20, 30, 60, 120, 300, 600, 1800)
REQUEST_SECONDS_BUCKETS = (0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1, 2, 5)
# One conducting: a few ms for a GA generation of 10, seconds for a model-based optimizer's tell.
CONDUCTING_SECONDS_BUCKETS = (0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 1, 2, 5, 10, 30)


class StoreCollector(Collector):
    """Queue depth, leases in flight and ended leases, counted in the database at each scrape."""

    def __init__(self, db: Database) -> None:
        self.db = db

    def collect(self) -> Iterable:
        queued = GaugeMetricFamily("evohil_queue_depth", "trials waiting for a robot, by robot kind", labels=["kind"])
        in_flight = GaugeMetricFamily("evohil_leases_in_flight", "leases active now (a robot is running the trial)")
        ended = CounterMetricFamily("evohil_leases_ended", "leases ended so far, by how: result, failure (robot-reported) or expired", labels=["outcome"])
        with self.db.read() as session:
            for kind, count in session.execute(select(Trial.robot_kind, func.count()).where(Trial.state == TrialState.QUEUED).group_by(Trial.robot_kind)):
                queued.add_metric([kind], count)
            states = dict(session.execute(select(Lease.state, func.count()).group_by(Lease.state)).all())
        in_flight.add_metric([], states.get(LeaseState.ACTIVE, 0))
        for outcome, state in (("result", LeaseState.COMPLETED), ("failure", LeaseState.FAILED), ("expired", LeaseState.EXPIRED)):
            ended.add_metric([outcome], states.get(state, 0))
        yield queued
        yield in_flight
        yield ended


class Metrics:
    def __init__(self, db: Database) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        self.registry.register(StoreCollector(db))
        self.trial_seconds = Histogram(
            "evohil_trial_duration_seconds", "lease grant to result, for results this server recorded", buckets=TRIAL_SECONDS_BUCKETS, registry=self.registry
        )
        self.request_seconds = Histogram(
            "evohil_request_duration_seconds", "request latency by route template, method and status class",
            labelnames=["route", "method", "status"], buckets=REQUEST_SECONDS_BUCKETS, registry=self.registry,
        )
        self.conducting_seconds = Histogram(
            "evohil_conducting_seconds", "one advance of a run by this server's conductor (rehearsed tell, then the write transaction)",
            buckets=CONDUCTING_SECONDS_BUCKETS, registry=self.registry,
        )


class RequestTimer:
    """ASGI middleware: every HTTP request's latency, labelled by the route's template (bounded), not its raw path."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = {"code": 500}

        async def record_status(message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, record_status)
        finally:
            metrics: Metrics | None = getattr(scope["app"].state, "metrics", None) if "app" in scope else None
            route = scope.get("route")
            if metrics is not None:
                template = getattr(route, "path", None) or "unmatched"
                metrics.request_seconds.labels(template, scope["method"], f"{status['code'] // 100}xx").observe(time.perf_counter() - started)
