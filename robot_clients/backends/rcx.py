"""Backend ``rcx``: a LEGO RCX behind an IR tower, running the NQC bridge (firmware/rcx/bridge.nqc).

Options (``-o key=value``):

* ``port`` — serial device of the tower (``/dev/ttyUSB0``), ``usb`` for the USB
  tower, or a pseudo-terminal of the emulator (``evohil sim rcx``);
* ``min_battery_mv`` — refuse trials below this (default 7000: six AA cells
  at 1.17 V; battery drift changes fitness, so every result reports it);
* ``poll_seconds`` — how often the brick is polled during a trial (default 1;
  each poll costs ~0.3 s of IR time at 2400 baud);
* ``tries`` — link-layer tries per command (default 4, as nqc);
* ``echo`` — ``auto`` (default: the serial tower echoes, the USB tower does
  not), ``on`` or ``off``.

Per trial: write the genome, the duration, the random walk's length (the
run's start-pose policy random-walk; 0 otherwise) and a fresh tag, start,
poll (progress, abort), then read the count and credit it only if the bridge
says done, status OK and the tag is the one written.  The walk runs on the
brick before the trial, timed apart; raw reports how long it took, and
whether the robot got nowhere in the trial (``wedged``).  A brick that reset reads
version 0 / status NONE: the trial fails cleanly and the server re-queues it.
No fitness is ever taken from a packet that failed its checks: the link
layer raises instead of returning it.

A lost link is :class:`~robot_clients.backend.RobotLost` (the daemon reports
the trial and reconnects before it leases again): the tower's device failing
at the OS level (TowerLost: unplugged, the emulator behind the pty killed), a
command nobody answers after all its tries (NoReply), or LOST_CONTACT_POLLS
polls in a row that fail.  A reply that arrives garbled after all its tries
is a noisy line, not a lost brick: that trial fails, nothing more.  A link
failure of either kind before the brick acknowledged START fails the trial
with ``started=False``: the brick never ran it, so the server does not count
the attempt (a low battery or a brick still busy is counted as before).
"""

from __future__ import annotations

import contextlib
import hashlib
import shutil
import subprocess
import tempfile
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from robot_kinds import rcx_wallfollower
from robot_kinds.base import START_POSE_RANDOM_WALK
from robot_clients.backend import LINK_ERRORS, ProgressCallback, RobotBackend, RobotLost, TrialAborted, TrialFailed, TrialOutcome, TrialSpec
from protocols.emulators import emulator_firmware, firmware_text, is_rcx_emulator
from protocols.rcx.bridge_map import BRIDGE_SOURCE, BridgeMap, load_bridge_map
from robot_clients.rcx.commands import Rcx
from robot_clients.rcx.link import LinkError, NoReply, RcxError, RcxLink, TowerLost
from protocols.rcx.rcxfile import parse_rcx

# How many consecutive failed polls mean the brick is gone (not a noisy byte).
LOST_CONTACT_POLLS = 3
CONNECT_ATTEMPTS = 3
# Give up on a result after trial length x factor + margin.
RESULT_DEADLINE_FACTOR = 1.5
RESULT_DEADLINE_MARGIN_S = 15.0


class BridgeNotInstalled(RuntimeError):
    pass


def compile_bridge(target: str = "RCX", source: Path = BRIDGE_SOURCE) -> bytes:
    """The bridge's bytecode, compiled by the real nqc."""
    nqc = shutil.which("nqc")
    if nqc is None:
        raise RuntimeError("nqc is not installed (Debian package nqc)")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bridge.rcx"
        result = subprocess.run([nqc, f"-T{target}", f"-O{out}", str(source)], capture_output=True, text=True)
        if result.returncode != 0:
            raise RuntimeError(f"nqc failed: {result.stderr.strip() or result.stdout.strip()}")
        return out.read_bytes()


def flash_bridge(port: str, target: str = "RCX", progress=None) -> dict[str, Any]:
    """Download the compiled bridge into program slot 1 and start it."""
    image = parse_rcx(compile_bridge(target))
    with RcxLink(port) as link:
        rcx = Rcx(link)
        rcx.download_program(image, program=0, progress=progress)
        rcx.start_task(0)
        return {"bytes": image.code_size, "battery_mv": rcx.battery_mv(), "link": asdict(link.stats)}


class RcxBackend(RobotBackend):
    simulated = False  # drives a real brick (or the emulator, which speaks its protocol)
    name = "rcx"
    kinds = (rcx_wallfollower.KIND_NAME,)
    can_random_walk = True  # the bridge drives it on the brick (bridge.nqc, random_walk())

    def __init__(
        self,
        port: str = "/dev/ttyUSB0",
        min_battery_mv: int = 7000,
        poll_seconds: float = 1.0,
        tries: int = 4,
        echo: str | bool = "auto",
    ) -> None:
        echo_modes = {"auto": None, "on": True, "off": False, True: True, False: False}
        if echo not in echo_modes:
            raise ValueError(f"echo must be auto, on or off, not {echo!r}")
        self.echo = echo_modes[echo]
        self.port = port
        self.min_battery_mv = int(min_battery_mv)
        self.poll_seconds = float(poll_seconds)
        self.tries = int(tries)
        self.bridge: BridgeMap = load_bridge_map()
        # Once, not per lease request: the bridge source does not change under a running daemon.
        self._bridge_digest = hashlib.sha256(BRIDGE_SOURCE.read_bytes()).hexdigest()[:16]
        self._link: RcxLink | None = None
        self._rcx: Rcx | None = None
        self._tag = int(time.time()) % 20000  # tags differ across daemon restarts too
        self._started = False  # the brick acknowledged this trial's START (failures before it cost no attempt)
        self._firmware_version: tuple[int, int] | None = None  # the brick's Get Versions answer, once connected

    # ---- connection --------------------------------------------------------------------

    def check_local(self) -> None:
        if self.port != "usb" and not Path(self.port).exists():
            raise RuntimeError(f"no serial device {self.port} on this PC (is the IR tower plugged in? choose it with -o port=...)")

    def connect(self) -> dict[str, Any]:
        self._link = RcxLink(self.port, tries=self.tries, echo=self.echo)
        self._rcx = Rcx(self._link)
        for attempt in range(1, CONNECT_ATTEMPTS + 1):
            try:
                self._rcx.alive()
                self._firmware_version = self._rcx.versions().firmware  # the emulator says it is one here (protocols/emulators.py)
                self._ensure_bridge_running()
                return {"backend": self.name, "port": self.port, "firmware": self._firmware_text(), "bridge_version": self.bridge.version,
                        "battery_mv": self._rcx.battery_mv()}
            except LinkError:
                if attempt == CONNECT_ATTEMPTS:
                    raise
                time.sleep(0.5)  # a noisy or waking link: try the whole handshake again
        raise AssertionError("unreachable")

    def _ensure_bridge_running(self, timeout_s: float = 5.0) -> None:
        """Make sure task 0 of the bridge runs and speaks our version.

        A brick that reset keeps its program but runs nothing (status NONE),
        and it may reset again while we look, so start the task again when it
        still is not up a second later.
        """
        rcx, bridge = self._rcx, self.bridge
        deadline = time.monotonic() + timeout_s
        last_start = float("-inf")
        while True:
            if rcx.get_variable(bridge.var("status")) != bridge.Status.NONE:
                version = rcx.get_variable(bridge.var("version"))
                if version == bridge.version:
                    return
                if version != 0:
                    raise BridgeNotInstalled(
                        f"brick on {self.port} runs bridge version {version}, this daemon speaks {bridge.version}; "
                        f"run `evohil robot flash --port {self.port}`"
                    )
                # version 0 under a live status: the brick reset between the two reads
            elif time.monotonic() - last_start > 1.0:
                rcx.start_task(0)
                last_start = time.monotonic()
            if time.monotonic() > deadline:
                raise BridgeNotInstalled(f"the bridge does not start on {self.port}; run `evohil robot flash --port {self.port}`")
            time.sleep(0.05)

    def firmware(self) -> str | None:
        # connect() checked that the brick runs this version; the digest names the source it was built from.
        # Before it, what answers on the port is not known (the daemon claims its robot first).
        if self._firmware_version is None:
            return None
        bridge = f"NQC bridge v{self.bridge.version}, bridge.nqc sha256:{self._bridge_digest}"
        if is_rcx_emulator(self._firmware_version):
            return emulator_firmware(f"evohil sim rcx (firmware {self._firmware_text()}), {bridge}")
        return f"RCX firmware {self._firmware_text()}, {bridge}"

    def _firmware_text(self) -> str | None:
        return None if self._firmware_version is None else firmware_text(self._firmware_version)

    def close(self) -> None:
        link, self._link, self._rcx = self._link, None, None
        if link is not None:
            link.close()

    # ---- one trial ---------------------------------------------------------------------

    def run_trial(self, trial: TrialSpec, progress: ProgressCallback, abort: threading.Event) -> TrialOutcome:
        if self._rcx is None:
            raise RobotLost(f"the IR tower {self.port} is not open (not connected, or its link was lost)", started=False)
        self._started = False
        try:
            return self._run(trial, progress, abort)
        except TowerLost as exc:
            raise RobotLost(f"{exc}{self._when()}", started=self._started) from exc
        except NoReply as exc:
            raise RobotLost(f"the brick on {self.port} stopped answering{self._when()}: {exc}", started=self._started) from exc
        except LinkError as exc:
            raise TrialFailed(f"IR link failed{self._when()}: {exc}", started=self._started) from exc
        except (RcxError, BridgeNotInstalled) as exc:
            raise TrialFailed(f"brick refused a command: {exc}") from exc
        except LINK_ERRORS as exc:  # an OS-level error the link layer did not see (a port handed in ready-made)
            raise RobotLost(f"the IR tower {self.port} failed{self._when()} ({type(exc).__name__}: {exc})", started=self._started) from exc

    def _when(self) -> str:
        return "" if self._started else " before the trial started"

    def _run(self, trial: TrialSpec, progress: ProgressCallback, abort: threading.Event) -> TrialOutcome:
        rcx, bridge = self._rcx, self.bridge
        battery_before = rcx.battery_mv()
        if battery_before < self.min_battery_mv:
            raise TrialFailed(f"battery at {battery_before} mV, below the {self.min_battery_mv} mV minimum: change the batteries")
        self._ensure_bridge_running()
        self._stop_leftover_trial()
        self._tag = self._tag % 30000 + 1
        tag = self._tag

        with self._phase() as download:
            for variable, value in bridge.genome_bytes(trial.genome).items():
                rcx.set_variable(variable, value)
            rcx.set_variable(bridge.var("duration"), bridge.duration_units(trial.trial_seconds))
            walk_s = trial.start_pose.walk_seconds if trial.start_pose.policy == START_POSE_RANDOM_WALK else 0.0
            rcx.set_variable(bridge.var("walk_duration"), bridge.duration_units(walk_s) if walk_s else 0)
            rcx.set_variable(bridge.var("trial_tag"), tag)
            try:
                rcx.set_variable(bridge.var("command"), bridge.Command.START)
            except LinkError:
                self._abort_quietly()  # the START may have arrived even though its reply did not
                raise
            self._started = True
        try:
            rotation, status, result_read, timing = self._await_result(trial, tag, progress, abort, walk_s)
        except BaseException:
            # Whatever ends the wait early, the brick must not go on driving a
            # trial nobody will read: the next one would wait for it.
            self._abort_quietly()
            raise

        farthest = timing.pop("farthest_count")
        # The brick's own clock (the polls' wall times are kept too; the emulator's virtual time runs faster than the wall's).
        # The result is already final: a lost reply here costs the figure, never the measurement.
        try:
            timing["random_walk_s"] = rcx.get_variable(bridge.var("walk_time")) * bridge.duration_unit_ms / 1000 if walk_s else 0.0
        except LinkError:
            timing["random_walk_s"] = None
        status = bridge.Status(status)
        if status != bridge.Status.OK:
            raise TrialFailed(f"the bridge ended the trial with status {status.name}")
        battery_after = rcx.battery_mv()
        progress(trial.trial_seconds, {"rotation_count": rotation})
        return TrialOutcome(
            fitness=float(rotation),
            battery_start_v=battery_before / 1000,
            battery_end_v=battery_after / 1000,
            raw={
                "backend": self.name,
                "rotation_count": rotation,
                "trial_tag": tag,
                "battery_mv_before": battery_before,
                "battery_mv_after": battery_after,
                "bridge_status": status.name,
                "start_pose_policy": trial.start_pose.policy,
                # The walk's time on the brick's clock, and the walk's and the trial's as the PC's polls saw them.
                "timing": timing,
                **rcx_wallfollower.wedge_report(max(farthest, abs(rotation)), trial.trial_seconds),
                # The per-trial link cost is kept small: genome + start, and the final poll.
                "overhead": {"download_and_start": download.figures, "result_read": result_read.figures},
                "link": asdict(self._link.stats),
            },
        )

    def _await_result(self, trial: TrialSpec, tag: int, progress: ProgressCallback, abort: threading.Event, walk_s: float = 0.0):
        """Poll until the bridge has finished *this* trial.

        Returns (rotation, status, link figures of the last poll, timing): the
        timing holds the walk's and the trial's seconds as the polls saw them,
        and the farthest count any poll read (for the wedge report).
        """
        rcx, bridge = self._rcx, self.bridge
        started = time.monotonic()
        # The bridge times the trial itself; past this the brick is not doing what we asked.
        # The walk may back off for WALK_CLEAR_MAX units after its time.
        walk_budget = walk_s + bridge.number("WALK_CLEAR_MAX") * bridge.duration_unit_ms / 1000 if walk_s else 0.0
        deadline = started + (trial.trial_seconds + walk_budget) * RESULT_DEADLINE_FACTOR + RESULT_DEADLINE_MARGIN_S
        trial_started: float | None = None
        farthest = 0
        failed_polls = 0

        def timing() -> dict[str, Any]:
            now = time.monotonic()
            began = trial_started if trial_started is not None else now
            return {"polled_walk_s": round(began - started, 2), "polled_trial_s": round(now - began, 2), "farthest_count": farthest}

        while True:
            if abort.is_set():
                raise TrialAborted("trial aborted on request; the brick was told to stop")
            if time.monotonic() > deadline:
                raise TrialFailed(f"no result from the brick {time.monotonic() - started:.0f} s after the start of a {trial.trial_seconds:g} s trial")
            with self._phase() as poll:
                try:
                    # The bridge writes VAR_DONE last, so a status read after done == 1 is final.
                    done = rcx.get_variable(bridge.var("done"))
                    status = rcx.get_variable(bridge.var("status"))
                    if status == bridge.Status.NONE:
                        raise TrialFailed("the brick reset during the trial (bridge status NONE); the trial must be run again")
                    if done == 1 and rcx.get_variable(bridge.var("result_tag")) == tag:
                        rotation = rcx.get_variable(bridge.var("rotation"))
                        # A reset between the reads above would leave rotation 0: done must still be 1.
                        if rcx.get_variable(bridge.var("done")) != 1:
                            raise TrialFailed("the brick reset while its result was read; the trial must be run again")
                        return rotation, status, poll, timing()
                    if status == bridge.Status.WALKING:
                        progress(0.0, {"random_walk_s": round(time.monotonic() - started, 1)})
                    elif status == bridge.Status.RUNNING:
                        if trial_started is None:
                            trial_started = time.monotonic()
                        count = rcx.get_variable(bridge.var("rotation"))
                        farthest = max(farthest, abs(count))
                        progress(time.monotonic() - trial_started, {"rotation_count": count})
                    failed_polls = 0
                except LinkError as exc:
                    failed_polls += 1
                    if failed_polls >= LOST_CONTACT_POLLS:
                        raise RobotLost(f"lost contact with the brick on {self.port}: {failed_polls} polls in a row failed (last: {exc})") from exc
            abort.wait(self.poll_seconds)

    def _stop_leftover_trial(self, timeout_s: float = 5.0) -> None:
        """A trial still running on the brick (one we gave up on) is stopped before a new one starts."""
        rcx, bridge = self._rcx, self.bridge
        busy = (bridge.Status.RUNNING, bridge.Status.WALKING)
        if rcx.get_variable(bridge.var("status")) not in busy:
            return
        rcx.set_variable(bridge.var("command"), bridge.Command.ABORT)
        deadline = time.monotonic() + timeout_s
        while rcx.get_variable(bridge.var("status")) in busy:
            if time.monotonic() > deadline:
                raise TrialFailed("the brick keeps running an earlier trial and does not stop")
            time.sleep(0.05)

    def _abort_quietly(self) -> None:
        try:
            self._rcx.set_variable(self.bridge.var("command"), self.bridge.Command.ABORT)
        except RcxError:
            pass  # best effort; _stop_leftover_trial checks again before the next trial

    @contextlib.contextmanager
    def _phase(self):
        phase = _LinkPhase(self._link)
        try:
            yield phase
        finally:
            phase.finish()


class _LinkPhase:
    """Wall time and IR bytes of one part of a trial."""

    def __init__(self, link: RcxLink) -> None:
        self._link = link
        self._before = asdict(link.stats)
        self._t0 = time.monotonic()
        self.figures: dict[str, float] = {}

    def finish(self) -> None:
        after = asdict(self._link.stats)
        self.figures = {"seconds": round(time.monotonic() - self._t0, 5), **{k: after[k] - self._before[k] for k in ("exchanges", "retries", "bytes_sent", "bytes_received")}}
