"""The RCX's side of the IR packet format (rcx-protocol.md, "Serial line and
framing"): ``55 FF 00 | op ~op | d ~d ... | S ~S``, S = (op + sum d) & 0xFF.

``PacketReader`` is fed the bytes the brick hears one at a time and yields
each complete, well-formed request.  Like the brick it does not insist on the
55 FF 00 header: it synchronises on an opcode byte followed by its complement,
so a packet whose header was lost still gets through and a byte that breaks a
complement pair or the checksum makes the whole packet vanish (no reply; the
PC retries).  A 0x08-toggled opcode is the same command as the plain one.

The parity bit does not exist here: a pseudo-terminal carries 8-bit bytes and
ignores the PARENB/PARODD settings nqc makes (odd parity, 2400 baud), so the
emulator neither checks nor produces it, and runs at pty speed, not 2400 baud.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

HEADER = b"\x55\xff\x00"
TOGGLE_BIT = 0x08

# Direct commands: plain opcode -> number of data bytes (TRANSFER is variable).
ALIVE = 0x10
GET_VALUE = 0x12
SET_VARIABLE = 0x14
GET_VERSIONS = 0x15
SET_WATCH = 0x22
PLAY_TONE = 0x23
BEGIN_TASK = 0x25
BATTERY = 0x30
SET_TX_RANGE = 0x31
SENSOR_TYPE = 0x32
SELECT_DISPLAY = 0x33
BEGIN_SUB = 0x35
DELETE_TASKS = 0x40
SENSOR_MODE = 0x42
TRANSFER = 0x45
STOP_ALL = 0x50
PLAY_SOUND = 0x51
SET_DATALOG = 0x52
POWER_OFF = 0x60
DELETE_SUBS = 0x70
START_TASK = 0x71
STOP_TASK = 0x81
CLEAR_MESSAGE = 0x90
SELECT_PROGRAM = 0x91
UPLOAD_DATALOG = 0xA4
CLEAR_TIMER = 0xA1
MOTOR_ON_OFF = 0x21
AUTO_OFF = 0xB1
SENSOR_CLEAR = 0xD1
MOTOR_DIRECTION = 0xE1
MOTOR_POWER = 0x13
SET_MESSAGE = 0xF7  # no reply, no toggle bit

DATA_LENGTH: dict[int, int] = {
    ALIVE: 0,
    GET_VALUE: 2,
    SET_VARIABLE: 4,
    GET_VERSIONS: 5,
    SET_WATCH: 2,
    PLAY_TONE: 3,
    BEGIN_TASK: 5,
    BATTERY: 0,
    SET_TX_RANGE: 1,
    SENSOR_TYPE: 2,
    SELECT_DISPLAY: 3,
    BEGIN_SUB: 5,
    DELETE_TASKS: 0,
    SENSOR_MODE: 2,
    TRANSFER: 4,  # + block length + block checksum, read from the first four
    STOP_ALL: 0,
    PLAY_SOUND: 1,
    SET_DATALOG: 2,
    POWER_OFF: 0,
    DELETE_SUBS: 0,
    START_TASK: 1,
    STOP_TASK: 1,
    CLEAR_MESSAGE: 0,
    SELECT_PROGRAM: 1,
    UPLOAD_DATALOG: 4,
    CLEAR_TIMER: 1,
    MOTOR_ON_OFF: 1,
    AUTO_OFF: 1,
    SENSOR_CLEAR: 1,
    MOTOR_DIRECTION: 1,
    MOTOR_POWER: 3,
}


def command_of(opcode: int) -> int | None:
    """The plain command an opcode byte stands for, or None if it is none."""
    if opcode == SET_MESSAGE:
        return SET_MESSAGE
    plain = opcode & ~TOGGLE_BIT & 0xFF
    return plain if plain in DATA_LENGTH else None


def checksum(opcode: int, data: bytes) -> int:
    return (opcode + sum(data)) & 0xFF


def frame(opcode: int, data: bytes = b"") -> bytes:
    """A packet with header, complements and checksum."""
    out = bytearray(HEADER)
    for b in (opcode, *data, checksum(opcode, data)):
        out += bytes((b, b ^ 0xFF))
    return bytes(out)


def reply_opcode(request_opcode: int) -> int:
    return request_opcode ^ 0xFF


@dataclass(frozen=True)
class Request:
    opcode: int  # as received, toggle bit included
    command: int  # plain command
    data: bytes


class PacketReader:
    """Incremental parser of the request stream (see the module docstring)."""

    def __init__(self) -> None:
        self._reset()
        self._prev: int | None = None

    def _reset(self) -> None:
        self._opcode: int | None = None
        self._command = 0
        self._data = bytearray()
        self._need = 0
        self._value: int | None = None  # a byte waiting for its complement

    def feed(self, chunk: bytes) -> Iterator[Request]:
        for b in chunk:
            request = self._feed_byte(b)
            if request is not None:
                yield request

    def _feed_byte(self, b: int) -> Request | None:
        if self._opcode is None:
            prev, self._prev = self._prev, b
            if prev is not None and b == prev ^ 0xFF and command_of(prev) is not None:
                self._opcode, self._command = prev, command_of(prev)
                self._need = DATA_LENGTH.get(self._command, 1)
                self._prev = None
            return None
        if self._value is None:
            self._value = b
            return None
        value, self._value = self._value, None
        if b != value ^ 0xFF:  # broken pair: drop the packet, resynchronise here
            self._reset()
            self._prev = b
            return None
        if self._need > 0:
            self._data.append(value)
            self._need -= 1
            if self._command == TRANSFER and len(self._data) == 4:
                self._need = (self._data[2] | self._data[3] << 8) + 1
            return None
        opcode, command, data = self._opcode, self._command, bytes(self._data)
        self._reset()
        if value != checksum(opcode, data):
            return None
        return Request(opcode, command, data)
