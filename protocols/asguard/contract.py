"""The AsGuard CAN contract on the PC side: typed frames over ``firmware/asguard/asguard.dbc``.

The DBC is the one definition of ids, bit layouts, scales, ranges and value
tables; this module reads it with cantools and adds what a DBC cannot say:
Python types, and which values are errors.  The C twin is
``firmware/asguard/asguard_can.c``; both are held to the same test vectors.

Range handling, the same in Python and C:

* NaN and infinity are refused (:class:`ContractError`) everywhere.
* A value outside the signal's ``[minimum, maximum]`` is refused -- except
  on signals with the DBC attribute ``EvohilSaturating`` = 1, the board's
  measurements (distance, deviation, acceleration, roll, battery, elapsed
  time, and an emulated board's ground truths in SIM_TRUTH), which are
  clipped to their range as an ADC clips: a board must report something,
  and the clipped deviation is the worst one the frame can carry.  The PC's
  commands are never clipped.
* raw = round(value / factor), ties to even (Python's ``round``, C's ``rint``).
* Decoding refuses an unknown id, a DLC other than 8, and a raw value outside
  the signal's range (a status of 7, a duration of 0 ms: a corrupted frame).

This layer knows nothing about leases or trials' lifetimes; the board client
and the backend build on it.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
import numbers
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path
from typing import Any, ClassVar, Sequence, Union

import can
import cantools
from cantools.database.can import Database
from cantools.database.can import Message as DbcMessage
from cantools.database.can import Signal

from protocols.emulators import ASGUARD_EMULATOR_STATUS_BIT
from robot_kinds.asguard_gait import GAIT_PARAMETERS, Gait, GenomeError, validate_gait_params

# firmware/asguard/ in the repository, package evohil_firmware.asguard in the wheel (see setup.py).
FIRMWARE_DIR = Path(str(files("evohil_firmware.asguard")))
DBC_PATH = FIRMWARE_DIR / "asguard.dbc"

FRAME_DLC = 8  # every frame of the contract carries 8 bytes
SATURATING_ATTRIBUTE = "EvohilSaturating"


class ContractError(ValueError):
    """A value or a frame that the AsGuard CAN contract does not allow."""


@functools.cache
def database() -> Database:
    """The contract, loaded once, in cantools' strict mode (no overlapping signals, all inside their frames)."""
    return cantools.database.load_file(DBC_PATH, strict=True)


def dbc_message(name: str) -> DbcMessage:
    return database().get_message_by_name(name)


def _cycle_hz(message_name: str) -> float:
    return 1000.0 / dbc_message(message_name).cycle_time


BITRATE: int = int(database().dbc.attributes["Baudrate"].value)
TELEMETRY_RATE_HZ = _cycle_hz("IMU_TELEMETRY")  # sample_index / this = seconds since the start
STATUS_RATE_HZ = _cycle_hz("BOARD_STATUS")  # the heartbeat
# The longest trial TRIAL_START can carry (its duration_ms signal's maximum).
MAX_TRIAL_SECONDS = dbc_message("TRIAL_START").get_signal_by_name("duration_ms").maximum / 1000.0


# -- enums: the DBC's value tables, checked at import ----------------------------


class FitnessMode(enum.IntEnum):
    """TRIAL_START.fitness_mode; the names are robot_kinds.asguard_gait.Experiment's, upper-case."""

    DISTANCE = 0
    VERTICAL = 1

    @classmethod
    def of_experiment(cls, experiment: str) -> "FitnessMode":
        """The mode for a kind_options ``experiment`` ("distance" / "vertical")."""
        return cls[experiment.upper()]


class TrialStatus(enum.IntEnum):
    """TRIAL_RESULT.status: how a trial ended."""

    OK = 0
    TIMEOUT = 1
    FALLEN = 2
    MOTOR_FAULT = 3
    ABORTED = 4
    NO_GAIT = 5  # a TRIAL_START with no GAIT_PARAMS since the last result
    BAD_REQUEST = 6  # a TRIAL_START while a trial runs


class BoardState(enum.IntEnum):
    """BOARD_STATUS.state."""

    IDLE = 0
    POSITIONING = 1  # wheels moving to their start angles (phase * segment)
    RUNNING = 2
    DONE = 3
    FAULT = 4


class Fault(enum.IntFlag):
    """BOARD_STATUS.fault_bits, one bit each."""

    NONE = 0
    MOTOR_FL = 1
    MOTOR_FR = 2
    MOTOR_HL = 4
    MOTOR_HR = 8
    IMU = 16
    LOW_BATTERY = 32
    CAN_RX_OVERFLOW = 64
    EMERGENCY_STOP = 128


ENUM_SIGNALS: dict[str, type[enum.IntEnum] | type[enum.IntFlag]] = {
    "fitness_mode": FitnessMode,
    "status": TrialStatus,
    "state": BoardState,
    "fault_bits": Fault,
}


def value_table_mismatches(db: Database) -> list[str]:
    """Where the enums above differ from the DBC's value tables (empty when they agree)."""
    problems = []
    seen = set()
    for message in db.messages:
        for signal in message.signals:
            enum_type = ENUM_SIGNALS.get(signal.name)
            if not signal.choices and enum_type is None:
                continue
            seen.add(signal.name)
            if enum_type is None:
                problems.append(f"{message.name}.{signal.name} has a value table but no enum")
                continue
            dbc_table = {int(value): str(name) for value, name in (signal.choices or {}).items()}
            ours = {member.value: name for name, member in enum_type.__members__.items()}
            if dbc_table != ours:
                problems.append(f"{enum_type.__name__} {ours} differs from {message.name}.{signal.name} {dbc_table}")
    problems += [f"enum for signal {name!r}, which the DBC lacks" for name in sorted(set(ENUM_SIGNALS) - seen)]
    return problems


# -- records: one frozen dataclass per message, a field per DBC signal ----------------


@dataclass(frozen=True)
class _Record:
    MESSAGE: ClassVar[str]
    # field -> DBC signal, where the field's name adds the unit (distance -> distance_m)
    RENAMED: ClassVar[dict[str, str]] = {}

    @classmethod
    def signal_of(cls, field_name: str) -> str:
        return cls.RENAMED.get(field_name, field_name)

    def signal_values(self) -> dict[str, Any]:
        return {self.signal_of(field.name): getattr(self, field.name) for field in dataclasses.fields(self)}

    @classmethod
    def from_signal_values(cls, values: dict[str, Any]) -> Any:
        fields = {}
        for field in dataclasses.fields(cls):
            signal = cls.signal_of(field.name)
            fields[field.name] = ENUM_SIGNALS[signal](values[signal]) if signal in ENUM_SIGNALS else values[signal]
        return cls(**fields)


@dataclass(frozen=True)
class TrialStart(_Record):
    """EVOHIL -> ASGUARD: start a trial with the last GAIT_PARAMS."""

    MESSAGE: ClassVar[str] = "TRIAL_START"
    trial_id: int
    duration_ms: int
    fitness_mode: FitnessMode
    omega_max: float  # rad/s

    @property
    def duration_s(self) -> float:
        return self.duration_ms / 1000.0


@dataclass(frozen=True)
class GaitParams(_Record):
    """EVOHIL -> ASGUARD: the seven gait parameters of seed eq. 2.2, in GAIT_PARAMETERS order."""

    MESSAGE: ClassVar[str] = "GAIT_PARAMS"
    params: tuple[float, ...]

    def signal_values(self) -> dict[str, Any]:
        if len(self.params) != len(GAIT_PARAMETERS):
            raise ContractError(f"GAIT_PARAMS needs {len(GAIT_PARAMETERS)} values, got {len(self.params)}")
        return dict(zip(GAIT_PARAMETERS, self.params))

    @classmethod
    def from_signal_values(cls, values: dict[str, Any]) -> "GaitParams":
        return cls(tuple(float(values[name]) for name in GAIT_PARAMETERS))

    def gait(self, omega_max: float) -> Gait:
        """The gait a board runs with these parameters."""
        return Gait(self.params, omega_max)


@dataclass(frozen=True)
class TrialAbort(_Record):
    """EVOHIL -> ASGUARD: abort the running trial if its id matches."""

    MESSAGE: ClassVar[str] = "TRIAL_ABORT"
    trial_id: int


@dataclass(frozen=True)
class TrialResult(_Record):
    """ASGUARD -> EVOHIL: the outcome of one trial."""

    MESSAGE: ClassVar[str] = "TRIAL_RESULT"
    RENAMED: ClassVar[dict[str, str]] = {"distance_m": "distance", "vertical_deviation_mm": "vertical_deviation"}
    trial_id: int
    distance_m: float
    vertical_deviation_mm: float  # seed eq. 2.5 as robot_kinds.asguard_imu reports it
    status: TrialStatus


@dataclass(frozen=True)
class ImuTelemetry(_Record):
    """ASGUARD -> EVOHIL: one IMU sample while a trial runs."""

    MESSAGE: ClassVar[str] = "IMU_TELEMETRY"
    trial_id_low: int
    sample_index: int
    vertical_acceleration: float  # m/s^2, world frame, gravity removed
    roll_angle: float  # rad, the passive roll joint

    @property
    def time_s(self) -> float:
        return self.sample_index / TELEMETRY_RATE_HZ


@dataclass(frozen=True)
class BoardStatus(_Record):
    """ASGUARD -> EVOHIL: the heartbeat."""

    MESSAGE: ClassVar[str] = "BOARD_STATUS"
    RENAMED: ClassVar[dict[str, str]] = {"faults": "fault_bits", "battery_v": "battery"}
    state: BoardState
    faults: Fault
    battery_v: float
    trial_id_low: int
    elapsed_ms: int  # of the running trial, saturating at 65535

    @property
    def elapsed_s(self) -> float:
        return self.elapsed_ms / 1000.0


@dataclass(frozen=True)
class SimTruth(_Record):
    """ASGUARD -> EVOHIL, simulators only: the ground truth of a trial, just before its TRIAL_RESULT.

    A real board never sends it; an emulator does, so the IMU's estimate
    (TrialResult.vertical_deviation_mm) can be compared with the truth.
    """

    MESSAGE: ClassVar[str] = "SIM_TRUTH"
    RENAMED: ClassVar[dict[str, str]] = {"com_deviation_mm": "com_deviation", "imu_point_deviation_mm": "imu_point_deviation"}
    trial_id: int
    com_deviation_mm: float  # seed eq. 2.5 on the whole robot's centre of mass
    imu_point_deviation_mm: float  # the same at the IMU's mounting point: what the board's estimate estimates


Record = Union[TrialStart, GaitParams, TrialAbort, TrialResult, ImuTelemetry, BoardStatus, SimTruth]
RECORD_TYPES: dict[str, type[_Record]] = {
    cls.MESSAGE: cls for cls in (TrialStart, GaitParams, TrialAbort, TrialResult, ImuTelemetry, BoardStatus, SimTruth)
}


def record_mismatches(db: Database) -> list[str]:
    """Where the dataclasses' fields differ from the DBC's messages and signals (empty when they agree)."""
    problems = []
    if set(RECORD_TYPES) != {message.name for message in db.messages}:
        problems.append(f"records {sorted(RECORD_TYPES)} != DBC messages {sorted(m.name for m in db.messages)}")
    problems += [f"{m.name} has {m.length} bytes, not {FRAME_DLC}" for m in db.messages if m.length != FRAME_DLC]
    for message in db.messages:
        cls = RECORD_TYPES.get(message.name)
        if cls is None:
            continue
        fields = GAIT_PARAMETERS if cls is GaitParams else tuple(cls.signal_of(field.name) for field in dataclasses.fields(cls))
        signals = tuple(signal.name for signal in sorted(message.signals, key=lambda s: s.start))
        if fields != signals:
            problems.append(f"{cls.__name__} fields {fields} != {message.name} signals {signals}")
    return problems


_IMPORT_PROBLEMS = value_table_mismatches(database()) + record_mismatches(database())
if _IMPORT_PROBLEMS:  # a hand-written name or number that drifted from the DBC: fail loudly, not on the robot
    raise ContractError("the codec disagrees with asguard.dbc: " + "; ".join(_IMPORT_PROBLEMS))


# -- values -> raw, raw -> values -------------------------------------------------


def is_integer_signal(signal: Signal) -> bool:
    return signal.scale == 1 and signal.offset == 0 and not signal.is_float


def is_saturating(signal: Signal) -> bool:
    attribute = signal.dbc.attributes.get(SATURATING_ATTRIBUTE) if signal.dbc else None
    if attribute is None:
        return bool(database().dbc.attribute_definitions[SATURATING_ATTRIBUTE].default_value)
    return bool(attribute.value)


def raw_range(signal: Signal) -> tuple[int, int]:
    """The raw values a frame may carry: the DBC's [minimum, maximum] in steps."""
    return round((signal.minimum - signal.offset) / signal.scale), round((signal.maximum - signal.offset) / signal.scale)


def _range_text(signal: Signal) -> str:
    return f"[{signal.minimum}, {signal.maximum}]{' ' + signal.unit if signal.unit else ''}"


def _checked_value(message: DbcMessage, signal: Signal, value: Any) -> int | float:
    where = f"{message.name}.{signal.name}"
    if is_integer_signal(signal):
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise ContractError(f"{where} must be an integer, got {value!r}")
        number: int | float = int(value)
    else:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ContractError(f"{where} must be a number, got {value!r}")
        try:
            number = float(value)
        except OverflowError:
            raise ContractError(f"{where} = {value!r} is too large for a float") from None
        if not math.isfinite(number):
            raise ContractError(f"{where} must be finite, got {number!r}")
    if is_saturating(signal):
        return min(max(number, signal.minimum), signal.maximum)
    if not signal.minimum <= number <= signal.maximum:
        raise ContractError(f"{where} = {number!r} is outside {_range_text(signal)}")
    return number


def encode(record: Record) -> can.Message:
    """One record -> its CAN frame (standard id, DLC 8); ContractError for a value the contract refuses."""
    message = dbc_message(record.MESSAGE)
    given = record.signal_values()
    values = {signal.name: _checked_value(message, signal, given[signal.name]) for signal in message.signals}
    try:
        data = message.encode(values, strict=True)
    except (cantools.database.EncodeError, ValueError) as error:  # a second guard; the checks above should catch all
        raise ContractError(f"{message.name}: {error}") from error
    return can.Message(arbitration_id=message.frame_id, is_extended_id=False, dlc=len(data), data=data)


def decode(message: can.Message) -> Record:
    """A received frame -> its record; ContractError (naming the id) for anything the contract does not define."""
    frame_id = message.arbitration_id
    if message.is_error_frame or message.is_remote_frame or message.is_extended_id or message.is_fd:
        raise ContractError(f"frame 0x{frame_id:03x} is not a classic standard-id data frame")
    try:
        dbc = database().get_message_by_frame_id(frame_id)
    except KeyError:
        raise ContractError(f"unknown CAN id 0x{frame_id:03x}") from None
    if message.dlc != FRAME_DLC or len(message.data) != FRAME_DLC:
        raise ContractError(f"{dbc.name} (0x{frame_id:03x}) needs DLC {FRAME_DLC}, got {message.dlc} ({len(message.data)} bytes)")
    data = bytes(message.data)
    raw = dbc.decode(data, decode_choices=False, scaling=False)
    for signal in dbc.signals:
        low, high = raw_range(signal)
        if not low <= raw[signal.name] <= high:
            raise ContractError(f"{dbc.name} (0x{frame_id:03x}): raw {signal.name} {raw[signal.name]} is outside {_range_text(signal)} (a corrupted frame)")
    values = dbc.decode(data, decode_choices=False, scaling=True)
    return RECORD_TYPES[dbc.name].from_signal_values(values)


# -- typed helpers --------------------------------------------------------------


def _as_enum(enum_type: type[enum.IntEnum], value: Any, what: str) -> Any:
    try:
        return enum_type(value)
    except ValueError:
        raise ContractError(f"{what} must be one of {[m.name for m in enum_type]}, got {value!r}") from None


def _milliseconds(seconds: Any) -> int:
    if isinstance(seconds, bool) or not isinstance(seconds, numbers.Real) or not math.isfinite(seconds):
        raise ContractError(f"TRIAL_START duration must be a finite number of seconds, got {seconds!r}")
    return round(seconds * 1000)


def is_at_limit(result: TrialResult, field: str) -> bool:
    """A TRIAL_RESULT measurement at its signal's range limit: the board may have clipped it (saturating signals).

    A limit of 0 does not count: a deviation of 0 is carried exactly.
    """
    signal = dbc_message("TRIAL_RESULT").get_signal_by_name(TrialResult.signal_of(field))
    value, half_step = getattr(result, field), 0.5 * signal.scale
    return value >= signal.maximum - half_step or (signal.minimum != 0 and value <= signal.minimum + half_step)


def trial_id_low(trial_id: int) -> int:
    """The low bits of a trial id that IMU_TELEMETRY and BOARD_STATUS carry."""
    if isinstance(trial_id, bool) or not isinstance(trial_id, numbers.Integral) or not 0 <= trial_id <= 0xFFFFFFFF:
        raise ContractError(f"trial_id must be an integer in [0, 2**32), got {trial_id!r}")
    return int(trial_id) & ((1 << dbc_message("IMU_TELEMETRY").get_signal_by_name("trial_id_low").length) - 1)


def encode_trial_start(trial_id: int, duration_s: float, fitness_mode: FitnessMode | int, omega_max: float) -> can.Message:
    """TRIAL_START; duration in seconds (sent in whole ms, 1..65535), omega_max in rad/s."""
    mode = _as_enum(FitnessMode, fitness_mode, "fitness_mode")
    return encode(TrialStart(trial_id, _milliseconds(duration_s), mode, omega_max))


def encode_gait(params: Sequence[float]) -> can.Message:
    """GAIT_PARAMS: seven numbers in [0, 1] in GAIT_PARAMETERS order, each sent as round(511 x)."""
    try:
        values = validate_gait_params(params)
    except GenomeError as error:
        raise ContractError(f"GAIT_PARAMS: {error}") from error
    return encode(GaitParams(values))


def encode_abort(trial_id: int) -> can.Message:
    return encode(TrialAbort(trial_id))


def encode_result(trial_id: int, distance_m: float, vertical_deviation_mm: float, status: TrialStatus | int) -> can.Message:
    """TRIAL_RESULT (board side); distance and deviation are clipped to their ranges."""
    return encode(TrialResult(trial_id, distance_m, vertical_deviation_mm, _as_enum(TrialStatus, status, "status")))


def encode_telemetry(trial_id: int, sample_index: int, vertical_acceleration: float, roll_angle: float) -> can.Message:
    """IMU_TELEMETRY (board side); m/s^2 (gravity removed) and rad, both clipped to their ranges."""
    return encode(ImuTelemetry(trial_id_low(trial_id), sample_index, vertical_acceleration, roll_angle))


def encode_status(state: BoardState | int, faults: Fault | int, battery_v: float, trial_id: int, elapsed_ms: int) -> can.Message:
    """BOARD_STATUS (board side); battery_v and elapsed_ms are clipped to their ranges."""
    if isinstance(faults, bool) or not isinstance(faults, numbers.Integral) or not 0 <= faults <= 0xFF:
        raise ContractError(f"faults must be an 8-bit set of Fault flags, got {faults!r}")
    return encode(BoardStatus(_as_enum(BoardState, state, "state"), Fault(faults), battery_v, trial_id_low(trial_id), elapsed_ms))


def mark_emulator(status: can.Message) -> can.Message:
    """A BOARD_STATUS frame with the emulator's mark set (protocols/emulators.py): what only ``evohil sim asguard`` sends."""
    if status.arbitration_id != dbc_message("BOARD_STATUS").frame_id:
        raise ContractError(f"only BOARD_STATUS carries the emulator's mark, not 0x{status.arbitration_id:03x}")
    data = bytearray(status.data)
    data[0] |= 1 << ASGUARD_EMULATOR_STATUS_BIT
    return can.Message(arbitration_id=status.arbitration_id, is_extended_id=False, dlc=len(data), data=bytes(data))


def is_from_emulator(message: can.Message) -> bool:
    """A heartbeat (BOARD_STATUS) that carries the emulator's mark; a real board never sets the bit."""
    return (message.arbitration_id == dbc_message("BOARD_STATUS").frame_id and len(message.data) > 0
            and bool(message.data[0] & (1 << ASGUARD_EMULATOR_STATUS_BIT)))


def encode_sim_truth(trial_id: int, com_deviation_mm: float, imu_point_deviation_mm: float) -> can.Message:
    """SIM_TRUTH (emulated boards only); both deviations in mm, clipped to their ranges."""
    return encode(SimTruth(trial_id, com_deviation_mm, imu_point_deviation_mm))


# -- link overhead --------------------------------------------------------------


def frame_bits(dlc: int) -> int:
    """Worst-case bits on the wire of one classic CAN data frame with an 11-bit id and ``dlc`` data bytes.

    Davis, Burns, Bril & Lukkien, "Controller Area Network (CAN)
    schedulability analysis: refuted, revisited and revised", Real-Time
    Systems 35 (2007), section 3, with g = 34 for an 11-bit id:

        bits = 8 dlc + 47 + floor((34 + 8 dlc - 1) / 4)

    The 34 + 8 dlc bits from start-of-frame to the end of the CRC are
    subject to bit stuffing, worst case one stuff bit after every four bits
    but the first; 13 bits are never stuffed: CRC delimiter, ACK slot and
    delimiter, 7 end-of-frame, 3 intermission.  DLC 8: 135 bits; DLC 0: 55.
    """
    if isinstance(dlc, bool) or not isinstance(dlc, numbers.Integral) or not 0 <= dlc <= 8:
        raise ContractError(f"a classic CAN frame has 0..8 data bytes, got {dlc!r}")
    stuffed = 34 + 8 * dlc
    return stuffed + 13 + (stuffed - 1) // 4


def bus_load(frames_per_second: float, dlc: int = FRAME_DLC, bitrate: int = BITRATE) -> float:
    """Worst-case fraction of the bus that a periodic frame takes (250 Hz telemetry: 6.75 %)."""
    return frames_per_second * frame_bits(dlc) / bitrate


__all__ = [
    "BITRATE",
    "BoardState",
    "BoardStatus",
    "ContractError",
    "Fault",
    "FitnessMode",
    "GaitParams",
    "ImuTelemetry",
    "Record",
    "SimTruth",
    "TrialAbort",
    "TrialResult",
    "TrialStart",
    "TrialStatus",
    "bus_load",
    "decode",
    "encode",
    "encode_abort",
    "encode_gait",
    "encode_result",
    "encode_sim_truth",
    "encode_status",
    "encode_telemetry",
    "encode_trial_start",
    "frame_bits",
    "is_from_emulator",
    "mark_emulator",
    "trial_id_low",
]
