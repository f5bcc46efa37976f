"""Typed RCX direct commands on top of the IR link.

Each method is one request/reply exchange (opcodes from Proudfoot's "RCX
Internals" tables, checked against nqc's bytes); the link does the framing,
toggling and retries.  Callers above this module deal in variables, values and tasks,
never in bytes.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Callable

from robot_clients.rcx.link import Nak, RcxLink
from protocols.rcx.rcxfile import Fragment, FragmentKind, RcxImage

CHUNK_SIZE = 20  # data bytes per transfer packet, as nqc -d
DOWNLOAD_REPLY_TIMEOUT = 0.3  # nqc waits 300 ms for each chunk's reply
RCX1_VARIABLES = 32
PROGRAM_SLOTS = 5


class Source(enum.IntEnum):
    """Value sources of GetValue / SetVariable."""

    VARIABLE = 0
    TIMER = 1
    CONSTANT = 2
    MOTOR_STATUS = 3
    RANDOM = 4
    PROGRAM = 8
    SENSOR_VALUE = 9
    SENSOR_TYPE = 10
    SENSOR_MODE = 11
    SENSOR_RAW = 12
    SENSOR_BOOLEAN = 13
    WATCH = 14
    MESSAGE = 15


class OutputMode(enum.IntEnum):
    FLOAT = 0x00
    OFF = 0x40
    ON = 0x80


class Sound(enum.IntEnum):
    CLICK = 0
    BEEP = 1
    SWEEP_DOWN = 2
    SWEEP_UP = 3
    ERROR = 4
    FAST_SWEEP_UP = 5


_DOWNLOAD_ERRORS = {1: "not enough memory", 2: "bad task or sub index", 3: "block checksum", 6: "no download begun"}

# opcode, reply data length
_ALIVE = (0x10, 0)
_GET_VALUE = (0x12, 2)
_SET_VARIABLE = (0x14, 0)
_GET_VERSIONS = (0x15, 8)
_MOTOR_ON_OFF = (0x21, 0)
_BEGIN_TASK = (0x25, 1)
_BATTERY = (0x30, 2)
_BEGIN_SUB = (0x35, 1)
_DELETE_TASKS = (0x40, 0)
_TRANSFER = (0x45, 1)
_STOP_ALL_TASKS = (0x50, 0)
_PLAY_SOUND = (0x51, 0)
_DELETE_SUBS = (0x70, 0)
_START_TASK = (0x71, 0)
_STOP_TASK = (0x81, 0)
_SELECT_PROGRAM = (0x91, 0)
_SET_MESSAGE = 0xF7


@dataclass(frozen=True)
class Versions:
    rom: tuple[int, int]
    firmware: tuple[int, int]


def _u8(name: str, value: int, top: int = 255) -> int:
    if not 0 <= value <= top:
        raise ValueError(f"{name} {value} is outside 0-{top}")
    return value


def _le16(value: int) -> bytes:
    return (value & 0xFFFF).to_bytes(2, "little")


class Rcx:
    """A brick reached through an :class:`RcxLink`."""

    def __init__(self, link: RcxLink) -> None:
        self.link = link

    def _call(self, command: tuple[int, int], *args: int, timeout: float | None = None) -> bytes:
        opcode, reply_len = command
        return self.link.request(bytes((opcode, *args)), reply_len, timeout=timeout)

    def _call_checked(self, command: tuple[int, int], *args: int, timeout: float | None = None) -> None:
        (code,) = self._call(command, *args, timeout=timeout)
        if code:
            raise Nak(command[0], code, _DOWNLOAD_ERRORS.get(code, ""))

    # -- status -------------------------------------------------------------
    def alive(self) -> None:
        self._call(_ALIVE)

    def battery_mv(self) -> int:
        return int.from_bytes(self._call(_BATTERY), "little")

    def versions(self) -> Versions:
        data = self._call(_GET_VERSIONS, 1, 3, 5, 7, 11)
        words = [int.from_bytes(data[i : i + 2], "big") for i in range(0, 8, 2)]
        return Versions(rom=(words[0], words[1]), firmware=(words[2], words[3]))

    # -- values -------------------------------------------------------------
    def get_value(self, source: Source | int, argument: int) -> int:
        """A signed 16-bit value (variable, timer, sensor, ...)."""
        return int.from_bytes(self._call(_GET_VALUE, _u8("source", source), _u8("argument", argument)), "little", signed=True)

    def get_variable(self, variable: int) -> int:
        return self.get_value(Source.VARIABLE, _u8("variable", variable, RCX1_VARIABLES - 1))

    def set_variable(self, variable: int, value: int) -> None:
        if not -32768 <= value <= 32767:
            raise ValueError(f"value {value} does not fit a signed 16-bit variable")
        self._call(_SET_VARIABLE, _u8("variable", variable, RCX1_VARIABLES - 1), Source.CONSTANT, *_le16(value))

    # -- tasks and programs -------------------------------------------------
    def start_task(self, task: int) -> None:
        self._call(_START_TASK, _u8("task", task, 9))

    def stop_task(self, task: int) -> None:
        self._call(_STOP_TASK, _u8("task", task, 9))

    def stop_all_tasks(self) -> None:
        self._call(_STOP_ALL_TASKS)

    def select_program(self, program: int) -> None:
        """Program slot, 0-based (the brick's display shows 1-5)."""
        self._call(_SELECT_PROGRAM, _u8("program", program, PROGRAM_SLOTS - 1))

    def delete_tasks(self) -> None:
        self._call(_DELETE_TASKS)

    def delete_subs(self) -> None:
        self._call(_DELETE_SUBS)

    # -- outputs and sound --------------------------------------------------
    def set_outputs(self, mask: int, mode: OutputMode) -> None:
        """Motors on/off/float; mask A=1, B=2, C=4."""
        self._call(_MOTOR_ON_OFF, int(mode) | _u8("output mask", mask, 7))

    def play_sound(self, sound: Sound | int) -> None:
        self._call(_PLAY_SOUND, _u8("sound", sound, 5))

    def set_message(self, value: int) -> None:
        """The IR message byte; the brick does not acknowledge it."""
        self.link.send(bytes((_SET_MESSAGE, _u8("message", value))))

    # -- program download ---------------------------------------------------
    def begin_download(self, fragment: Fragment) -> None:
        command = _BEGIN_TASK if fragment.kind is FragmentKind.TASK else _BEGIN_SUB
        self._call_checked(command, 0, fragment.index, 0, *_le16(len(fragment.code)))

    def transfer(self, sequence: int, data: bytes) -> None:
        """One download block; ``sequence`` 1, 2, ... and 0 for the last block."""
        block_checksum = sum(data) & 0xFF
        self._call_checked(
            _TRANSFER, *_le16(sequence), *_le16(len(data)), *data, block_checksum, timeout=DOWNLOAD_REPLY_TIMEOUT
        )

    def download_fragment(self, fragment: Fragment, chunk_size: int = CHUNK_SIZE) -> None:
        self.begin_download(fragment)
        chunks = [fragment.code[i : i + chunk_size] for i in range(0, len(fragment.code), chunk_size)] or [b""]
        for number, chunk in enumerate(chunks, start=1):
            self.transfer(0 if number == len(chunks) else number, chunk)

    def download_program(
        self,
        image: RcxImage,
        program: int | None = None,
        chunk_size: int = CHUNK_SIZE,
        progress: Callable[[int, int], None] | None = None,
    ) -> None:
        """Replace the selected program with ``image``, the way ``nqc -d`` does.

        ``progress(bytes_done, bytes_total)`` is called after each fragment.
        """
        self.alive()
        if program is not None:
            self.select_program(program)
        self.stop_all_tasks()
        self.delete_tasks()
        self.delete_subs()
        done, total = 0, image.code_size
        for fragment in image.fragments:
            self.download_fragment(fragment, chunk_size)
            done += len(fragment.code)
            if progress is not None:
                progress(done, total)
        self.play_sound(Sound.FAST_SWEEP_UP)
