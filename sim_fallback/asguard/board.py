"""The AsGuard rover's main board, emulated: the CAN contract on one side, the MuJoCo rover on the other.

    bus = can.Bus(interface="virtual", channel="asguard")     # or an SlcanDevice (slcan_device.py)
    with BoardEmulator(bus, BoardSettings(realtime_factor=0)) as board:
        ...                                                   # the PC side talks on its own bus

The link is anything with python-can's ``send(msg, timeout)`` and
``recv(timeout)``: a ``can.BusABC`` (``virtual``, ``socketcan``) or the
device end of an SLCAN adapter.  The board behaves as firmware/asguard's
contract (asguard.dbc) says:

* BOARD_STATUS every 100 ms of wall time, whatever else happens
  (IDLE -> POSITIONING -> RUNNING -> DONE, or FAULT), with the battery
  voltage sagging a little per trial and under load;
* GAIT_PARAMS is stored; TRIAL_START with no GAIT_PARAMS since the last
  result answers NO_GAIT, one while a trial runs answers BAD_REQUEST (for
  the new trial id; the running one goes on);
* otherwise the board is POSITIONING while the rover lands with its wheels
  at their start angles, then RUNNING: the gait runs on
  ``RoverSimulation`` (sim_fallback/asguard/rover.py) in chunks of
  ``chunk_s`` simulated seconds, streaming IMU_TELEMETRY (sample_index
  counts 250 Hz frames), paced at ``realtime_factor`` simulated seconds per wall
  second (0: as fast as the CPU goes), and ends in TRIAL_RESULT OK or FALLEN
  with the distance and the IMU's estimate of the vertical deviation;
* just before the TRIAL_RESULT of every trial that ran (OK, FALLEN,
  MOTOR_FAULT, ABORTED; not a refusal), SIM_TRUTH: the ground-truth
  deviation of the whole robot's COM and of the IMU's mounting point, which
  only a simulator knows (``sim_truth=False``: none, as a real board);
* TRIAL_ABORT with the running trial's id stops it: TRIAL_RESULT ABORTED
  at once (even while positioning), with what was measured up to the last
  chunk; the next TRIAL_START may follow straight away;
* a frame it cannot decode (bus noise, another node, an error frame) is
  logged and ignored: a real board must not crash on it.

The simulation's seed is ``trial_seed(settings.seed, trial_id)``, so a
trial repeated under the same id repeats bit for bit and
``simulate_trial(gait, duration, seed=trial_seed(...))`` predicts it.

Fault injection (tests, ``evohil sim asguard``): ``drop_result_of`` trial
numbers (1-based, counting the trials the board runs) lose their
TRIAL_RESULT and SIM_TRUTH; ``motor_fault`` stops one trial after some
simulated seconds with MOTOR_FAULT, the motor's fault bit and state FAULT
until the next TRIAL_START re-initialises the drivers; ``telemetry=False``
streams none.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Callable, Protocol

import can
import numpy as np

from protocols.asguard import contract
from protocols.asguard.contract import BoardState, ContractError, Fault, GaitParams, TrialAbort, TrialStart, TrialStatus
from robot_kinds.asguard_gait import Gait

from .rover import DROP_SETTLE_SECONDS, RoverSettings, RoverSimulation, RoverTrial

log = logging.getLogger(__name__)

RECEIVE_SLICE_S = 0.05  # how long one recv() blocks: close() is noticed this often
SEND_TIMEOUT_S = 0.5


class FrameLink(Protocol):
    """What the board needs of a bus: python-can's BusABC has it, so does SlcanDevice."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None: ...
    def recv(self, timeout: float | None = None) -> can.Message | None: ...


@dataclass(frozen=True)
class MotorFaultPlan:
    """One motor gives up ``after_s`` simulated seconds into the board's ``trial_number``-th trial."""

    after_s: float
    trial_number: int = 1
    motor: Fault = Fault.MOTOR_FL


@dataclass(frozen=True)
class Battery:
    """A 6-cell LiPo (an assumption: the seed gives no figures): full at 25.2 V, low at 3.6 V a cell."""

    full_v: float = 25.2
    sag_per_trial_v: float = 0.01
    load_drop_v: float = 0.4  # internal resistance while the four motors draw current
    low_v: float = 21.6

    def voltage(self, trials_run: int, under_load: bool) -> float:
        return self.full_v - self.sag_per_trial_v * trials_run - (self.load_drop_v if under_load else 0.0)


@dataclass(frozen=True)
class BoardSettings:
    realtime_factor: float = 0.0  # simulated seconds per wall second; 0 = as fast as possible
    telemetry: bool = True
    sim_truth: bool = True  # SIM_TRUTH before each result: the simulator's ground truth, which no real board sends
    seed: int = 0
    drop_result_of: frozenset[int] = frozenset()
    motor_fault: MotorFaultPlan | None = None
    chunk_s: float = 0.05  # simulated time between looks at an abort
    rover: RoverSettings = field(default_factory=RoverSettings)
    battery: Battery = field(default_factory=Battery)

    def __post_init__(self) -> None:
        if self.realtime_factor < 0:
            raise ValueError(f"realtime_factor must be >= 0, got {self.realtime_factor}")
        if self.chunk_s <= 0:
            raise ValueError(f"chunk_s must be > 0, got {self.chunk_s}")
        object.__setattr__(self, "drop_result_of", frozenset(self.drop_result_of))


def trial_seed(base_seed: int, trial_id: int) -> int:
    """The rover simulation's seed for a trial: one number from both, independent streams per id."""
    return int(np.random.SeedSequence([base_seed & 0xFFFFFFFF, trial_id]).generate_state(1)[0])


@dataclass
class _Snapshot:
    """What the heartbeat reports; written by the trial thread, read by the heartbeat thread."""

    state: BoardState = BoardState.IDLE
    faults: Fault = Fault(0)
    trial_id: int = 0
    elapsed_s: float = 0.0
    trials_run: int = 0


def _nothing_measured() -> RoverTrial:
    """A trial's figures before its first chunk has run (an abort while positioning)."""
    return RoverTrial(distance_m=0.0, com_deviation_mm=0.0, imu_point_deviation_mm=0.0, imu_deviation_mm=0.0, fallen=False,
                      seconds=0.0, com_heights=None, telemetry=None)


@dataclass
class _Trial:
    start: TrialStart
    gait: Gait
    number: int  # 1-based count of trials this board ran
    abort: threading.Event = field(default_factory=threading.Event)
    measured: RoverTrial = field(default_factory=_nothing_measured)  # after the last chunk (for an abort)
    ended: bool = False  # its result is decided (sent or dropped); guarded by the board's lock


class BoardEmulator:
    """The board: three threads (receive, heartbeat, trial) on one link.

    ``start()`` (or ``with``) starts them, ``close()`` stops them; the link
    stays the caller's to shut down.  TRIAL_START's fitness_mode changes
    nothing: the board measures distance and deviation on every trial.
    """

    def __init__(self, link: FrameLink, settings: BoardSettings = BoardSettings(), clock: Callable[[], float] = time.monotonic) -> None:
        self.link = link
        self.settings = settings
        self._clock = clock
        self._lock = threading.Lock()  # guards the fields below
        self._snapshot = _Snapshot()
        self._gait: GaitParams | None = None  # since the last result
        self._running: _Trial | None = None
        self.undecodable_frames = 0
        self._send_lock = threading.Lock()  # one CAN controller: one frame at a time
        self._trials: queue.SimpleQueue[_Trial | None] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._receive_loop, name="asguard board rx", daemon=True),
            threading.Thread(target=self._heartbeat_loop, name="asguard board heartbeat", daemon=True),
            threading.Thread(target=self._trial_loop, name="asguard board trial", daemon=True),
        ]
        self._started = False

    def start(self) -> "BoardEmulator":
        if not self._started:
            self._started = True
            for thread in self._threads:
                thread.start()
        return self

    def close(self) -> None:
        """Stop every thread (a running trial is abandoned without a result, as at power-off)."""
        self._stop.set()
        with self._lock:
            if self._running is not None:
                self._running.abort.set()
        self._trials.put(None)
        if self._started:
            for thread in self._threads:
                thread.join(timeout=5.0)

    def __enter__(self) -> "BoardEmulator":
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @property
    def state(self) -> BoardState:
        with self._lock:
            return self._snapshot.state

    # -- sending -------------------------------------------------------------------
    def _send(self, message: can.Message) -> None:
        try:
            with self._send_lock:
                self.link.send(message, timeout=SEND_TIMEOUT_S)
        except (can.CanError, OSError) as error:
            log.warning("board: send of 0x%03X failed: %s", message.arbitration_id, error)

    def _send_result(self, trial_id: int, status: TrialStatus, distance_m: float = 0.0, deviation_mm: float = 0.0) -> None:
        self._send(contract.encode_result(trial_id, distance_m, deviation_mm, status))

    # -- receive thread ---------------------------------------------------------------
    def _receive_loop(self) -> None:
        while not self._stop.is_set():
            try:
                frame = self.link.recv(RECEIVE_SLICE_S)
            except (can.CanError, OSError) as error:
                log.warning("board: receive failed: %s", error)
                self._stop.wait(RECEIVE_SLICE_S)
                continue
            if frame is not None:
                self._on_frame(frame)

    def _on_frame(self, frame: can.Message) -> None:
        try:
            message = contract.decode(frame)
        except ContractError as error:
            self.undecodable_frames += 1
            log.info("board: ignored a frame it cannot decode: %s", error)
            return
        handler = self._HANDLERS.get(type(message))
        if handler is None:  # a board -> PC frame: another board's, or an echo
            log.debug("board: ignored %s", type(message).__name__)
            return
        handler(self, message)

    def _on_gait(self, message: GaitParams) -> None:
        with self._lock:
            self._gait = message

    def _on_trial_start(self, start: TrialStart) -> None:
        with self._lock:
            if self._running is not None:
                refusal = TrialStatus.BAD_REQUEST
            elif self._gait is None:
                refusal = TrialStatus.NO_GAIT
            else:
                refusal = None
                self._snapshot.trials_run += 1
                trial = _Trial(start, Gait(self._gait.params, start.omega_max), self._snapshot.trials_run)
                self._running, self._gait = trial, None
                self._snapshot = replace(self._snapshot, state=BoardState.POSITIONING, faults=Fault(0), trial_id=start.trial_id, elapsed_s=0.0)
        if refusal is not None:
            log.info("board: trial %d refused: %s", start.trial_id, refusal.name)
            self._send_result(start.trial_id, refusal)
            return
        self._trials.put(trial)

    def _on_abort(self, message: TrialAbort) -> None:
        # Answered here and now, as firmware stops its wheels within a control tick; the trial
        # thread only notices and discards its simulation (which may still be landing).
        with self._lock:
            trial = self._running
        if trial is None or trial.start.trial_id != message.trial_id:
            log.info("board: TRIAL_ABORT for %d, which is not running", message.trial_id)
            return
        trial.abort.set()
        self._end_trial(trial, TrialStatus.ABORTED, trial.measured, BoardState.DONE, Fault(0))

    _HANDLERS: dict[type, Callable[["BoardEmulator", object], None]] = {
        GaitParams: _on_gait,
        TrialStart: _on_trial_start,
        TrialAbort: _on_abort,
    }

    # -- heartbeat thread -------------------------------------------------------------
    def _heartbeat_loop(self) -> None:
        period = 1.0 / contract.STATUS_RATE_HZ
        due = self._clock()
        while not self._stop.is_set():
            self._send(self._status_frame())
            due += period
            if due < self._clock():  # fell behind (a stalled link): no burst of late beats
                due = self._clock() + period
            self._stop.wait(max(0.0, due - self._clock()))

    def _status_frame(self) -> can.Message:
        with self._lock:
            snapshot = replace(self._snapshot)
        battery = self.settings.battery
        voltage = battery.voltage(snapshot.trials_run, under_load=snapshot.state == BoardState.RUNNING)
        faults = snapshot.faults | (Fault.LOW_BATTERY if voltage < battery.low_v else Fault(0))
        # Marked as the emulator's, so a daemon declares it and its trials are never stored as hardware's (issue 28).
        return contract.mark_emulator(contract.encode_status(snapshot.state, faults, voltage, snapshot.trial_id, round(snapshot.elapsed_s * 1000)))

    # -- trial thread -----------------------------------------------------------------
    def _trial_loop(self) -> None:
        while True:
            trial = self._trials.get()
            if trial is None or self._stop.is_set():
                return
            try:
                self._run(trial)
            except Exception:  # a crashed trial must not kill the board: report and go on
                log.exception("board: trial %d failed", trial.start.trial_id)
                self._end_trial(trial, TrialStatus.MOTOR_FAULT, trial.measured, BoardState.FAULT, Fault(0))

    def _run(self, trial: _Trial) -> None:
        pacer = _Pacer(self.settings.realtime_factor, self._clock, trial.abort)
        seed = trial_seed(self.settings.seed, trial.start.trial_id)
        simulation = RoverSimulation(trial.gait, self.settings.rover, seed, seconds=trial.start.duration_s)
        pacer.wait_until(DROP_SETTLE_SECONDS)  # the landing RoverSimulation just ran: the wheels going to their start angles
        pacer.restart()
        self._update(trial, state=BoardState.RUNNING)
        status = self._drive(trial, simulation, pacer)
        if self._stop.is_set():
            return  # powered off mid-trial: no result
        outcome = simulation.result()
        if status is None:
            status = TrialStatus.FALLEN if outcome.fallen else TrialStatus.OK
        faulted = status == TrialStatus.MOTOR_FAULT
        motor = self.settings.motor_fault.motor if faulted and self.settings.motor_fault else Fault(0)
        self._end_trial(trial, status, outcome, BoardState.FAULT if faulted else BoardState.DONE, motor)

    def _drive(self, trial: _Trial, simulation: RoverSimulation, pacer: "_Pacer") -> TrialStatus | None:
        """Run the simulation chunk by chunk; the status that cut it short, or None if it ran out."""
        fault_at = self._fault_time(trial)
        while not simulation.finished:
            if trial.abort.is_set():
                return TrialStatus.ABORTED
            if fault_at is not None and simulation.elapsed >= fault_at - 1e-9:
                return TrialStatus.MOTOR_FAULT
            step = self.settings.chunk_s if fault_at is None else min(self.settings.chunk_s, fault_at - simulation.elapsed)
            self._stream(trial, simulation.advance(step), pacer)
            trial.measured = simulation.result()
            self._update(trial, elapsed_s=simulation.elapsed)
            pacer.wait_until(simulation.elapsed)
        return None

    def _stream(self, trial: _Trial, samples: list[tuple[int, float, float]], pacer: "_Pacer") -> None:
        """IMU_TELEMETRY for one chunk's samples, each at its own time when paced."""
        rover = self.settings.rover
        samples_per_frame = round(rover.imu_rate_hz / rover.telemetry_rate_hz)
        for imu_index, vertical_acceleration, roll_angle in samples:
            frame_index = imu_index // samples_per_frame  # the contract counts telemetry frames at 250 Hz
            if not pacer.wait_until(frame_index / rover.telemetry_rate_hz):
                return
            if self.settings.telemetry:
                self._send(contract.encode_telemetry(trial.start.trial_id, frame_index & 0xFFFF, vertical_acceleration, roll_angle))

    def _fault_time(self, trial: _Trial) -> float | None:
        plan = self.settings.motor_fault
        return plan.after_s if plan is not None and plan.trial_number == trial.number else None

    # -- the end of a trial (trial thread, or the receive thread for an abort) -------------------
    def _end_trial(self, trial: _Trial, status: TrialStatus, measured: RoverTrial, state: BoardState, faults: Fault) -> None:
        """Decide the trial's result once: the first caller wins (an abort races the trial's own end).

        SIM_TRUTH goes first, so a PC has the truth in hand when the result ends its wait.
        """
        with self._lock:
            if trial.ended:
                return
            trial.ended = True
            if self._running is trial:
                self._running = None
                self._snapshot = replace(self._snapshot, state=state, faults=faults)
            self._gait = None  # "no GAIT_PARAMS since the last result" starts now
        trial_id = trial.start.trial_id
        if trial.number in self.settings.drop_result_of:
            log.info("board: dropping the result and the SIM_TRUTH of trial %d (#%d) as asked", trial_id, trial.number)
            return
        if self.settings.sim_truth:
            self._send(contract.encode_sim_truth(trial_id, measured.com_deviation_mm, measured.imu_point_deviation_mm))
        log.info("board: trial %d %s, %.3f m, %.2f mm (truth: COM %.2f mm, IMU point %.2f mm)", trial_id, status.name,
                 measured.distance_m, measured.imu_deviation_mm, measured.com_deviation_mm, measured.imu_point_deviation_mm)
        self._send_result(trial_id, status, measured.distance_m, measured.imu_deviation_mm)

    def _update(self, trial: _Trial, **changes: object) -> None:
        """Change the heartbeat's view, if ``trial`` is still the board's current one."""
        with self._lock:
            if self._running is trial:
                self._snapshot = replace(self._snapshot, **changes)


class _Pacer:
    """Holds simulated time to ``realtime_factor`` x wall time; an abort (or close) cuts a wait short."""

    def __init__(self, realtime_factor: float, clock: Callable[[], float], abort: threading.Event) -> None:
        self.realtime_factor = realtime_factor
        self._clock = clock
        self._abort = abort
        self.restart()

    def restart(self) -> None:
        """Simulated time 0 is now."""
        self._wall_start = self._clock()

    def wait_until(self, simulated_s: float) -> bool:
        """False if aborted meanwhile."""
        if self.realtime_factor > 0:
            delay = self._wall_start + simulated_s / self.realtime_factor - self._clock()
            if delay > 0:
                return not self._abort.wait(delay)
        return not self._abort.is_set()


__all__ = ["Battery", "BoardEmulator", "BoardSettings", "FrameLink", "MotorFaultPlan", "trial_seed"]
