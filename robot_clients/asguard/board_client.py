"""The PC's side of one AsGuard trial over CAN: frames in order, deadlines, and what the board said.

The middle layer of the CAN side (STYLE.md: DBC codec -> board client ->
backend).  It knows the contract's messages (protocols/asguard/contract.py)
and the trial sequence of firmware/asguard/README.md; it knows nothing about
genomes, leases or the server.  It talks to any python-can bus; which one
(socketcan, slcan, virtual) is the caller's configuration.

Sequence: GAIT_PARAMS, TRIAL_START; then BOARD_STATUS heartbeats (10 Hz),
optional IMU_TELEMETRY (250 Hz) and one TRIAL_RESULT with the trial id;
an emulated board sends SIM_TRUTH (its ground truth) just before that result.
Everything that is not that result before the deadline is a failure with a
reason: a board that falls silent (no heartbeat), a fault bit, an error frame
on the bus, a send that fails, a result that never comes.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from protocols.asguard import contract
from protocols.asguard.contract import BoardState, BoardStatus, ContractError, Fault, ImuTelemetry, SimTruth, TrialResult, TrialStatus

RECEIVE_SLICE_S = 0.05  # how long one recv() may block: abort and deadlines are checked this often
ABORT_ACK_TIMEOUT_S = 2.0  # a board stops within one control chunk; this is generous


class BoardTrialError(Exception):
    """The trial did not end in a result the PC can trust; the message says why, for the operator."""


class BoardTrialAborted(BoardTrialError):
    pass


class BoardEndedTrial(BoardTrialError):
    """The board itself ended the trial with a failure status: it is idle again, nothing to abort."""


class BoardLost(BoardTrialError):
    """Not this trial's fault: the board or the link is gone (silence, failed sends)."""


@dataclass
class TrialFrames:
    """What one trial brought back, beyond the result itself."""

    result: TrialResult
    telemetry: list[ImuTelemetry] = field(default_factory=list)
    last_status: BoardStatus | None = None
    statuses: int = 0
    undecodable_frames: int = 0
    seconds: float = 0.0  # wall time from TRIAL_START to TRIAL_RESULT
    sim_truth: SimTruth | None = None  # an emulated board's ground truth; a real board sends none
    first_status: BoardStatus | None = None  # the first heartbeat of the trial: its battery at the start


class BoardClient:
    """One board on one bus.  Not thread-safe: one trial at a time, as a robot runs one."""

    def __init__(self, bus: can.BusABC, heartbeat_timeout_s: float = 1.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.bus = bus
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self._clock = clock
        # Whether the last heartbeat carried the emulator's mark (protocols/emulators.py); None before the first.
        self.board_is_emulator: bool | None = None

    def wait_for_status(self, timeout_s: float, lost: bool = False) -> BoardStatus:
        """The board's next heartbeat; BoardTrialError (BoardLost if ``lost``) if it says nothing for timeout_s."""
        deadline = self._clock() + timeout_s
        while (left := deadline - self._clock()) > 0:
            frame = self._receive(min(left, RECEIVE_SLICE_S))
            message = self._decoded(frame)
            if isinstance(message, BoardStatus):
                self.board_is_emulator = contract.is_from_emulator(frame)
                return message
        error = BoardLost if lost else BoardTrialError
        raise error(f"no BOARD_STATUS heartbeat from the board within {timeout_s:g} s (is it powered, on this bus, at {contract.BITRATE} bit/s?)")

    def run_trial(
        self,
        trial_id: int,
        gait_params: tuple[float, ...],
        duration_s: float,
        fitness_mode: int,
        omega_max: float,
        result_margin_s: float,
        abort: threading.Event,
        on_status: Callable[[BoardStatus], None] | None = None,
    ) -> TrialFrames:
        """Download, start, wait.  Returns the frames of a trusted trial; raises BoardTrialError otherwise.

        ``trial_id`` is the id on the wire; the backend passes the lease id,
        which differs for every attempt, so a late frame of an earlier
        attempt can never count for this one.  Whatever goes wrong after
        TRIAL_START, the board is told to stop (TRIAL_ABORT) before this
        returns: a board left running would refuse the next trial.
        """
        # Encoded before anything is sent: a trial the contract cannot carry (ContractError) never reaches the bus.
        frames = (contract.encode_gait(gait_params), contract.encode_trial_start(trial_id, duration_s, fitness_mode, omega_max))
        self._wait_until_idle(abort, result_margin_s)
        for frame in frames:
            self._send(frame)
        try:
            return self._await_result(trial_id, duration_s, result_margin_s, abort, on_status)
        except (BoardLost, BoardTrialAborted, BoardEndedTrial):
            raise  # nobody listening, aborted already, or the board ended it itself: nothing to stop
        except BoardTrialError:
            self._abort(trial_id)
            raise

    def _wait_until_idle(self, abort: threading.Event, result_margin_s: float) -> None:
        """Before a trial: a board still running one (an earlier daemon's, of any length) is let finish."""
        self._drain()
        # The longest trial the contract can start, plus the margin: a board busy for longer does not stop by itself.
        timeout_s = contract.MAX_TRIAL_SECONDS + result_margin_s
        deadline = self._clock() + timeout_s
        while True:
            if abort.is_set():
                raise BoardTrialAborted("trial aborted on request while the board finished another trial")
            status = self.wait_for_status(self.heartbeat_timeout_s, lost=True)
            if status.state not in (BoardState.POSITIONING, BoardState.RUNNING):
                return
            if self._clock() > deadline:
                raise BoardLost(f"the board has been busy with another trial (CAN id low bits {status.trial_id_low}) for {timeout_s:g} s; it does not stop")

    def _await_result(self, trial_id, duration_s, result_margin_s, abort, on_status) -> TrialFrames:
        started = self._clock()
        deadline = started + duration_s + result_margin_s
        low = contract.trial_id_low(trial_id)
        telemetry: list[ImuTelemetry] = []
        sim_truth: SimTruth | None = None
        first_status = last_status = None
        statuses = undecodable = 0
        last_heartbeat = started  # only the board's own heartbeat counts: other nodes may go on talking when it dies
        while True:
            now = self._clock()
            if abort.is_set():
                self._abort(trial_id)
                raise BoardTrialAborted("trial aborted on request; TRIAL_ABORT sent to the board")
            # Silence first: a board that died near the deadline is lost, not just late.
            if now - last_heartbeat > self.heartbeat_timeout_s:
                raise BoardLost(f"the board fell silent: no heartbeat for {now - last_heartbeat:.1f} s during CAN trial id {trial_id}")
            # Past the deadline, an alive board is one heard since: wait that long to tell late from lost.
            if now > deadline and last_heartbeat >= deadline:
                raise BoardTrialError(f"no TRIAL_RESULT for CAN trial id {trial_id} within {duration_s + result_margin_s:g} s of TRIAL_START")
            frame = self._receive(RECEIVE_SLICE_S)
            if frame is None:
                continue
            if frame.is_error_frame:
                raise BoardTrialError(f"CAN error frame on the bus during CAN trial id {trial_id} (wiring, termination or bitrate)")
            try:
                message = contract.decode(frame)
            except ContractError:
                undecodable += 1  # another node's traffic, or noise: not ours to act on
                continue
            if isinstance(message, BoardStatus):
                self.board_is_emulator = contract.is_from_emulator(frame)
                last_heartbeat = self._clock()
                statuses += 1
                last_status = message
                first_status = first_status or message
                if message.trial_id_low == low:  # a heartbeat queued before this trial still shows the last one's fault
                    _check_faults(message, trial_id)
                if on_status is not None:
                    on_status(message)
            elif isinstance(message, ImuTelemetry) and message.trial_id_low == low:
                telemetry.append(message)
            elif isinstance(message, SimTruth) and message.trial_id == trial_id:
                sim_truth = message  # it comes before the result
            elif isinstance(message, TrialResult) and message.trial_id == trial_id:
                # FALLEN is a measurement of the gait (the same gait falls again), not a fault to retry.
                if message.status not in (TrialStatus.OK, TrialStatus.FALLEN):
                    raise BoardEndedTrial(f"the board ended CAN trial id {trial_id} with status {message.status.name}")
                return TrialFrames(message, telemetry, last_status, statuses, undecodable, self._clock() - started, sim_truth, first_status)

    def _abort(self, trial_id: int) -> None:
        """TRIAL_ABORT, then wait a moment for the board's ABORTED result: the next TRIAL_START must find it idle."""
        try:
            self._send(contract.encode_abort(trial_id))
            deadline = self._clock() + ABORT_ACK_TIMEOUT_S
            while (left := deadline - self._clock()) > 0:
                message = self._decoded(self._receive(min(left, RECEIVE_SLICE_S)))
                if isinstance(message, TrialResult) and message.trial_id == trial_id:
                    return
        except BoardTrialError:
            pass  # aborting anyway; the board stops at its own deadline

    def _send(self, message: can.Message) -> None:
        try:
            self.bus.send(message, timeout=0.5)
        except can.CanError as error:
            raise BoardLost(f"CAN send of 0x{message.arbitration_id:03X} failed: {error}") from error

    def _receive(self, timeout: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout)
        except (can.CanError, OSError) as error:  # an adapter unplugged, a TCP bridge closed
            raise BoardLost(f"CAN receive failed: {error}") from error
        except (ValueError, IndexError):
            # python-can's slcan reader parses a garbled line outside its own error handling;
            # that is line noise, and a link that is really dead shows as a silent board.
            return None

    def _drain(self) -> None:
        """Drop frames queued before this trial: old heartbeats would say busy or faulty for the last one."""
        while self._receive(0) is not None:
            pass

    def _decoded(self, frame: can.Message | None):
        if frame is None or frame.is_error_frame:
            return None
        try:
            return contract.decode(frame)
        except ContractError:
            return None


def _check_faults(status: BoardStatus, trial_id: int) -> None:
    # Low battery is a warning the result carries (raw.battery_v), not a reason to throw the trial away.
    serious = status.faults & ~Fault.LOW_BATTERY
    if status.state == BoardState.FAULT or serious:
        raise BoardTrialError(f"the board reports a fault during trial {trial_id}: state {status.state.name}, faults {_fault_names(status.faults)}")


def _fault_names(faults: Fault) -> str:
    return ", ".join(f.name for f in Fault if f in faults and f.name) or "none"
