"""Backend ``asguard-can``: an AsGuard-like leg-wheel rover whose main board is on a CAN bus.

The bus is configured as python-can configures one (its ``interface`` and
``channel``), so the same daemon runs on a lab PC with SocketCAN, a USB
SLCAN adapter, or the board emulator (``evohil sim asguard``):

    evohil robot run --backend asguard-can --can-interface socketcan --can-channel can0 ...
    evohil robot run --backend asguard-can --can-interface slcan --can-channel /dev/ttyACM0 ...
    evohil robot run --backend asguard-can --can-interface slcan --can-channel socket://127.0.0.1:PORT ...

Options (``-o key=value``; ``--can-interface/--can-channel/--can-bitrate`` set the first three):

* ``can_interface``, ``can_channel`` — python-can's; left out, python-can's
  own configuration applies (``CAN_INTERFACE``/``CAN_CHANNEL`` or ~/.canrc);
* ``can_bitrate`` — default the contract's 500 kbit/s (the DBC's);
* ``heartbeat_timeout_s`` — the board counts as dead after this long with no
  frame (default 1 s: ten missed 10 Hz heartbeats);
* ``result_margin_s`` — how long after the trial's length to wait for its
  TRIAL_RESULT (default 5 s);
* ``telemetry_gap_tolerance`` — the share of IMU_TELEMETRY samples that may be
  missing before the recomputed deviation is not trusted (default 0.05).

Per trial: GAIT_PARAMS (the kind's full seven-parameter gait), TRIAL_START
(trial id, length, fitness mode, omega_max), then heartbeats, telemetry and
the result (robot_clients/asguard/board_client.py).  The fitness is the
board's own figure for the run's experiment (distance or vertical
deviation); when telemetry was streamed, the deviation recomputed from it
through the same filter chain (robot_kinds/asguard_imu.py) is reported
beside it in ``raw``; so is an emulated board's ground truth (SIM_TRUTH), as
``sim_com_deviation_mm`` and ``sim_imu_point_deviation_mm``.  A board fault,
a silent board, a lost result or a bus error fails the trial with the
reason, and the server re-queues it.  A board or link that is gone (silence,
a send or receive the bus refuses, an OS-level error of the adapter's port)
is RobotLost: the daemon reconnects before it leases again.  One lost
before TRIAL_START went out fails the trial with ``started=False``: the
board never ran it, and the server does not count the attempt.
"""

from __future__ import annotations

import os
import threading
from typing import Any

import can

from protocols.asguard import contract
from protocols.emulators import emulator_firmware
from robot_clients.asguard.board_client import BoardClient, BoardLost, BoardTrialAborted, BoardTrialError, TrialFrames
from robot_clients.backend import LINK_ERRORS, ProgressCallback, RobotBackend, RobotLost, TrialAborted, TrialFailed, TrialOutcome, TrialSpec
from robot_kinds import asguard_gait
from robot_kinds.asguard_imu import VerticalDeviationFilter, contact_frequency_hz

CONNECT_TIMEOUT_S = 3.0
TRIAL_START_ID = contract.dbc_message("TRIAL_START").frame_id


class _StartSeen:
    """The bus as the board client uses it (send, recv), noting when TRIAL_START went out.

    The board client says why a trial failed, not whether it got as far as
    TRIAL_START; a trial lost before that never started on the board.
    """

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.start_sent = False

    def send(self, message: can.Message, timeout: float | None = None) -> None:
        self.bus.send(message, timeout)
        if message.arbitration_id == TRIAL_START_ID:
            self.start_sent = True

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.bus.recv(timeout)


class AsguardCanBackend(RobotBackend):
    simulated = False  # drives a real board over CAN (or the board emulator behind the same bus)
    name = "asguard-can"
    kinds = (asguard_gait.KIND_NAME,)

    def __init__(
        self,
        can_interface: str | None = None,
        can_channel: str | None = None,
        can_bitrate: int = contract.BITRATE,
        heartbeat_timeout_s: float = 1.0,
        result_margin_s: float = 5.0,
        telemetry_gap_tolerance: float = 0.05,
    ) -> None:
        if heartbeat_timeout_s <= 0 or result_margin_s < 0:
            raise ValueError("heartbeat_timeout_s must be > 0 and result_margin_s >= 0")
        if not 0.0 <= telemetry_gap_tolerance <= 1.0:
            raise ValueError("telemetry_gap_tolerance must be in [0, 1]")
        if can_bitrate != contract.BITRATE:
            # The DBC fixes the bus speed; a node at another bitrate only makes error frames.
            raise ValueError(f"can_bitrate must be the contract's {contract.BITRATE} bit/s, not {can_bitrate}")
        self.can_interface, self.can_channel, self.can_bitrate = can_interface, can_channel, can_bitrate
        self.heartbeat_timeout_s, self.result_margin_s = heartbeat_timeout_s, result_margin_s
        self.telemetry_gap_tolerance = telemetry_gap_tolerance
        self._bus: can.BusABC | None = None
        self._sent: _StartSeen | None = None
        self._board: BoardClient | None = None

    def connect(self) -> dict[str, Any]:
        self._bus = open_bus(self.can_interface, self.can_channel, self.can_bitrate)
        self._sent = _StartSeen(self._bus)
        self._board = BoardClient(self._sent, self.heartbeat_timeout_s)
        try:
            status = self._board.wait_for_status(CONNECT_TIMEOUT_S)
        except BoardTrialError:
            self.close()
            raise
        interface, channel = resolved_bus_config(self.can_interface, self.can_channel)
        return {"backend": self.name, "can_interface": interface, "can_channel": channel, "board_state": status.state.name,
                "battery_v": round(status.battery_v, 3), "faults": status.faults.value}

    def run_trial(self, trial: TrialSpec, progress: ProgressCallback, abort: threading.Event) -> TrialOutcome:
        if self._board is None:
            raise TrialFailed("the CAN bus is not open (connect() was not called or failed)")
        kind = asguard_gait.KIND
        try:
            options = kind.parse_options(trial.kind_options)
            gait = kind.gait(trial.genome, options)
        except ValueError as error:  # GenomeError too: the server validates genomes, so this is a server bug or a tampered lease
            raise TrialFailed(f"the lease is not a valid {kind.name} trial: {error}") from error
        # The lease id goes on the wire, not the trial id: each attempt has its own, so a late
        # frame of an earlier attempt of the same trial can never be taken for this one.
        wire_id = trial.lease_id
        mode = contract.FitnessMode.of_experiment(options["experiment"])

        def on_status(status: contract.BoardStatus) -> None:
            progress(status.elapsed_s, {"battery_v": round(status.battery_v, 3), "board_state": status.state.name})

        self._sent.start_sent = False
        try:
            frames = self._board.run_trial(wire_id, gait.params, trial.trial_seconds, mode, gait.omega_max,
                                           self.result_margin_s, abort, on_status)
        except BoardTrialAborted as error:
            raise TrialAborted(str(error)) from error
        except BoardLost as error:
            raise RobotLost(f"{error} ({self._where()}){self._when()}", started=self._sent.start_sent) from error
        except LINK_ERRORS as error:  # python-can lets some of the port's own errors out (slcan sets write_timeout outside its checks)
            raise RobotLost(f"the CAN adapter failed ({self._where()}: {type(error).__name__}: {error}){self._when()}", started=self._sent.start_sent) from error
        except BoardTrialError as error:
            raise TrialFailed(str(error)) from error
        except contract.ContractError as error:  # a gait, length or id the contract cannot carry; nothing was sent
            raise TrialFailed(f"cannot send this trial over CAN: {error}") from error
        raw = self._raw_report(frames, gait, trial.trial_seconds)
        fitness_key = kind.fitness_name(options)
        if contract.is_at_limit(frames.result, fitness_key):
            # The frame clipped the measurement: the gait did at least this well, or this badly, but not this.
            raise TrialFailed(f"the board's {fitness_key} {raw[fitness_key]} is at the CAN signal's limit: the true value is not known")
        first, last = frames.first_status, frames.last_status
        return TrialOutcome(
            fitness=raw[fitness_key],
            raw=raw,
            battery_start_v=round(first.battery_v, 3) if first else None,
            battery_end_v=round(last.battery_v, 3) if last else None,
        )

    def firmware(self) -> str | None:
        # What the heartbeats said, once the board was heard: None before (the daemon claims its robot before it connects).
        if self._board is None or self._board.board_is_emulator is None:
            return None
        if self._board.board_is_emulator:
            return emulator_firmware("evohil sim asguard (BOARD_STATUS emulator bit), AsGuard CAN contract (asguard.dbc)")
        return "AsGuard board, CAN contract asguard.dbc"

    def _where(self) -> str:
        return f"CAN interface {self.can_interface or '(python-can config)'}, channel {self.can_channel or '(python-can config)'}"

    def _when(self) -> str:
        return "" if self._sent.start_sent else ", before the trial started"

    def _raw_report(self, frames: TrialFrames, gait: asguard_gait.Gait, trial_seconds: float) -> dict[str, Any]:
        raw: dict[str, Any] = {
            "backend": self.name,
            "distance_m": frames.result.distance_m,
            "vertical_deviation_mm": frames.result.vertical_deviation_mm,
            "omega_max": round(gait.omega_max, 4),
            "trial_wall_s": round(frames.seconds, 3),
            "heartbeats": frames.statuses,
            "can_trial_id": frames.result.trial_id,
        }
        if frames.result.status == contract.TrialStatus.FALLEN:
            raw["fallen"] = True
        if frames.last_status is not None:
            raw["battery_v"] = round(frames.last_status.battery_v, 3)
        if frames.undecodable_frames:
            raw["undecodable_frames"] = frames.undecodable_frames
        if frames.sim_truth is not None:  # only an emulated board knows it
            raw["sim_com_deviation_mm"] = frames.sim_truth.com_deviation_mm
            raw["sim_imu_point_deviation_mm"] = frames.sim_truth.imu_point_deviation_mm
        if frames.telemetry:
            raw.update(recompute_deviation(frames.telemetry, gait, trial_seconds, self.telemetry_gap_tolerance))
        return raw

    def close(self) -> None:
        bus, self._bus, self._sent, self._board = self._bus, None, None, None
        if bus is not None:
            try:
                bus.shutdown()
            except (can.CanError, OSError):
                pass  # a dead link (pty gone, adapter unplugged) cannot be closed politely; it is closed anyway


def open_bus(interface: str | None, channel: str | None, bitrate: int) -> can.BusABC:
    """A python-can bus from our options, python-can's own configuration filling what is left out."""
    kwargs: dict[str, Any] = {"bitrate": bitrate}
    if interface is not None:
        kwargs["interface"] = interface
    if channel is not None:
        kwargs["channel"] = channel
    # A symlink to a pty too (a udev name, or the emulator's --link).
    if interface == "slcan" and channel is not None and (channel.startswith("socket://") or os.path.realpath(channel).startswith("/dev/pts/")):
        # python-can waits 2 s after opening for a USB adapter to boot; an emulator or TCP bridge is ready at once.
        kwargs["sleep_after_open"] = 0
    try:
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError) as error:
        where = f"interface {interface or '(python-can config)'}, channel {channel or '(python-can config)'}"
        raise ConnectionError(f"cannot open the CAN bus ({where}): {error}") from error


def resolved_bus_config(interface: str | None, channel: str | None) -> tuple[str, str]:
    """The interface and channel python-can opened, our options filled from its own configuration (a bus's channel_info
    is often just 'unknown', as slcan's is)."""
    given = {key: value for key, value in (("interface", interface), ("channel", channel)) if value is not None}
    try:
        config = can.util.load_config(config=given)
    except (can.CanError, ValueError):  # the bus is open, so this is only for the log line
        config = given
    return str(config.get("interface", "unknown")), str(config.get("channel", "unknown"))


def recompute_deviation(telemetry: list[contract.ImuTelemetry], gait: asguard_gait.Gait, trial_seconds: float, gap_tolerance: float) -> dict[str, Any]:
    """The vertical deviation again, from the streamed accelerations, through the board's own filter chain."""
    by_index = {sample.sample_index: sample.vertical_acceleration for sample in telemetry}
    expected = int(round(trial_seconds * contract.TELEMETRY_RATE_HZ))
    missing = sum(1 for i in range(expected) if i not in by_index)
    report: dict[str, Any] = {"telemetry_samples": len(by_index), "telemetry_missing": missing}
    if expected == 0 or missing > gap_tolerance * expected:
        report["telemetry_vertical_deviation_mm"] = None
        report["telemetry_note"] = f"{missing} of {expected} telemetry samples missing: too many to recompute"
        return report
    chain = VerticalDeviationFilter(contract.TELEMETRY_RATE_HZ, contact_frequency_hz(gait))
    last = 0.0
    for i in range(expected):
        last = by_index.get(i, last)  # a lost frame repeats the sample before it
        chain.add(last)
    report["telemetry_vertical_deviation_mm"] = round(chain.deviation_mm(), 4)
    return report
