"""The robot daemon: lease -> run the trial (heartbeating) -> post -> next.

It never loses a measured result: every report goes through the on-disk
:class:`~robot_clients.outbox.Outbox` and is re-posted, with back-off, until
the server answers it.  Transient server trouble (refused connections, 5xx)
only makes the daemon wait; a server that refuses a report for good (409 on a
stale lease) gets it filed under ``rejected/`` with the reason.

It never leaves a lease in flight (issue 29).  A robot that is lost
(RobotLost, or an OS-level link error a backend let out) fails its trial with
the reason, and the daemon reconnects with back-off before it leases again.
Anything else that breaks a trial fails it too, in the outbox, before the
daemon stops; and a daemon that stops with a report undelivered keeps its
session, so that its next start resumes it and delivers the report first.
"""

from __future__ import annotations

import logging
import random
import socket
import sys
import threading
import time
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any, Callable

from robot_clients.backend import LINK_ERRORS, RobotBackend, RobotLost, StartPoseOrder, TrialAborted, TrialFailed, TrialSpec
from robot_kinds.base import START_POSE_OPERATOR, START_POSE_POLICIES, START_POSE_RANDOM_WALK
from robot_clients.outbox import Outbox, PendingReport
from robot_clients.server_client import ServerClient, ServerRejected, ServerUnavailable
from robot_clients.session import DaemonSession, SessionInUse

try:  # the installed distribution's version, as evohil --version prints it
    CLIENT_VERSION = version("evohil")
except PackageNotFoundError:
    CLIENT_VERSION = "0.0.0+unknown"
HOST = socket.gethostname()

log = logging.getLogger("evohil.robot")


class FatalDaemonError(RuntimeError):
    """The daemon cannot go on (bad token, robot kind the backend cannot run)."""


class Backoff:
    """Exponential back-off with full jitter, capped."""

    def __init__(self, initial: float = 0.25, cap: float = 15.0, rng: random.Random | None = None) -> None:
        self.initial, self.cap = initial, cap
        self._rng = rng or random.Random()
        self._failures = 0

    def next_delay(self) -> float:
        self._failures = min(self._failures + 1, 32)  # the cap is reached long before; 2**huge overflows a float
        return self._rng.uniform(0, min(self.cap, self.initial * 2 ** (self._failures - 1)))

    def reset(self) -> None:
        self._failures = 0


@dataclass
class DaemonStats:
    trials_run: int = 0
    results_delivered: int = 0
    failures_delivered: int = 0
    reports_rejected: int = 0
    stopped_because: str = ""  # why the daemon stopped, in words (its last log line)


class TrialProgressDisplay:
    """A progress bar per trial on a terminal, plain log lines otherwise."""

    def __init__(self, use_bar: bool | None = None) -> None:
        self.use_bar = sys.stderr.isatty() if use_bar is None else use_bar

    def start(self, trial: TrialSpec) -> Callable[[float, dict[str, Any]], None]:
        label = f"trial {trial.trial_id}"
        if self.use_bar:
            from tqdm import tqdm

            bar = tqdm(total=trial.trial_seconds, desc=label, unit="s", leave=False, bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s {postfix}")
            self._close = bar.close

            def update(elapsed: float, measured: dict[str, Any]) -> None:
                bar.n = min(elapsed, trial.trial_seconds)
                bar.set_postfix(measured, refresh=True)

            return update

        self._close = lambda: None
        next_report = [0.0]

        def log_line(elapsed: float, measured: dict[str, Any]) -> None:
            if elapsed >= next_report[0]:
                log.info("%s: %.0f/%.0f s %s", label, elapsed, trial.trial_seconds, measured)
                next_report[0] = elapsed + max(trial.trial_seconds / 5, 1.0)

        return log_line

    def finish(self) -> None:
        self._close()


class Heartbeater:
    """Keeps the lease alive from a background thread while the backend runs the trial."""

    def __init__(
        self, client: ServerClient, lease_id: int, interval: float, abort: threading.Event, keep_session: Callable[[], bool | None] | None = None
    ) -> None:
        self._client, self._lease_id, self._interval, self._abort = client, lease_id, interval, abort
        # Once the lease is lost, heartbeats no longer keep the daemon's session: this does (False: another daemon took the robot).
        self._keep_session = keep_session
        self._stop = threading.Event()
        self._progress: dict[str, Any] = {}
        self.lease_lost: str | None = None
        self.session_taken = False  # another daemon took the robot while this trial ran on
        # Start-pose policy operator: set once the server says someone confirmed the robot is placed.
        self.placed = threading.Event()
        self.awaiting_placement = False
        self._thread = threading.Thread(target=self._loop, name=f"heartbeat-{lease_id}", daemon=True)

    def update(self, elapsed: float, measured: dict[str, Any]) -> None:
        self._progress = {"elapsed_s": round(elapsed, 3), **measured}

    def __enter__(self) -> "Heartbeater":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    # The first beat goes out this soon after the trial starts, so the operator
    # sees the trial running (and its first progress) at once, not an interval later.
    FIRST_BEAT_S = 1.0
    # While the robot waits to be placed, beat this often: the trial starts within a second of the operator's click.
    PLACEMENT_POLL_S = 1.0

    def _loop(self) -> None:
        wait = min(self.FIRST_BEAT_S, self._interval)
        while not self._stop.wait(wait):
            waiting = self.awaiting_placement and not self.placed.is_set()
            wait = min(self.PLACEMENT_POLL_S, self._interval) if waiting else self._interval
            try:
                ack = self._client.heartbeat(self._lease_id, self._progress)
            except ServerUnavailable as exc:
                log.warning("heartbeat for lease %d failed (%s); the trial goes on", self._lease_id, exc)
                continue
            except ServerRejected as exc:
                # The lease is gone (expired).  Keep measuring: if nobody takes the
                # trial over, the server still accepts the late result.
                self.lease_lost = exc.detail
                log.warning("lease %d lost: %s; finishing the trial anyway", self._lease_id, exc.detail)
                self._hold_session_while_measuring()
                return
            except Exception:  # never let the heartbeat die silently while the trial runs on
                log.exception("heartbeat for lease %d failed unexpectedly; retrying", self._lease_id)
                continue
            if ack.get("abort"):
                log.warning("server asks to abort lease %d (run cancelled)", self._lease_id)
                self._abort.set()
                return
            if ack.get("placed"):
                self.placed.set()

    def _hold_session_while_measuring(self) -> None:
        """The robot is still ours while this trial runs: say so every interval, and stop the trial if another daemon took it."""
        if self._keep_session is None:
            return
        while not self._stop.wait(self._interval):
            if self._keep_session() is False:
                self.session_taken = True
                log.error("another daemon took this robot while lease %d's trial ran on; stopping the trial", self._lease_id)
                self._abort.set()
                return


class RobotDaemon:
    def __init__(
        self,
        client: ServerClient,
        backend: RobotBackend,
        outbox: Outbox,
        *,
        idle_poll_seconds: float = 1.0,
        display: TrialProgressDisplay | None = None,
        backoff: Backoff | None = None,
        sleep: Callable[[float], bool] | None = None,
    ) -> None:
        self.client, self.backend, self.outbox = client, backend, outbox
        self.idle_poll_seconds = idle_poll_seconds
        self.display = display or TrialProgressDisplay()
        self.backoff = backoff or Backoff()
        self.stop_requested = threading.Event()
        self._sleep = sleep or self.stop_requested.wait
        self._trial_abort: threading.Event | None = None
        # Set by abort_current_trial(); a trial leased after it (the request was
        # already on its way) starts aborted instead of running to its end.
        self._abort_requested = False
        self._robot_lost = False  # set by a RobotLost trial: reconnect before the next lease
        self.stats = DaemonStats()
        self.session = DaemonSession(outbox.directory)
        self._claimed = False  # the server gave this session the robot (a server from before sessions gives none)
        self._session_lease_seconds: float | None = None

    # ---- main loop -------------------------------------------------------------------

    def run(self, max_trials: int | None = None, exit_when_idle: bool = False) -> DaemonStats:
        # Both before the robot's port is opened: a second daemon, on this PC or
        # another, must not touch a robot that may be in the middle of a trial.
        try:
            self.session.claim()
        except SessionInUse as exc:
            raise FatalDaemonError(str(exc)) from exc
        try:
            # Reports from an earlier run first: they need no robot, and the claim below
            # gives back whatever lease of this robot is still active.
            self.flush_outbox()
            if (max_trials is not None and max_trials <= 0) or self.stop_requested.is_set():
                return self.stats  # only the outbox to deliver: the robot is not needed
            try:
                self.backend.check_local()
            except Exception as exc:  # a missing device: the operator must act, whatever the server says
                raise FatalDaemonError(f"backend {self.backend.name} could not connect to its robot: {exc}") from exc
            if not self._claim_robot_on_server():
                return self.stats  # asked to stop while the server was still unreachable
            return self._run(max_trials, exit_when_idle)
        finally:
            self._end_session()
            self.session.release()

    def _claim_robot_on_server(self) -> bool:
        """Wait (backing off) until the server gives this session the robot; False if asked to stop first."""
        while not self.stop_requested.is_set():
            try:
                held = self.client.claim_session({**self._declaration(with_session=True), "starting": True})
            except ServerUnavailable as exc:
                self._wait_after_trouble(f"claiming the robot failed: {exc}; the robot is not touched until the server answers")
                continue
            except ServerRejected as exc:
                if exc.status_code == 409:
                    raise FatalDaemonError(f"server refuses this daemon: {exc.detail}") from exc
                raise FatalDaemonError(f"server refuses this robot: {exc}") from exc
            self.backoff.reset()
            if held is None:  # a server from before sessions: it would refuse the field
                log.warning("the server has no daemon sessions (it is older than this daemon); a second daemon for this robot would not be refused")
                return True
            self._claimed = True
            self._session_lease_seconds = float(held["lease_seconds"])
            log.info("daemon session %s holds robot %s", held["session"], held["robot"])
            if held["leases_given_back"]:
                log.warning("leases %s of this robot were left active by this daemon's previous run; the server queued their trials again", held["leases_given_back"])
            if held["kind"] not in self.backend.kinds:  # before the robot is touched, not at the first trial
                raise FatalDaemonError(f"robot {held['robot']} is of kind {held['kind']}, which backend {self.backend.name} cannot run ({', '.join(self.backend.kinds)}); `evohil kinds {held['kind']}` names the backends that run it")
            return True
        return False

    def _keep_session(self) -> bool | None:
        """Tell the server this daemon still drives its robot: True, False when another daemon holds it now, None if unknown."""
        if not self._claimed:
            return None
        try:
            self.client.claim_session({**self._declaration(with_session=True), "starting": False})
        except ServerUnavailable:
            return None
        except ServerRejected as exc:
            if exc.status_code == 409:
                return False
            return None
        return True

    def _run(self, max_trials: int | None, exit_when_idle: bool) -> DaemonStats:
        try:
            info = self.backend.connect()
        except Exception as exc:  # no port, no brick, no bridge: the operator must act
            self.backend.close()
            raise FatalDaemonError(f"backend {self.backend.name} could not connect to its robot: {exc}") from exc
        log.info("backend connected: %s", info)
        with self.backend:  # closed however the loop ends
            while not self.stop_requested.is_set():
                self.flush_outbox()
                if max_trials is not None and self.stats.trials_run >= max_trials:
                    self.stats.stopped_because = f"ran the {max_trials} trial(s) asked for (--max-trials)"
                    break
                if self._robot_lost and not self._reconnect():
                    continue
                try:
                    lease = self.client.lease(self._declaration())
                except ServerUnavailable as exc:
                    self._wait_after_trouble(f"lease request failed: {exc}")
                    continue
                except ServerRejected as exc:
                    if exc.status_code in (401, 403):
                        raise FatalDaemonError(f"server refuses this robot: {exc}") from exc
                    if exc.status_code == 409:  # another daemon drives this robot
                        raise FatalDaemonError(f"server refuses this daemon: {exc.detail}") from exc
                    self._wait_after_trouble(f"lease request refused: {exc}")
                    continue
                self.backoff.reset()
                if lease is None:
                    # A hint: a run of this kind is being bred, or waits at a generation barrier for other robots' trials: not idle.
                    coming = self.client.retry_after_seconds
                    if exit_when_idle and coming is None:
                        self.stats.stopped_because = ("nothing left for this robot: no running run it may serve has a trial queued, "
                                                      "being bred or on another robot (--exit-when-idle)")
                        break
                    # Each poll keeps the session: never let a lease period pass without one.
                    wait = min(self.idle_poll_seconds, self._session_lease_seconds / 3) if self._session_lease_seconds else self.idle_poll_seconds
                    self._sleep(wait if coming is None else min(wait, coming))
                    continue
                self.run_leased_trial(lease)
        if self.stop_requested.is_set() and not self.stats.stopped_because:
            self.stats.stopped_because = "asked to stop (a signal)"
        if self.stats.stopped_because:
            log.info("stopping: %s", self.stats.stopped_because)
        return self.stats

    def _end_session(self) -> None:
        """Free the robot for another daemon now, not a lease period from now (best effort: it lapses anyway)."""
        if not self._claimed:
            return
        if undelivered := self.outbox.pending():
            # One of them may be the failure of a lease still active on the server: ended, the session
            # would leave that lease to lapse, and this daemon restarted with this outbox refused (409) till then.
            log.warning("%d report(s) not yet delivered: keeping this daemon's session, so that its next start "
                        "(with this outbox) resumes it and delivers them first", len(undelivered))
            return
        try:
            self.client.end_session(self.session.session_id)
        except (ServerUnavailable, ServerRejected) as exc:
            log.warning("could not end this daemon's session on the server (%s); it lapses a lease period after the last request", exc)

    def _declaration(self, with_session: bool = False) -> dict[str, Any]:
        """What measures, sent with every lease request and stored with the trial (issue 14's provenance)."""
        declared: dict[str, Any] = {"backend": self.backend.name, "backend_version": CLIENT_VERSION, "host": HOST[:255]}
        if self.session.session_id is not None and (with_session or self._claimed):
            declared["session"] = self.session.session_id
        if self.backend.simulated is not None:
            declared["simulated"] = self.backend.simulated
        if (firmware := self.backend.firmware()) is not None:
            declared["firmware"] = firmware[:128]
        return declared

    def _reconnect(self) -> bool:
        """One try at getting the robot back; False (after a backoff wait) if it is still gone."""
        try:
            self.backend.close()
        except Exception as exc:  # a dead link may not close politely; connecting again is what matters
            log.warning("closing the lost robot's link failed (%s); connecting again anyway", exc)
        # No leases while the robot is gone: this keeps the session, and stops a daemon whose robot another took meanwhile.
        if self._keep_session() is False:
            raise FatalDaemonError("another daemon took this robot while it was unreachable; this daemon stops without touching it")
        try:
            info = self.backend.connect()
        except Exception as exc:  # the robot is still off, or its cable still out
            self._wait_after_trouble(f"robot still unreachable ({exc}); no trials are leased until it answers")
            return False
        self.backoff.reset()
        self._robot_lost = False
        log.info("backend reconnected: %s", info)
        return True

    def _wait_after_trouble(self, why: str) -> None:
        delay = self.backoff.next_delay()
        if self._session_lease_seconds:
            # Never silent for a third of a lease period: a result waiting to be posted must reach a
            # restarted server before its lease's grace runs out, or another robot measures the trial
            # again and this measurement is refused as stale (seen in bench/fault_soak.py, issue 29).
            delay = min(delay, self._session_lease_seconds / 3)
        log.warning("%s; retrying in %.2f s", why, delay)
        self._sleep(delay)

    # ---- one trial -------------------------------------------------------------------

    def run_leased_trial(self, lease: dict[str, Any]) -> None:
        """Run one leased trial and report it.  Whatever breaks, the lease is not left in flight.

        An exception no backend turned into TrialFailed, other than an OS-level
        link error, is the attempt's failure too: written to the outbox (unless
        the trial's report already is) and posted once, before the daemon stops
        with FatalDaemonError.
        """
        try:
            report = self._measure(lease)
        except FatalDaemonError:
            raise  # its failure is reported already
        except BaseException as exc:
            lease_id = lease["lease_id"]
            if not any(pending.lease_id == lease_id for pending in self.outbox.pending()):
                self._put_failure(lease_id, f"the robot daemon failed during this trial ({type(exc).__name__}: {exc})")
            self.stop_requested.set()  # one try at posting; if the server does not answer, the next start posts it first
            self._post_pending_once()
            if isinstance(exc, Exception):
                raise FatalDaemonError(f"lease {lease_id} failed unexpectedly ({type(exc).__name__}: {exc}); its failure is reported") from exc
            raise
        self.stats.trials_run += 1
        self._report(report)

    def _measure(self, lease: dict[str, Any]) -> PendingReport:
        """The leased trial run on the robot; its report, on disk (not yet posted)."""
        trial = TrialSpec(
            trial_id=lease["trial_id"],
            lease_id=lease["lease_id"],
            robot_kind=lease["robot_kind"],
            genome=lease["genome"],
            trial_seconds=lease["trial_seconds"],
            trial_seed=lease["trial_seed"],
            decoded=lease.get("decoded", []),
            kind_options=lease.get("kind_options", {}),
            start_pose=_start_pose_order(lease.get("start_pose") or {}, lease.get("start_mark")),
        )
        if trial.robot_kind not in self.backend.kinds:
            self._report(self._put_failure(trial.lease_id, f"backend {self.backend.name} cannot run kind {trial.robot_kind}"))
            raise FatalDaemonError(f"backend {self.backend.name} cannot run robot kind {trial.robot_kind} (it runs {', '.join(self.backend.kinds)}); `evohil kinds {trial.robot_kind}` names the backends that run it")
        policy = trial.start_pose.policy
        if policy not in START_POSE_POLICIES or (policy == START_POSE_RANDOM_WALK and not self.backend.can_random_walk):
            why = f"backend {self.backend.name} cannot carry out the start-pose policy {policy}"
            self._report(self._put_failure(trial.lease_id, why))
            raise FatalDaemonError(why)
        log.info("leased trial %d (lease %d, attempt %d, %.0f s)", trial.trial_id, trial.lease_id, lease["attempt"], trial.trial_seconds)
        abort = self._trial_abort = threading.Event()
        if self._abort_requested:
            abort.set()
        show = self.display.start(trial)
        with Heartbeater(self.client, trial.lease_id, lease["heartbeat_seconds"], abort, self._keep_session) as heart:

            def progress(elapsed: float, measured: dict[str, Any]) -> None:
                heart.update(elapsed, measured)
                show(elapsed, measured)

            try:
                waited = self._await_placement(trial, heart, abort) if policy == START_POSE_OPERATOR else None
                outcome = self.backend.run_trial(trial, progress, abort)
                if waited is not None:
                    outcome.raw.update(start_pose_policy=policy, waited_for_placement_s=round(waited, 1))
                    if trial.start_pose.mark is not None:
                        outcome.raw["start_mark"] = int(trial.start_pose.mark["number"])
            except TrialAborted as exc:
                report = self._put_failure(trial.lease_id, f"aborted: {exc}")
            except TrialFailed as exc:
                report = self._put_failure(trial.lease_id, str(exc), started=exc.started)
                self._robot_lost = isinstance(exc, RobotLost)
            except LINK_ERRORS as exc:
                # A backend let its link's own error out (issue 29: termios.error from the pty of a killed
                # emulator): the robot is lost, not the daemon.  Whether the trial began is not known: counted.
                report = self._put_failure(trial.lease_id, f"the link to the robot failed ({type(exc).__name__}: {exc})")
                self._robot_lost = True
            else:
                # On disk before the first post: from here on the result cannot be lost.
                body = {"fitness": outcome.fitness, "raw": outcome.raw}
                body.update({k: v for k, v in (("battery_start_v", outcome.battery_start_v), ("battery_end_v", outcome.battery_end_v)) if v is not None})
                report = self.outbox.put(trial.lease_id, "result", body)
            finally:
                self.display.finish()
        return report

    def _put_failure(self, lease_id: int, reason: str, started: bool = True) -> PendingReport:
        # The server takes 1 to 2000 characters: a reason it refused would leave the lease in flight.
        body: dict[str, Any] = {"reason": (reason or "no reason given")[:2000]}
        if not started:
            body["started"] = False
        return self.outbox.put(lease_id, "failure", body)

    def _await_placement(self, trial: TrialSpec, heart: Heartbeater, abort: threading.Event) -> float:
        """Start-pose policy operator: heartbeat until someone confirms the robot is placed; the seconds it took."""
        started = time.monotonic()
        heart.awaiting_placement = True
        mark = trial.start_pose.mark
        heart.update(0.0, {"awaiting_placement": True, **({"mark": int(mark["number"])} if mark else {})})
        where = f"on {trial.start_pose.mark_text}" if mark else "in its start pose"
        log.warning("trial %d waits for the robot to be placed: put it %s, then confirm on the page or with `evohil robot placed NAME`", trial.trial_id, where)
        while not heart.placed.wait(0.1):
            if abort.is_set():
                raise TrialAborted("stopped while waiting for the robot to be placed")
            if heart.lease_lost is not None:
                raise TrialAborted(f"the lease ended while waiting for the robot to be placed: {heart.lease_lost}")
        heart.update(0.0, {})
        log.info("trial %d: the robot is placed; starting", trial.trial_id)
        return time.monotonic() - started

    def abort_current_trial(self) -> None:
        """Stop the trial on the robot now; the daemon reports it as a failure and the server re-queues it.

        Also holds for a trial the daemon is just leasing: a signal between the
        lease and the start of the trial must not be lost.  Aborting implies
        stopping: the daemon leases nothing after it.
        """
        self.stop_requested.set()
        self._abort_requested = True
        if self._trial_abort is not None:
            self._trial_abort.set()

    # ---- delivery --------------------------------------------------------------------

    def flush_outbox(self) -> None:
        for report in self.outbox.pending():
            if self.stop_requested.is_set():
                return
            self._report(report)

    def _post_pending_once(self) -> None:
        """Post every pending report once, even when stopping (what the server does not answer stays for the next start)."""
        for report in self.outbox.pending():
            self._report(report)

    def _report(self, report: PendingReport) -> None:
        """Post until the server answers; leave it in the outbox if we are asked to stop."""
        while True:
            try:
                if report.kind == "result":
                    ack = self.client.post_result(report.lease_id, report.body)
                    self.stats.results_delivered += 1
                    log.info("lease %d: fitness %g recorded%s", report.lease_id, ack["fitness"], " (late)" if ack.get("late") else "")
                else:
                    started = report.body.get("started", True)
                    self.client.post_failure(report.lease_id, report.body["reason"], started=started)
                    self.stats.failures_delivered += 1
                    log.info("lease %d: failure reported%s: %s", report.lease_id, "" if started else " (the trial never started)", report.body["reason"])
            except ServerUnavailable as exc:
                if self.stop_requested.is_set():
                    log.warning("stopping with the %s for lease %d still in the outbox (%s)", report.kind, report.lease_id, exc)
                    return
                self._wait_after_trouble(f"posting {report.kind} for lease {report.lease_id} failed: {exc}")
                continue
            except ServerRejected as exc:
                if exc.status_code in (401, 403):
                    raise FatalDaemonError(f"server refuses this robot's reports: {exc}") from exc
                where = self.outbox.rejected(report, str(exc))
                self.stats.reports_rejected += 1
                log.error("lease %d: server rejected the %s (%s); kept in %s", report.lease_id, report.kind, exc, where)
                return
            self.backoff.reset()
            self.outbox.delivered(report)
            return


def _start_pose_order(granted: dict[str, Any], mark: dict[str, Any] | None = None) -> StartPoseOrder:
    default = StartPoseOrder()  # a server from before start poses sends none: nothing happens between trials
    return StartPoseOrder(str(granted.get("policy", default.policy)), float(granted.get("walk_seconds", default.walk_seconds)), mark)


def default_outbox_dir(token: str) -> Path:
    """One outbox per robot token under the XDG state directory."""
    import hashlib
    import os

    base = Path(os.environ.get("XDG_STATE_HOME", Path.home() / ".local" / "state"))
    return base / "evohil" / "outbox" / hashlib.sha256(token.encode()).hexdigest()[:12]
