"""The ``evohil`` command line."""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import math
import os
import signal
import sys
from pathlib import Path

DEFAULT_SERVER = "http://127.0.0.1:8000"


# GET /api/v1/runs and /robots ?archived=: leave the archived out (the default), list them too, or only them.
ARCHIVED_CHOICES = ("exclude", "include", "only")

def _operator_client(args: argparse.Namespace):
    from evohil.operator_client import OperatorClient

    token = args.token or os.environ.get("EVOHIL_OPERATOR_TOKEN")
    if not token:
        raise SystemExit("error: no operator token: pass --token or set EVOHIL_OPERATOR_TOKEN")
    return OperatorClient(args.server, token)


# ---- server and database ------------------------------------------------------------------


def cmd_server(args: argparse.Namespace) -> int:
    from server.settings import Settings

    overrides = {k: v for k, v in {"database_url": args.database_url, "host": args.host, "port": args.port}.items() if v is not None}
    settings = Settings(**overrides)
    if not settings.operator_token:
        # Before server.app is imported: importing it sets up Alembic, whose INFO lines would bury this one.
        raise SystemExit("error: set EVOHIL_OPERATOR_TOKEN to the operator's bearer token before starting the server")
    import uvicorn

    from server.app import create_app
    from server.events import configure_server_logging

    configure_server_logging(settings.log_format, settings.log_level)
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level=args.log_level, access_log=settings.access_log)
    return 0


def cmd_db_upgrade(args: argparse.Namespace) -> int:
    from server.settings import Settings
    from server.store.migrate import upgrade

    url = args.database_url or Settings().database_url
    upgrade(url)
    print(f"database at {url} is at the latest schema")
    return 0


# ---- runs -------------------------------------------------------------------------------


def cmd_run_create(args: argparse.Namespace) -> int:
    try:
        config = json.loads(Path(args.config).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise SystemExit(f"error: cannot read run config {args.config}: {exc}") from exc
    run = _operator_client(args).create_run(config)
    print(f"run {run['id']} created: {run['robot_kind']}, {run['optimizer']}, state {run['state']}")
    return 0


def cmd_run_show(args: argparse.Namespace) -> int:
    from evohil.report import format_run

    client = _operator_client(args)
    if args.watch:
        if args.json:
            raise SystemExit("error: --watch draws a progress line; it takes no --json")
        return watch_run(client, args.run_id, args.interval, sys.stdout)
    run = client.run(args.run_id)
    generations = client.generations(args.run_id)
    in_flight = client.in_flight(args.run_id)
    if args.json:
        print(json.dumps({"run": run, "generations": generations, "in_flight": in_flight}, indent=2))
    else:
        print(format_run(run, generations, in_flight))
    return 0


def watch_run(client, run_id: int, interval: float, out) -> int:
    """Redraw the run's progress line until it is over (or Ctrl-C); not on a terminal, one line each time it changes."""
    import time

    from evohil.report import format_progress, run_is_over, run_progress

    on_terminal = out.isatty()
    started: tuple[float, int] | None = None  # (when, done) of the first look: the rate is what this watch has seen
    last_shown = None
    try:
        while True:
            run = client.run(run_id)
            done, now = run_progress(run)[0], time.monotonic()
            if started is None or done < started[1]:
                started = (now, done)
            rate = (done - started[1]) / (now - started[0]) if done > started[1] else _rate_since_created(run, done)
            line = format_progress(run, rate)
            if on_terminal:
                out.write("\r\033[K" + line)
                out.flush()
            elif line.rpartition("; ")[0] != last_shown:  # the time left changes every look; the rest is news
                print(line, file=out, flush=True)
                last_shown = line.rpartition("; ")[0]
            if run_is_over(run):
                break
            time.sleep(interval)
    except KeyboardInterrupt:
        if on_terminal:
            out.write("\n")
        print(f"stopped watching run {run_id}; the run goes on", file=sys.stderr)
        return 0
    if on_terminal:
        out.write("\n")
    return 0


def _rate_since_created(run: dict, done: int) -> float | None:
    """Counted per second since the run was created: the estimate before this watch has seen anything change."""
    import datetime as dt

    created = dt.datetime.fromisoformat(run["created_at"])
    if created.tzinfo is None:
        created = created.replace(tzinfo=dt.timezone.utc)  # the server writes UTC
    seconds = (dt.datetime.now(dt.timezone.utc) - created).total_seconds()
    return done / seconds if done and seconds > 0 else None


def cmd_run_list(args: argparse.Namespace) -> int:
    from evohil.report import format_run_list

    print(format_run_list(_operator_client(args).list_runs(args.archived)))
    return 0


def cmd_run_archive(args: argparse.Namespace) -> int:
    run = _operator_client(args).archive_run(args.run_id, args.archived)
    print(f"run {run['id']} " + ("archived: `run list` no longer shows it (`run list --archived include` does)" if args.archived else "is listed again"))
    return 0


def cmd_run_state(args: argparse.Namespace) -> int:
    run = _operator_client(args).change_state(args.run_id, args.action)
    print(f"run {run['id']} is {run['state']}")
    return 0


def cmd_sim_place(args: argparse.Namespace) -> int:
    from sim_fallback.rcx.control import place

    try:
        x, y, heading = place(args.control, args.x_cm, args.y_cm, args.heading_deg)
    except (OSError, ValueError) as exc:
        raise SystemExit(f"error: the emulator at {args.control} did not place the robot: {exc}") from None
    print(f"placed at x {x:g} cm, y {y:g} cm, facing {math.degrees(heading):g} deg")
    return 0


def cmd_run_pose_card(args: argparse.Namespace) -> int:
    card = _operator_client(args).pose_card(args.run_id)
    if args.json:
        print(json.dumps(card, indent=2))
        return 0
    print(f"run {args.run_id}: pose card, {len(card['marks'])} marks (x, y in cm; facing counter-clockwise from +x)")
    print(f"{'mark':>4}  {'x cm':>7}  {'y cm':>7}  {'facing':>7}")
    for mark in card["marks"]:
        print(f"{mark['number']:>4}  {mark['x_cm']:>7.1f}  {mark['y_cm']:>7.1f}  {mark['heading_deg']:>6.0f}°")
    print("each trial's mark: the page's 'on robots now' while the robot waits, and the daemon's log")
    return 0


def cmd_run_remeasure(args: argparse.Namespace) -> int:
    if args.withdraw and (args.individual is not None or args.trials is not None):
        raise SystemExit("error: --withdraw cancels what is queued; it takes no --trials or --individual")
    client = _operator_client(args)
    if args.withdraw:
        answer = client.withdraw_remeasurements(args.run_id)
        print(f"run {args.run_id}: {answer['withdrawn']} queued re-measurement(s) withdrawn; {_remeasure_counts(answer['remeasurements'])}")
        return 0
    order = client.remeasure(args.run_id, 5 if args.trials is None else args.trials, args.individual)
    from evohil.report import format_robot_time, reported_best_value

    print(
        f"run {args.run_id}: {len(order['trial_ids'])} re-measurement(s) of individual {order['individual_id']} queued "
        f"(about {format_robot_time(order['nominal_robot_seconds'])} of robot time); {_remeasure_counts(order['remeasurements'])}"
    )
    run = client.run(args.run_id)
    if run["best"] and run["best"]["genome"] == order["genome"]:
        # What they are measured against: `run show` gives the values and the estimate before and after, once they are in.
        print(f"the reported best now: {reported_best_value(run)}; `evohil run show {args.run_id}` summarises the re-measurements once measured")
    return 0


def _remeasure_counts(counts: dict) -> str:
    from evohil.report import format_remeasurements

    return format_remeasurements(counts) or "re-measurements asked: none"


# ---- robots -----------------------------------------------------------------------------


def cmd_robot_register(args: argparse.Namespace) -> int:
    token_file = Path(args.token_file) if args.token_file else None
    if token_file is not None and token_file.exists() and token_file.read_text().strip():
        # Idempotent for bootstrap scripts (docker compose): registered before, its token kept there.
        print(f"robot {args.name}: token already in {token_file}, not registered again")
        return 0
    robot = _operator_client(args).register_robot(args.name, args.kind, args.robot_class)
    print(f"robot {robot['id']} {robot['name']} ({robot['kind']}, {robot['robot_class']}) registered.")
    if token_file is not None:
        token_file.parent.mkdir(parents=True, exist_ok=True)
        token_file.touch(mode=0o600)
        token_file.write_text(robot["token"] + "\n")
        print(f"token written to {token_file} (mode 600)")
    else:
        print(f"token (shown once, store it now): {robot['token']}")
    return 0


def cmd_robot_list(args: argparse.Namespace) -> int:
    robots = _operator_client(args).list_robots(args.archived)
    print(f"{'name':<20} {'class':<10} {'kind':<18} {'last seen (UTC)':<20} {'done':>5} {'failed':>6} {'expired':>7}")
    for robot in robots:
        seen = (robot["last_seen_at"] or "never")[:19].replace("T", " ")
        state = "  revoked" if robot["revoked_at"] else f"  driven from {robot['session_host']}" if robot.get("session_host") else ""
        if robot.get("archived_at"):
            state += "  archived"
        refused = robot.get("last_refused_at")
        if refused and (robot["last_seen_at"] is None or dt.datetime.fromisoformat(refused) > dt.datetime.fromisoformat(robot["last_seen_at"])):
            state += f"  refused {refused[:19].replace('T', ' ')}: {robot['last_refusal']}"
        print(f"{robot['name']:<20} {robot['robot_class']:<10} {robot['kind']:<18} {seen:<20} {robot['trials_done']:>5} {robot['trials_failed']:>6} {robot['leases_expired']:>7}{state}")
    return 0


def cmd_robot_archive(args: argparse.Namespace) -> int:
    _operator_client(args).archive_robot(args.name, args.archived)
    print(f"robot {args.name} " + ("archived: revoked, and `robot list` no longer shows it (`robot list --archived include` does)" if args.archived else "is listed again; it stays revoked"))
    return 0


def cmd_robot_revoke(args: argparse.Namespace) -> int:
    _operator_client(args).revoke_robot(args.name)
    print(f"robot {args.name} revoked: its token no longer works")
    return 0


def cmd_robot_placed(args: argparse.Namespace) -> int:
    placed = _operator_client(args).robot_placed(args.name, args.lease)
    print(f"robot {args.name} is placed: its daemon starts trial {placed['trial_id']} (run {placed['run_id']}) at its next heartbeat")
    return 0


def cmd_robot_rotate_token(args: argparse.Namespace) -> int:
    rotated = _operator_client(args).rotate_token(args.name)
    print(f"robot {args.name}: new token (shown once, store it now; the old one no longer works): {rotated['token']}")
    return 0


def _parse_options(pairs: list[str]) -> dict[str, str]:
    options = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise SystemExit(f"error: backend option {pair!r} is not KEY=VALUE")
        options[key.replace("-", "_")] = value
    return options


def cmd_robot_run(args: argparse.Namespace) -> int:
    from robot_clients.backends import UnknownBackendError, create_backend
    from robot_clients.daemon import FatalDaemonError, RobotDaemon, TrialProgressDisplay, default_outbox_dir
    from robot_clients.outbox import Outbox
    from robot_clients.server_client import ServerClient

    token = args.token or os.environ.get("EVOHIL_ROBOT_TOKEN")
    if not token and args.token_file:
        try:
            token = Path(args.token_file).read_text().strip()
        except OSError as exc:
            raise SystemExit(f"error: cannot read the robot token from {args.token_file}: {exc}") from exc
    if not token:
        raise SystemExit("error: no robot token: pass --token or --token-file, or set EVOHIL_ROBOT_TOKEN")
    options = _parse_options(args.option)
    if args.port:
        options["port"] = args.port  # the common case of -o port=...
    # python-can's own words for a bus (interface, channel, bitrate), as its config file uses them.
    for flag in ("can_interface", "can_channel", "can_bitrate"):
        if getattr(args, flag) is not None:
            options[flag] = getattr(args, flag)
    try:
        backend = create_backend(args.backend, options)
    except (UnknownBackendError, TypeError, ValueError) as exc:
        raise SystemExit(f"error: {exc}") from exc
    outbox = Outbox(Path(args.outbox) if args.outbox else default_outbox_dir(token))
    try:
        client = ServerClient(args.server, token)
    except ValueError as exc:  # a URL without a scheme: retrying would never help
        backend.close()
        raise SystemExit(f"error: {exc}") from exc
    daemon = RobotDaemon(client, backend, outbox, idle_poll_seconds=args.poll_seconds, display=TrialProgressDisplay(use_bar=False if args.no_progress else None))

    def stop(signum, _frame):
        log = logging.getLogger("evohil.robot")
        if daemon.stop_requested.is_set():
            log.warning("signal %d again: aborting the current trial (it will be re-queued)", signum)
            daemon.abort_current_trial()
            return
        log.info("signal %d: stopping after the current trial (send it again to abort the trial)", signum)
        daemon.stop_requested.set()

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    try:
        stats = daemon.run(max_trials=args.max_trials, exit_when_idle=args.exit_when_idle)
    except FatalDaemonError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    finally:
        client.close()
    logging.getLogger("evohil.robot").info(
        "stopped: %d trial(s) run, %d result(s) and %d failure(s) delivered, %d report(s) refused by the server%s",
        stats.trials_run, stats.results_delivered, stats.failures_delivered, stats.reports_rejected,
        f"; {stats.stopped_because}" if stats.stopped_because else "",  # the last line says why (issue 28)
    )
    return 0


def cmd_robot_flash(args: argparse.Namespace) -> int:
    from robot_clients.backends.rcx import flash_bridge

    def progress(done: int, total: int) -> None:
        print(f"  downloaded {done}/{total} bytes", flush=True)

    try:
        info = flash_bridge(args.port, target=args.target, progress=progress)
    except Exception as exc:  # noqa: BLE001 - any failure here is the operator's to read, not a traceback
        print(f"error: flashing the bridge on {args.port} failed: {exc}", file=sys.stderr)
        return 1
    print(f"bridge flashed to {args.port} ({info['bytes']} bytes, battery {info['battery_mv']} mV) and started")
    return 0


# ---- export ------------------------------------------------------------------------------


def cmd_export_nqc(args: argparse.Namespace) -> int:
    """The run's best (or an individual) as the server writes the NQC program (GET /api/v1/runs/{id}/export/nqc)."""
    query = {k: v for k, v in (("individual", args.individual), ("duration", args.duration)) if v is not None}
    source = _operator_client(args).export_text(f"/api/v1/runs/{args.run_id}/export/nqc", query)
    if args.output:
        Path(args.output).write_text(source)
        # The program's first line says what it is: "// evohil: reported best individual 17 of run 3 (...) for the LEGO RCX".
        label = source.splitlines()[0].removeprefix("// evohil: ").removesuffix(" for the LEGO RCX")
        print(f"wrote {args.output}: {label}; compile and download with `nqc -TRCX -d {args.output}`")
    else:
        sys.stdout.write(source)
    return 0


EXPORT_WHAT = {
    "generations": "generations",
    "individuals": "individuals",
    "trials": "attempts",
    "events": "events",
}


def cmd_export_table(args: argparse.Namespace) -> int:
    """A run's table as the server writes it (GET /api/v1/runs/{id}/export/{table}): the page's downloads, as files."""
    import csv
    import io

    if args.raw and args.format != "json":
        raise SystemExit("error: --raw needs --format json (raw measurements are nested, they do not fit a CSV column)")
    query = {"format": args.format, **({"raw": "true"} if args.raw else {})}
    text = _operator_client(args).export_text(f"/api/v1/runs/{args.run_id}/export/{args.table}", query)
    if args.output:
        Path(args.output).parent.mkdir(parents=True, exist_ok=True)
        Path(args.output).write_text(text)
        rows = len(json.loads(text)) if args.format == "json" else max(0, sum(1 for _ in csv.reader(io.StringIO(text))) - 1)
        print(f"wrote {args.output}: {rows} {EXPORT_WHAT[args.table]} of run {args.run_id}")
    else:
        sys.stdout.write(text)
    return 0


# ---- simulators ----------------------------------------------------------------------------


# ---- what exists: kinds and backends ------------------------------------------------------
# From the local registries, as GET /api/v1/kinds builds its answer: no server needed to learn what to ask it for.


def cmd_kinds(args: argparse.Namespace) -> int:
    from evohil.report import fitness_unit, format_fitness
    from robot_kinds import KINDS, get_kind

    try:
        raw_options = json.loads(args.kind_options) if args.kind_options else {}
        names = [get_kind(args.name).name] if args.name else sorted(KINDS)
        if not isinstance(raw_options, dict):
            raise ValueError("--kind-options must be a JSON object")
        if raw_options and not args.name:
            raise ValueError("--kind-options needs a kind's name: evohil kinds NAME --kind-options JSON")
        described = [(KINDS[name], KINDS[name].parse_options(raw_options)) for name in names]
    except (KeyError, ValueError) as exc:
        raise SystemExit(f"error: {exc}") from exc
    for kind, options in described:
        low, high = kind.fitness_range(options)
        unit = fitness_unit(kind.name, options)
        fitting = [name for name, cls in _backend_classes() if cls is not None and kind.name in cls.kinds]
        print(f"{kind.name}: {kind.description}")
        print(f"  fitness: {kind.direction(options).value}d, {f'in {unit}' if unit else 'no unit'}, a real trial within [{format_fitness(low)}, {format_fitness(high)}]")
        print(f"  trials: {kind.trial_seconds_default:g} s by default; start pose {kind.default_start_pose} (also: {', '.join(p for p in kind.start_pose_policies if p != kind.default_start_pose) or 'none'})")
        print(f"  kind_options (defaults): {json.dumps(options) if options else 'none'}")
        print(f"  backends: {', '.join(fitting) or 'none'}")
    return 0


def _backend_classes() -> list[tuple[str, type | None]]:
    """Every registered backend with its class, or None where its module does not import here (python-can missing, say)."""
    from robot_clients.backends import BACKENDS, backend_class

    found = []
    for name in sorted(BACKENDS):
        try:
            found.append((name, backend_class(name)))
        except ImportError:
            found.append((name, None))
    return found


def cmd_backends(args: argparse.Namespace) -> int:
    import inspect
    import typing

    for name, cls in _backend_classes():
        if cls is None:
            print(f"{name}: cannot be loaded on this PC (a module it needs is missing)")
            continue
        provenance = "simulator" if cls.simulated else "hardware" if cls.simulated is False else "undeclared"
        print(f"{name}: {provenance}; runs {', '.join(cls.kinds)}" + ("; drives the random-walk start pose" if cls.can_random_walk else ""))
        hints = typing.get_type_hints(cls.__init__)
        parameters = [p for p in inspect.signature(cls.__init__).parameters.values() if p.name != "self"]
        for p in parameters:
            kind = getattr(hints.get(p.name), "__name__", None) or str(hints.get(p.name, "str")).replace("typing.", "")
            print(f"  -o {p.name}=... ({kind}, default {p.default!r})")
        if not parameters:
            print("  no options")
    return 0


# ---- demo -------------------------------------------------------------------------------


def cmd_demo(args: argparse.Namespace) -> int:
    from evohil.demo import run_demo

    return run_demo(args)


def build_parser() -> argparse.ArgumentParser:
    from robot_clients.backends import BACKENDS
    from robot_kinds import KINDS

    parser = argparse.ArgumentParser(prog="evohil", description="Hardware-in-the-loop evolution server for real robots.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    from evohil import __version__

    parser.add_argument("--version", action="version", version=f"evohil {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    def operator_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--server", default=os.environ.get("EVOHIL_SERVER", DEFAULT_SERVER), help="server URL (env EVOHIL_SERVER; default %(default)s)")
        p.add_argument("--token", help="operator token (env EVOHIL_OPERATOR_TOKEN)")

    def run_id_arg(p: argparse.ArgumentParser) -> None:
        p.add_argument("run_id", type=int, help="the run's id, as `evohil run list` shows it")

    def robot_name_arg(p: argparse.ArgumentParser) -> None:
        p.add_argument("name", help="the robot's name, as `evohil robot list` shows it")

    p = sub.add_parser(
        "server", help="run the evolution server (needs EVOHIL_OPERATOR_TOKEN; settings from EVOHIL_* environment variables)",
        description="Run the evolution server. It needs the operator's bearer token in EVOHIL_OPERATOR_TOKEN (any long random string; "
        "the CLI and the page send it), and takes its other settings from EVOHIL_* environment variables; the flags below override them.",
    )
    p.add_argument("--host", help="address to listen on (env EVOHIL_HOST; default 127.0.0.1; 0.0.0.0 for every interface)")
    p.add_argument("--port", type=int, help="TCP port to listen on (env EVOHIL_PORT; default 8000)")
    p.add_argument("--database-url", help="SQLAlchemy URL (env EVOHIL_DATABASE_URL; default sqlite:///./evohil.db)")
    p.add_argument(
        "--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"], help="uvicorn's log level: %(choices)s (default %(default)s)"
    )
    p.set_defaults(func=cmd_server)

    db = sub.add_parser("db", help="database maintenance").add_subparsers(dest="db_command", required=True)
    p = db.add_parser("upgrade", help="apply the Alembic migrations")
    p.add_argument("--database-url", help="SQLAlchemy URL (env EVOHIL_DATABASE_URL; default sqlite:///./evohil.db)")
    p.set_defaults(func=cmd_db_upgrade)

    run = sub.add_parser("run", help="create and inspect runs").add_subparsers(dest="run_command", required=True)
    p = run.add_parser("create", help="create and start a run from a JSON config")
    p.add_argument("config", help="path of a JSON run config (see README)")
    operator_args(p)
    p.set_defaults(func=cmd_run_create)
    p = run.add_parser("show", help="state, best real fitness and per-generation statistics")
    run_id_arg(p)
    p.add_argument("--json", action="store_true", help="print the raw JSON")
    p.add_argument("--watch", action="store_true", help="redraw a progress line (done of planned, generation, best, time left) until the run ends or Ctrl-C")
    p.add_argument("--interval", type=float, default=2.0, help="with --watch: seconds between looks (default %(default)s)")
    operator_args(p)
    p.set_defaults(func=cmd_run_show)
    p = run.add_parser("watch", help="the same as run show --watch: a progress line until the run ends")
    run_id_arg(p)
    p.add_argument("--interval", type=float, default=2.0, help="seconds between looks (default %(default)s)")
    operator_args(p)
    p.set_defaults(func=cmd_run_show, watch=True, json=False)
    p = run.add_parser("list", help="list runs (not the archived ones)")
    p.add_argument("--archived", choices=ARCHIVED_CHOICES, default="exclude", help="%(choices)s: leave the archived runs out (default), list them too, or list only them")
    operator_args(p)
    p.set_defaults(func=cmd_run_list)
    for action, archived, text in (("archive", True, "archive an ended run: `run list` no longer shows it; nothing is deleted"), ("unarchive", False, "list an archived run again")):
        p = run.add_parser(action, help=text)
        run_id_arg(p)
        operator_args(p)
        p.set_defaults(func=cmd_run_archive, archived=archived)
    for action in ("pause", "resume", "cancel"):
        p = run.add_parser(action, help=f"{action} a run")
        run_id_arg(p)
        operator_args(p)
        p.set_defaults(func=cmd_run_state, action=action)

    p = run.add_parser("pose-card", help="start_pose.pose_card: the marked start poses to put on the arena floor, one line a mark")
    run_id_arg(p)
    p.add_argument("--json", action="store_true", help="print the API's answer (with the arena's walls) instead")
    operator_args(p)
    p.set_defaults(func=cmd_run_pose_card)

    p = run.add_parser(
        "remeasure",
        help="queue real trials of the run's reported best (or of --individual), on top of its budget; a finished run is measured too",
    )
    run_id_arg(p)
    p.add_argument("--trials", type=int, help="how many (1-100; default 5), each from a start pose of its own")
    p.add_argument("--individual", type=int, help="re-measure this individual's genome instead of the reported best's")
    p.add_argument("--withdraw", action="store_true", help="cancel the re-measurements no robot has leased yet")
    operator_args(p)
    p.set_defaults(func=cmd_run_remeasure)

    robot = sub.add_parser("robot", help="register robots and run the robot daemon").add_subparsers(dest="robot_command", required=True)
    p = robot.add_parser("register", help="register a robot; prints its token once")
    robot_name_arg(p)
    p.add_argument("--kind", default="rcx-wallfollower", choices=sorted(KINDS), help="its robot kind: %(choices)s (default %(default)s; see evohil kinds)")
    p.add_argument(
        "--class", dest="robot_class", choices=("hardware", "emulated", "simulated"), default="hardware",
        help="%(choices)s. hardware (default): the robot itself measures; emulated: evohil's RCX or CAN board emulator behind a hardware backend; "
        "simulated: a simulator stands in, and only a simulated backend may use its token",
    )
    p.add_argument("--token-file", help="write the new robot's token to this file (mode 600) instead of printing it; if it already holds one, do nothing")
    operator_args(p)
    p.set_defaults(func=cmd_robot_register)
    p = robot.add_parser("list", help="the fleet: class, kind, last seen, trials done and failed (not the archived robots)")
    p.add_argument("--archived", choices=ARCHIVED_CHOICES, default="exclude", help="%(choices)s: leave the archived robots out (default), list them too, or list only them")
    operator_args(p)
    p.set_defaults(func=cmd_robot_list)
    for action, archived, text in (("archive", True, "archive a robot: revoked, and `robot list` no longer shows it; its trials stay"), ("unarchive", False, "list an archived robot again (it stays revoked)")):
        p = robot.add_parser(action, help=text)
        robot_name_arg(p)
        operator_args(p)
        p.set_defaults(func=cmd_robot_archive, archived=archived)
    p = robot.add_parser("revoke", help="revoke a robot: its token stops working at once")
    robot_name_arg(p)
    operator_args(p)
    p.set_defaults(func=cmd_robot_revoke)
    p = robot.add_parser("rotate-token", help="give a robot a new token (printed once); the old one stops working at once")
    robot_name_arg(p)
    operator_args(p)
    p.set_defaults(func=cmd_robot_rotate_token)
    p = robot.add_parser("placed", help="start-pose policy operator: the robot is in its start pose, so its daemon may start the trial it holds")
    robot_name_arg(p)
    p.add_argument("--lease", type=int, help="only if the robot still holds this lease (as `run show` lists it)")
    operator_args(p)
    p.set_defaults(func=cmd_robot_placed)
    p = robot.add_parser("run", help="the robot daemon: lease, run, post, repeat")
    p.add_argument("--server", default=os.environ.get("EVOHIL_SERVER", DEFAULT_SERVER), help="server URL (env EVOHIL_SERVER; default %(default)s)")
    p.add_argument("--token", help="this robot's token (env EVOHIL_ROBOT_TOKEN)")
    p.add_argument("--token-file", help="read this robot's token from a file (as `robot register --token-file` wrote it)")
    p.add_argument("--backend", default="sim-maze", choices=sorted(BACKENDS), help="robot backend: %(choices)s (default %(default)s; options: evohil backends)")
    p.add_argument("-o", "--option", action="append", default=[], metavar="KEY=VALUE", help="backend option, repeatable")
    p.add_argument("--port", help="robot link for hardware backends: /dev/ttyUSB0, usb (rcx), an emulator pty; same as -o port=...")
    p.add_argument("--can-interface", help="python-can interface for CAN backends (asguard-can): socketcan, slcan, virtual, ...")
    p.add_argument("--can-channel", help="python-can channel: can0, /dev/ttyACM0, socket://127.0.0.1:PORT (evohil sim asguard)")
    p.add_argument("--can-bitrate", help="CAN bitrate in bit/s (the AsGuard contract's is 500000)")
    p.add_argument("--outbox", help="directory for results not yet posted (default under $XDG_STATE_HOME/evohil)")
    p.add_argument("--poll-seconds", type=float, default=1.0, help="wait between lease requests when the queue is empty")
    p.add_argument("--max-trials", type=int, help="stop after this many trials")
    p.add_argument("--exit-when-idle", action="store_true", help="stop when the queue is empty")
    p.add_argument("--no-progress", action="store_true", help="log lines instead of a progress bar")
    p.set_defaults(func=cmd_robot_run)

    p = robot.add_parser("flash", help="compile the NQC bridge with nqc and download it to an RCX")
    p.add_argument("--port", required=True, help="tower device (/dev/ttyUSB0), usb, or an emulator pty")
    p.add_argument("--target", default="RCX", choices=["RCX", "RCX2"], help="nqc -T target: %(choices)s (default %(default)s)")
    p.set_defaults(func=cmd_robot_flash)

    export = sub.add_parser("export", help="export evolved behaviours").add_subparsers(dest="export_command", required=True)
    p = export.add_parser("nqc", help="a standalone NQC program with an evolved behaviour baked in")
    run_id_arg(p)
    p.add_argument("--individual", type=int, help="individual id (default: the run's best real individual)")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: run until stopped)")
    p.add_argument("-o", "--output", help="write here instead of standard output")
    operator_args(p)
    p.set_defaults(func=cmd_export_nqc)
    for table, text in (
        ("trials", "every attempt at a run's trials with its provenance (robot, class, backend, firmware, host, battery, times)"),
        ("generations", "max / mean / min fitness, real trials and attempts per generation"),
        ("individuals", "every individual: genome, operator, parents, fitness and its source, who measured it"),
        ("events", "the run's event log: leases, results, failures, expiries, requeues, placements, batches, state changes"),
    ):
        p = export.add_parser(table, help=text)
        run_id_arg(p)
        p.add_argument("--format", choices=("csv", "json"), default="csv", help="%(choices)s (default %(default)s)")
        if table == "trials":
            p.add_argument("--raw", action="store_true", help="JSON only: with each result's raw measurements")
        p.add_argument("-o", "--output", help="write here instead of to stdout")
        operator_args(p)
        p.set_defaults(func=cmd_export_table, table=table, raw=False)

    sim = sub.add_parser("sim", help="simulated robots").add_subparsers(dest="sim_command", required=True)
    # Listed for --help only: main() hands `sim rcx ...` and `sim asguard ...` to the emulators' own parsers.
    sim.add_parser("rcx", help="RCX emulator on a new pseudo-terminal (its path is the first line printed); see evohil sim rcx --help")
    sim.add_parser("asguard", help="AsGuard CAN board emulator on MuJoCo, an SLCAN device on a pty or socket:// (first line printed); see evohil sim asguard --help")
    p = sim.add_parser("place", help="put an emulated RCX's robot at a pose, as an operator's hands put a robot on a pose card's mark (evohil sim rcx --control)")
    p.add_argument("control", help="the emulator's control socket (its --control SOCKET)")
    p.add_argument("x_cm", type=float, help="where, in the arena's frame (cm)")
    p.add_argument("y_cm", type=float, help="where, in the arena's frame (cm)")
    p.add_argument("heading_deg", type=float, help="facing, counter-clockwise from the arena's +x axis (degrees)")
    p.set_defaults(func=cmd_sim_place)

    p = sub.add_parser("kinds", help="the robot kinds: each one's fitness (direction, unit, range), trial length, kind_options and backends")
    p.add_argument("name", nargs="?", help="only this kind")
    p.add_argument("--kind-options", metavar="JSON", help='the kind as these kind_options make it, e.g. \'{"experiment": "vertical"}\'')
    p.set_defaults(func=cmd_kinds)
    p = sub.add_parser("backends", help="the robot backends `robot run --backend` takes: kinds each runs, and its -o KEY=VALUE options")
    p.set_defaults(func=cmd_backends)

    p = sub.add_parser("demo", help="server + simulated robots on SQLite, running the seed's GA (10 x 20)")
    p.add_argument("--generations", type=int, default=20, help="GA generations (default %(default)s)")
    p.add_argument("--population", type=int, default=10, help="GA population size (default %(default)s)")
    p.add_argument(
        "--robots", type=int, default=1,
        help="simulated robots, each a daemon of its own (default %(default)s: the same seed gives the same figures; with more, which robot runs "
        "which trial varies, and each starts where its own last trial left it, so the figures vary from run to run)",
    )
    p.add_argument("--seed", type=int, default=1, help="the run's seed (default %(default)s)")
    p.add_argument("--noise", metavar="PRESET", help="noise handling preset (off = the seed's GA bit for bit; default: the kind's choice)")
    p.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    p.add_argument("--database", metavar="PATH", help="SQLite file to keep (default: a temporary one)")
    p.add_argument("--keep", action="store_true", help="keep the temporary folder (its database and the server's and robots' logs) and say how to serve it")
    p.add_argument(
        "--start-pose", choices=("random-walk", "none", "seeded"), default="random-walk",
        help="%(choices)s. Between trials each simulated robot stays where it stopped, as a real one does, and drives a random walk (default), "
        "or nothing (none); seeded: an ideal operator puts it at a fresh random pose before every trial (how the maze benchmarks measure)",
    )
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:2] == ["sim", "rcx"]:
        # The emulator owns its options (argparse's REMAINDER cannot pass on leading --flags).
        from sim_fallback.rcx.cli import main as rcx_emulator_main

        return rcx_emulator_main(argv[2:])
    if argv[:2] == ["sim", "asguard"]:
        from sim_fallback.asguard.cli import main as asguard_emulator_main

        return asguard_emulator_main(argv[2:])
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not args.verbose:
        logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per request drowns the daemon's own log
        logging.getLogger("alembic.runtime.plugins").setLevel(logging.WARNING)  # seven "setup plugin" lines at import say nothing to an operator
    from evohil.operator_client import OperatorError

    try:
        return args.func(args)
    except OperatorError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        # `evohil run show 1 | head`: the reader has what it wanted; say nothing more (Python's own advice).
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
