"""Operator endpoints for runs."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Depends, Query, Request, Response, status

from robot_kinds import KINDS, get_kind
from server import schemas
from server.api.deps import NEXT_PAGE, STORE_ID_MAX, ArchivedFilter, ClockDep, DatabaseDep, GenerationNumber, IndividualId, RunId, SettingsDep, link_next_page, require_operator
from server.api.errors import error_responses
from server.service import export
from server.service.errors import Conflict, InvalidInput, NotFound
from server.service import remeasurements, run_rows, runs
from server.service import individual_views, tables, views
from server.store.db import Database

router = APIRouter(prefix="/api/v1/runs", tags=["runs"], dependencies=[Depends(require_operator)], responses=error_responses(401, 403))

# The errors a route on one run can answer besides those: no such run, a malformed id.
ON_A_RUN = error_responses(404, 422)


# OpenAPI links: where a new run's id leads (a client, or schemathesis's
# stateful phase, follows them).  Not /replay or /fsm-structure: those exist
# only for some runs' kinds and once a trial has been measured.
RUN_LINKS = {
    name: {"operationId": name, "parameters": {"run_id": "$response.body#/id", **extra}}
    for name, extra in (("show_run", {}), ("generations", {}), ("individuals", {"generation": 0}), ("in_flight", {}), ("pause", {}), ("resume", {}), ("cancel", {}))
}


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=schemas.RunView,
    summary="Create and start a run",
    responses={**error_responses(422), 201: {"links": RUN_LINKS}},
)
def create_run(config: schemas.RunConfig, db: DatabaseDep, settings: SettingsDep) -> schemas.RunView:
    """Operator token only. The run starts in the running state and its first batch of trials is queued at once, for robots of its kind to
    lease. 422 for a config that is malformed or that cannot run as given: an optimizer or surrogate the kind does not support, robots.names
    naming an unknown, revoked or other-kind robot, or a max_real_trials too small for the first batch.
    """
    draft = runs.draft_run(config, settings.max_trial_attempts)
    with db.read() as session:  # breeding the first batch takes no write lock: robots lease meanwhile
        runs.ask_first_batch(session, draft)
    with db.write() as session:
        run = runs.store_run(session, draft)
        run_id = run.id
    with db.read() as session:
        return views.run_view(session, run_rows.get_run(session, run_id))


@router.get("", response_model=list[schemas.RunView], summary="List runs")
def list_runs(db: DatabaseDep, archived: ArchivedFilter = "exclude") -> list[schemas.RunView]:
    """Operator token only. Every run not archived, oldest first, each as GET /api/v1/runs/{run_id} shows it; not paged."""
    with db.read() as session:
        return views.list_runs(session, archived)


@router.get("/{run_id}", response_model=schemas.RunView, summary="Show a run", responses=ON_A_RUN)
def show_run(run_id: RunId, db: DatabaseDep) -> schemas.RunView:
    """Operator token only. The run's state, current generation, trial counts by state, robot time used and best individual so far, with its
    config. 404 no such run.
    """
    with db.read() as session:
        return views.run_view(session, run_rows.get_run(session, run_id))


@router.get("/{run_id}/generations", response_model=list[schemas.GenerationStats], summary="Per-generation statistics", responses=ON_A_RUN)
def generations(run_id: RunId, db: DatabaseDep) -> list[schemas.GenerationStats]:
    """Operator token only. One entry per generation of the optimizer's own candidates (re-measurements, race and calibration trials are left
    out): max, mean and min over measured fitness only, with counts of predicted individuals, real trials and attempts. 404 no such run.
    """
    with db.read() as session:
        return tables.generation_stats(session, run_id)


# A page of a generation's individuals, GitHub's way: the body stays a list,
# and a Link header names the next page while there is one.  A 10,000
# individual generation was one 14.5 MB response.
PAGE_DEFAULT, PAGE_MAX = 500, 1000
Order = Literal["oldest", "newest"]


@router.get(
    "/{run_id}/generations/{generation}/individuals",
    response_model=list[schemas.IndividualView],
    summary="Individuals of a generation, genomes decoded, a page at a time",
    responses={
        **ON_A_RUN,
        200: {
            "links": {"individual": {"operationId": "individual", "parameters": {"run_id": "$request.path.run_id", "individual_id": "$response.body#/0/id"}}},
            "headers": NEXT_PAGE,
        }
    },
)
def individuals(
    request: Request,
    response: Response,
    run_id: RunId,
    generation: GenerationNumber,
    db: DatabaseDep,
    limit: int = Query(PAGE_DEFAULT, ge=1, le=PAGE_MAX, description=f"individuals a page, at most {PAGE_MAX}"),
    cursor: int | None = Query(None, ge=0, le=STORE_ID_MAX, description="the index in the generation a page starts after (from the Link header)"),
) -> list[schemas.IndividualView]:
    """Operator token only. In index order, each with who measured it; follow the Link header for the next page. A generation not bred yet
    gives an empty list; 404 only when the run does not exist.
    """
    with db.read() as session:
        page, more = individual_views.generation_individuals(session, run_id, generation, limit=limit, after_index=cursor)
    if more:
        link_next_page(request, response, limit, page[-1].index)
    return page


@router.get(
    "/{run_id}/trials",
    response_model=list[schemas.TrialRecord],
    summary="Every attempt at the run's trials, in the order leased, with its provenance: robot, backend, firmware, host, battery, times",
    responses={**ON_A_RUN, 200: {"headers": NEXT_PAGE}},
)
def trials(
    request: Request,
    response: Response,
    run_id: RunId,
    db: DatabaseDep,
    limit: int = Query(PAGE_DEFAULT, ge=1, le=PAGE_MAX, description=f"attempts a page, at most {PAGE_MAX}"),
    cursor: int | None = Query(None, ge=0, le=STORE_ID_MAX, description="the lease id a page starts after, in the page's order (from the Link header)"),
    raw: bool = Query(False, description="include each completed attempt's raw measurements (up to 64 KiB each)"),
    robot: str | None = Query(None, min_length=1, max_length=100, pattern=r"^[A-Za-z0-9._-]+$", description="only this robot's attempts"),
    order: Order = Query("oldest", description="oldest first (an audit, page by page) or newest first (what happened lately)"),
) -> list[schemas.TrialRecord]:
    """Operator token only. One entry per lease, so an expired or failed attempt shows beside the one that gave the result; filter by robot,
    and follow the Link header for the next page. 404 no such run.
    """
    with db.read() as session:
        page, more = tables.trial_records(
            session, run_id, limit=limit, after_lease_id=cursor, with_raw=raw, robot_name=robot, newest_first=order == "newest"
        )
    if more:
        link_next_page(request, response, limit, page[-1].lease_id)  # raw=true, if asked, stays in the link
    return page


@router.get(
    "/{run_id}/events",
    response_model=list[schemas.RunEventRecord],
    summary="The run's event log, oldest first: leases, results, failures, expiries, requeues, placements, batches, state changes",
    description=(
        "The append-only history the server keeps of a run, a page at a time (follow the Link header). "
        "The same events reach the server log at INFO once committed; this is where they stay."
    ),
    responses={**ON_A_RUN, 200: {"headers": NEXT_PAGE}},
)
def events(
    request: Request,
    response: Response,
    run_id: RunId,
    db: DatabaseDep,
    limit: int = Query(PAGE_DEFAULT, ge=1, le=PAGE_MAX, description=f"events a page, at most {PAGE_MAX}"),
    cursor: int | None = Query(None, ge=0, le=STORE_ID_MAX, description="the event id a page starts after, in the page's order (from the Link header)"),
    order: Order = Query("oldest", description="oldest first or newest first"),
) -> list[schemas.RunEventRecord]:
    with db.read() as session:
        page, more = tables.run_events(session, run_id, limit=limit, after_id=cursor, newest_first=order == "newest")
    if more:
        link_next_page(request, response, limit, page[-1].id)
    return page


EXPORT_MEDIA = {"csv": "text/csv; charset=utf-8", "json": "application/json"}
# The kinds whose export_program writes NQC (the RCX's own language): the route asks the kind, and names none itself.
NQC_KINDS = ", ".join(name for name, kind in KINDS.items() if "nqc" in kind.program_formats)


def _no_nqc_program(run_id: int, robot_kind: str) -> Conflict:
    return Conflict(f"run {run_id} is a {robot_kind} run; NQC programs are for {NQC_KINDS} behaviours")


@router.get(
    "/{run_id}/export/nqc",
    summary=f"{NQC_KINDS} runs: the reported best (or an individual) as a standalone NQC program for the brick",
    description=(
        "The bridge's controller with the genome baked in as constants (the kind's export_program, robot_kinds/rcx_nqc.py; what `evohil export nqc` writes): "
        "compile and download it with `nqc -TRCX -d FILE` and it runs on the RCX with no PC. "
        "404 no such run or individual, or no measured best yet; 409 a run of another kind."
    ),
    response_class=Response,
    responses={**ON_A_RUN, **error_responses(409), 200: {"content": {"text/plain": {}}, "description": "the NQC source, as an attachment"}},
)
def export_nqc_program(
    run_id: RunId,
    db: DatabaseDep,
    individual: int | None = Query(None, ge=1, le=STORE_ID_MAX, description="an individual's id (default: the run's reported best)"),
    duration: float | None = Query(
        None, ge=0.05, le=3276.7, description="stop the motors after this many seconds, 0.05-3276.7 (the bridge's 100 ms units); default: run until stopped"
    ),
) -> Response:
    with db.read() as session:
        run = views.run_view(session, run_rows.get_run(session, run_id))
        kind = get_kind(run.robot_kind)
        if "nqc" not in kind.program_formats:
            raise _no_nqc_program(run_id, run.robot_kind)
        if individual is not None:
            chosen = individual_views.one_individual(session, run_id, individual)
            genome, label, name = chosen.genome, f"individual {chosen.id} of run {run_id}", f"run-{run_id}-individual-{chosen.id}"
        elif run.best is None:
            raise NotFound(f"run {run_id} has no measured individual yet")
        else:
            genome, name = run.best.genome, f"run-{run_id}-best"
            worth = f"best single trial {run.best.fitness:g}" if run.best_basis == "single-trial" else f"estimate {run.best.estimate:.4g} over {run.best.trials} trial{'' if run.best.trials == 1 else 's'}"
            label = f"reported best individual {run.best.individual_id} of run {run_id} ({worth})"
    try:
        program = kind.export_program("nqc", genome, run.kind_options, duration_s=duration, title=f"evohil: {label}")
    except ValueError as exc:  # a length the program's timer cannot hold: the request's fault, said as such
        raise InvalidInput(f"duration: {exc}") from exc
    if program is None:
        raise _no_nqc_program(run_id, run.robot_kind)
    return Response(program.text, media_type=program.media_type, headers={"Content-Disposition": f'attachment; filename="{name}.{program.extension}"'})


@router.get(
    "/{run_id}/export/{table}",
    summary="Download a table of the run whole, as CSV or JSON: generations, individuals, trials (with provenance) or events",
    description=(
        "One file, not pages: what the page's download buttons and `evohil export` save. "
        "In CSV, nested values (a genome, parent ids, who measured an individual, an event's detail) are compact JSON in their cell, "
        "and a fitness column's header names the run's unit where its kind declares one (fitness (m), max (counts); RunView.fitness_unit); "
        "the decoded genome table and raw measurements are in the JSON only."
    ),
    response_class=Response,
    responses={**ON_A_RUN, 200: {"content": {EXPORT_MEDIA["csv"]: {}, EXPORT_MEDIA["json"]: {}}, "description": "the table, as an attachment"}},
)
def export_table(
    run_id: RunId,
    table: schemas.ExportTable,
    db: DatabaseDep,
    format: Literal["csv", "json"] = Query("csv", description="csv for spreadsheets, json for scripts"),
    raw: bool = Query(False, description="trials, JSON only: each completed attempt's raw measurements too"),
) -> Response:
    if raw and (table != "trials" or format != "json"):
        raise InvalidInput("raw: only the trials table in JSON carries raw measurements (they are nested; they do not fit a CSV column)")
    with db.read() as session:
        rk = run_rows.run_kind(run_rows.get_run(session, run_id))
        records, model = _whole_table(session, run_id, table, raw)
    text = export.as_csv(records, model, rk.kind.fitness_unit(rk.options)) if format == "csv" else export.as_json(records)
    filename = f"run-{run_id}-{table}.{format}"
    return Response(text, media_type=EXPORT_MEDIA[format], headers={"Content-Disposition": f'attachment; filename="{filename}"'})


def _whole_table(session, run_id: int, table: str, raw: bool):
    if table == "generations":
        return tables.generation_stats(session, run_id), schemas.GenerationStats
    if table == "individuals":
        return individual_views.run_individuals(session, run_id), schemas.IndividualView
    if table == "trials":
        return _all_pages(lambda after: tables.trial_records(session, run_id, limit=PAGE_MAX, after_lease_id=after, with_raw=raw), "lease_id"), schemas.TrialRecord
    return _all_pages(lambda after: tables.run_events(session, run_id, limit=PAGE_MAX, after_id=after), "id"), schemas.RunEventRecord


def _all_pages(page_after, cursor_field: str) -> list:
    found, after = [], None
    while True:
        page, more = page_after(after)
        found.extend(page)
        if not more:
            return found
        after = getattr(page[-1], cursor_field)


@router.get("/{run_id}/individuals/{individual_id}", response_model=schemas.IndividualView, summary="One individual, genome decoded", responses=ON_A_RUN)
def individual(run_id: RunId, individual_id: IndividualId, db: DatabaseDep) -> schemas.IndividualView:
    """Operator token only. Its genome decoded, its parents and how it was bred, its fitness and whether that was measured or predicted, and
    each measurement of it with the robot that made it. 404 when the run does not exist or has no individual with that id.
    """
    with db.read() as session:
        return individual_views.one_individual(session, run_id, individual_id)


@router.get(
    "/{run_id}/fsm-structure",
    response_model=list[schemas.FsmStructurePoint],
    summary="FSM runs: state and transition counts of every candidate, in the order asked",
    responses={**ON_A_RUN, **error_responses(409)},
)
def fsm_structure(run_id: RunId, db: DatabaseDep) -> list[schemas.FsmStructurePoint]:
    """Operator token only. For each candidate the optimizer asked for, its size, its fitness once measured, and the size of the best so far.
    404 no such run; 409 when the run's kind does not evolve finite-state machines.
    """
    with db.read() as session:
        return individual_views.fsm_structure(session, run_id)


@router.get(
    "/{run_id}/replay",
    response_model=schemas.TrialReplay,
    summary="The recorded replay of the run's best trial (robots that record one, e.g. the simulated biped)",
    responses={**ON_A_RUN, 404: {**ON_A_RUN[404], "description": "no such run, or no trial of the run kept a replay"}},
)
def replay(run_id: RunId, db: DatabaseDep) -> schemas.TrialReplay:
    """Operator token only. The server keeps a trial's replay only when its result was a new best (or a tie), so this is the best measured
    trial that kept one. 404 when the run does not exist or none of its trials kept a replay.
    """
    with db.read() as session:
        return individual_views.best_replay(session, run_id)


@router.get(
    "/{run_id}/pose-card",
    response_model=schemas.PoseCardView,
    summary="The run's pose card: the marked start poses its robots are put on (start_pose.pose_card)",
    responses={**ON_A_RUN, 404: {**ON_A_RUN[404], "description": "no such run, or the run has no pose card"}},
)
def pose_card(run_id: RunId, db: DatabaseDep) -> schemas.PoseCardView:
    """Operator token only. Each mark's position and heading in the arena, to mark the floor once (the kind's card is the same in every run),
    and the arena to draw them in. Each trial's lease names its mark (start_mark), and so does the page while the robot waits to be placed.
    404 when the run does not exist or has no pose card.
    """
    with db.read() as session:
        return views.pose_card_view(run_rows.get_run(session, run_id))


@router.get(
    "/{run_id}/in-flight",
    response_model=list[schemas.TrialInFlight],
    summary="Trials on robots now, with their last heartbeated progress",
    responses=ON_A_RUN,
)
def in_flight(run_id: RunId, db: DatabaseDep) -> list[schemas.TrialInFlight]:
    """Operator token only. The run's active leases, oldest first: which robot holds each trial, its attempt and lease deadline, and the
    progress its daemon last sent. 404 no such run.
    """
    with db.read() as session:
        return tables.trials_in_flight(session, run_id)


@router.post("/{run_id}/archive", response_model=schemas.RunView, summary="Archive an ended run: off the default run list, nothing deleted", responses={**ON_A_RUN, **error_responses(409)})
def archive_run(run_id: RunId, db: DatabaseDep, clock: ClockDep) -> schemas.RunView:
    """Operator token only. GET /api/v1/runs no longer lists it (``?archived=include`` does); the run itself, its individuals, trials and
    exports stay as they were. Archiving an archived run answers the same; 404 no such run, 409 a running or paused run (cancel it first).
    """
    return _transition(run_id, db, lambda session, number: runs.archive_run(session, number, True, clock()))


@router.post("/{run_id}/unarchive", response_model=schemas.RunView, summary="Put an archived run back on the run list", responses=ON_A_RUN)
def unarchive_run(run_id: RunId, db: DatabaseDep, clock: ClockDep) -> schemas.RunView:
    """Operator token only. Unarchiving a run not archived answers the same; 404 no such run."""
    return _transition(run_id, db, lambda session, number: runs.archive_run(session, number, False, clock()))


# A state change can also be refused by the run's state (a finished run cannot be paused).
A_CHANGE = {**ON_A_RUN, **error_responses(409)}


def _transition(run_id: int, db: Database, change) -> schemas.RunView:
    with db.write() as session:
        run = change(session, run_id)
        return views.run_view(session, run)


@router.post("/{run_id}/pause", response_model=schemas.RunView, summary="Pause: no new trials are leased", responses=A_CHANGE)
def pause(run_id: RunId, db: DatabaseDep) -> schemas.RunView:
    """Operator token only. Trials already on a robot go on, and their results still count. Pausing a paused run answers the same; 404 no such
    run, 409 a finished run.
    """
    return _transition(run_id, db, runs.pause_run)


@router.post("/{run_id}/resume", response_model=schemas.RunView, summary="Resume a paused run", responses=A_CHANGE)
def resume(run_id: RunId, db: DatabaseDep) -> schemas.RunView:
    """Operator token only. Its queued trials can be leased again. Resuming a running run answers the same; 404 no such run, 409 a finished
    run.
    """
    return _transition(run_id, db, runs.resume_run)


@router.post("/{run_id}/cancel", response_model=schemas.RunView, summary="Cancel: queued trials are dropped, running ones told to abort", responses=A_CHANGE)
def cancel(run_id: RunId, db: DatabaseDep) -> schemas.RunView:
    """Operator token only. The run ends as cancelled; a robot running one of its trials gets abort at its next heartbeat, except for a
    re-measurement the operator asked for (POST …/remeasure), which finishes and counts; the queued ones are given up. 404 no such run, 409
    a run that is already finished (cancelled included).
    """
    return _transition(run_id, db, runs.cancel_run)


@router.post(
    "/{run_id}/remeasure",
    status_code=status.HTTP_201_CREATED,
    response_model=schemas.RemeasureOrder,
    summary="Queue re-measurements of the reported best (or of one individual)",
    responses=A_CHANGE,
)
def remeasure(run_id: RunId, order: schemas.RemeasureRequest, db: DatabaseDep) -> schemas.RemeasureOrder:
    """Operator token only. Queues `trials` real trials of the reported best's genome, or of `individual_id`'s, each from a start pose of its
    own. They are on top of the run's max_real_trials (budget_used leaves them out), are leased in any state but paused (a completed, failed
    or cancelled run included, whose state and end reason stay), and pool into the genome's estimate like any real trial, so the reported
    best and its mean follow them (a decided race then reports by the estimate). A run that ends by its own rules keeps the queued ones; a
    cancel gives them up, but not one on a robot. 404 no such run or individual in it, 409 no measured best yet, a calibration individual,
    a racing finale under way, or more than 200 re-measurements waiting at once, 422 a count outside 1-100.
    """
    with db.write() as session:
        source, trials = remeasurements.order_remeasurements(session, run_id, order.trials, order.individual_id)
        run = run_rows.get_run(session, run_id)
        return schemas.RemeasureOrder(
            run_id=run_id,
            individual_id=source.id,
            genome=run_rows.run_kind(run).genome_value(source.genome),
            trial_ids=[t.id for t in trials],
            nominal_robot_seconds=sum(t.trial_seconds for t in trials),
            remeasurements=remeasurements.remeasurement_counts(session, run_id),
        )


@router.delete(
    "/{run_id}/remeasure",
    response_model=schemas.RemeasureWithdrawal,
    summary="Withdraw the queued re-measurements",
    responses=ON_A_RUN,
)
def withdraw_remeasurements(run_id: RunId, db: DatabaseDep) -> schemas.RemeasureWithdrawal:
    """Operator token only. Cancels the re-measurements asked with POST …/remeasure that wait in the queue; one on a robot finishes and
    counts, and one whose last lease expired stays queued (its robot's late result may still come and count). Withdrawing none is not an
    error. 404 no such run.
    """
    with db.write() as session:
        withdrawn = remeasurements.withdraw_remeasurements(session, run_id)
        return schemas.RemeasureWithdrawal(run_id=run_id, withdrawn=withdrawn, remeasurements=remeasurements.remeasurement_counts(session, run_id))
