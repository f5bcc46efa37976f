"""The FastAPI application: wiring and the lease reaper (the error mapping is server/api/errors.py)."""

from __future__ import annotations

import contextlib
import datetime as dt
import logging
import threading
from typing import Callable

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, PlainTextResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from server import schemas
from server.api import kinds, leases, pages, robots, runs
from server.api.deps import robot_request_refusal
from server.api.errors import ANY_REQUEST, install_error_handlers, refusals_are_json
from server.api.limits import AllowedMethods, BodySizeLimit, SecurityHeaders
from server.metrics import Metrics, RequestTimer
from server.service import optimizer_worker
from server.service.conductor import ConductAfterResponse, Conductor
from server.service.queue import QueuePolicy
from server.service.expiry import grant_restart_grace, reap_expired_leases, same_name_connected
from server.service.tokens import hash_token
from server.settings import Settings
from server.store import migrate
from server.store.db import Database
from server.store.models import utcnow
from server.version import __version__

log = logging.getLogger("evohil.server")

class LeaseReaper:
    """Expires leases whose robots went silent, even when no robot is asking for work."""

    def __init__(self, db: Database, interval_seconds: float, clock: Callable[[], dt.datetime]) -> None:
        self._db, self._interval, self._clock = db, interval_seconds, clock
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="lease-reaper", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def _loop(self) -> None:
        while not self._stop.wait(self._interval):
            try:
                with self._db.write() as session:
                    reaped = reap_expired_leases(session, self._clock())
                if reaped:
                    log.info("expired %d lease(s)", reaped)
            except Exception:  # keep reaping; one bad pass must not stop expiry for good
                log.exception("lease reaper pass failed")


def create_app(settings: Settings | None = None, clock: Callable[[], dt.datetime] = utcnow) -> FastAPI:
    settings = settings or Settings()
    if not settings.operator_token:
        raise RuntimeError("EVOHIL_OPERATOR_TOKEN is not set: the server refuses to start with anonymous operator access")

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        migrate.upgrade(settings.database_url)
        db = Database(settings.database_url, server_name=settings.effective_server_name())
        app.state.db = db
        app.state.metrics = Metrics(db)
        with db.write() as session:
            if same_name_connected(session, db.server_name):
                log.warning("another evohil server on this database is also named %r: give each its own EVOHIL_SERVER_NAME", db.server_name)
            extended = grant_restart_grace(session, clock(), settings.lease_seconds, server_name=db.server_name)
        if extended:
            log.info("gave %d lease(s) in flight a fresh %g s after the restart", extended, settings.lease_seconds)
        # Before the reaper: an expiry it commits wakes the conductor.  Its first pass
        # conducts whatever a crash left due.
        conductor = Conductor(db, settings.conduct_interval_seconds, on_conducted=app.state.metrics.conducting_seconds.observe)
        app.state.conductor = conductor
        conductor.start()
        reaper = LeaseReaper(db, settings.reap_interval_seconds, clock)
        reaper.start()
        try:
            yield
        finally:
            reaper.stop()
            conductor.stop()
            optimizer_worker.shutdown()
            db.dispose()

    app = FastAPI(
        title="evohil",
        version=__version__,
        description="Hardware-in-the-loop evolution server: operators run evolutions, robots lease timed trials and post fitness.",
        lifespan=lifespan,
        responses=ANY_REQUEST,
        # operationIds are the handlers' names (show_run, lease_trial): the OpenAPI links below name them.
        generate_unique_id_function=lambda route: route.name,
        docs_url=None,  # pages.py serves both from the package, not from a CDN, under the pages' CSP
        redoc_url=None,
    )
    documented = app.openapi

    def openapi() -> dict:
        return refusals_are_json(documented())  # in place, and idempotent: FastAPI caches the document

    app.openapi = openapi  # type: ignore[method-assign]
    app.state.settings = settings
    app.state.clock = clock
    app.state.operator_token_digest = hash_token(settings.operator_token)
    app.state.queue_policy = QueuePolicy(lease_seconds=settings.lease_seconds)

    def robot_refusal(request: Request) -> Exception | None:
        # A robot endpoint checks its token after validation (in its own transaction).
        robot_paths = (leases.router.prefix, leases.sessions.prefix)
        return robot_request_refusal(request) if request.url.path.startswith(robot_paths) else None

    install_error_handlers(app, robot_refusal)

    # The dashboard, /docs and /redoc, and the files they load (pages.py).
    app.include_router(pages.router)
    app.mount(pages.DOCS_ASSETS, pages.docs_assets(), name="docs-assets")

    @app.get(
        "/healthz",
        tags=["meta"],
        summary="Liveness and the store: a load balancer's check (503 when the store cannot be reached)",
        response_model=schemas.Health,
        responses={503: {"model": schemas.Health, "description": "the server runs, but its store cannot be reached"}},
    )
    def healthz(request: Request) -> JSONResponse:
        """Needs no token. 200 when a query reaches the store; 503, with the same body and store_reachable false, when it does not. Both name
        the server's version and its store (sqlite or postgresql).
        """
        db: Database = request.app.state.db
        reachable = db.reachable()
        body = {"status": "ok" if reachable else "store unreachable", "version": __version__, "store": db.store, "store_reachable": reachable}
        return JSONResponse(status_code=200 if reachable else 503, content=body)

    @app.get("/metrics", tags=["meta"], summary="Prometheus metrics: queue depth, leases in flight and ended, trial durations, request latency",
             response_class=PlainTextResponse)
    def metrics(request: Request) -> PlainTextResponse:
        """Needs no token; Prometheus's text format. Queue depth, leases in flight and ended leases are counted in the database at each scrape,
        so any one server on a shared database reports the whole fleet; trial durations and request latency are this server process's own.
        """
        # Counts only, nothing of a run's content: open, as Prometheus scrapes expect.
        return PlainTextResponse(generate_latest(request.app.state.metrics.registry), media_type=CONTENT_TYPE_LATEST)

    app.add_middleware(AllowedMethods)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(SecurityHeaders)
    app.add_middleware(RequestTimer)
    # Outermost: what a request marked due is conducted after its response is sent, outside its timing.
    app.add_middleware(ConductAfterResponse)
    app.include_router(kinds.router)
    app.include_router(runs.router)
    app.include_router(robots.router)
    app.include_router(leases.router)
    app.include_router(leases.sessions)
    return app
