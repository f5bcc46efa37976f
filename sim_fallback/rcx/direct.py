"""Direct commands: what the brick does with each request the PC sends and
what it answers (rcx-protocol.md, "Direct commands").

``DirectCommands.handle`` takes a parsed request and returns the reply
packet's data (the reply opcode is the complement of the request's), or None
for no reply (SetMessage, refused GetValue sources, malformed arguments).

Toggle bit: a request whose opcode byte equals the previous request's is a
retry of a command whose reply got lost, so it is re-acknowledged with the
previous reply and not executed again (SetMessage is exempt: it has no reply
and no toggle).  A reset forgets the previous opcode.

Downloads: begin task/sub download (``25``/``35``) opens a download of a given
length into the current program slot; transfer data (``45``) blocks carry
sequence numbers 1, 2, ... and the last one 0, each with the sum of its data
bytes.  Replies: 0 ok, 1 not enough memory, 2 bad task/sub index, 3 block
checksum wrong, 4 sequence number out of order (our choice of code), 5 the
last block leaves the length different from the announced one (ours too),
6 no download begun.  The code is installed when the last block arrives;
the task being replaced is stopped.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from protocols.emulators import RCX_EMULATOR_FIRMWARE

from . import brick as bk
from . import protocol as p

ROM_VERSION = (0x0003, 0x0001)
# It behaves as RCX 1.0 firmware 3.09 and says it is the emulator: a firmware number no LEGO brick answers (issue 28).
FIRMWARE_VERSION = RCX_EMULATOR_FIRMWARE
DATALOG_HEADER_TYPE = 0xFF


@dataclass
class _Download:
    kind: str  # "task" or "sub"
    index: int
    length: int
    next_seq: int = 1
    code: bytearray = field(default_factory=bytearray)


class DirectCommands:
    def __init__(self, brick: bk.Brick) -> None:
        self.brick = brick
        self._previous_opcode: int | None = None
        self._previous_reply: bytes | None = None
        self._download: _Download | None = None
        self.executed: list[int] = []  # plain commands executed, for tests and logs
        self._handlers = self._command_table()

    def forget(self) -> None:
        """After a reset: no remembered opcode, no open download."""
        self._previous_opcode = None
        self._previous_reply = None
        self._download = None

    def handle(self, request: p.Request) -> bytes | None:
        if request.command == p.SET_MESSAGE:
            self.brick.message = request.data[0]
            self.executed.append(request.command)
            return None
        if request.opcode == self._previous_opcode:
            return self._previous_reply
        reply = self._execute(request.command, request.data)
        self.executed.append(request.command)
        self._previous_opcode, self._previous_reply = request.opcode, reply
        return reply

    # -- the commands --------------------------------------------------------
    def _execute(self, cmd: int, d: bytes) -> bytes | None:
        handler = self._handlers.get(cmd)
        return None if handler is None else handler(d)

    def _command_table(self) -> dict[int, Callable[[bytes], bytes | None]]:
        """Plain opcode -> the method that executes it and returns the reply data.

        Every command of ``protocol.DATA_LENGTH`` has one; SetMessage is handled
        by ``handle`` itself (no reply, no toggle)."""
        return {
            p.ALIVE: self._acknowledge,
            p.GET_VALUE: self._get_value,
            p.SET_VARIABLE: self._set_variable,
            p.GET_VERSIONS: self._get_versions,
            p.BATTERY: self._battery,
            p.BEGIN_TASK: self._begin_task,
            p.BEGIN_SUB: self._begin_sub,
            p.TRANSFER: self._transfer,
            p.DELETE_TASKS: self._delete_tasks,
            p.DELETE_SUBS: self._delete_subs,
            p.STOP_ALL: self._stop_all,
            p.START_TASK: self._start_task,
            p.STOP_TASK: self._stop_task,
            p.SELECT_PROGRAM: self._select_program,
            p.PLAY_SOUND: self._play_sound,
            p.PLAY_TONE: self._play_tone,
            p.MOTOR_ON_OFF: self._motor_on_off,
            p.MOTOR_DIRECTION: self._motor_direction,
            p.MOTOR_POWER: self._motor_power,
            p.SENSOR_TYPE: self._sensor_type,
            p.SENSOR_MODE: self._sensor_mode,
            p.SENSOR_CLEAR: self._sensor_clear,
            p.CLEAR_TIMER: self._clear_timer,
            p.CLEAR_MESSAGE: self._clear_message,
            p.SET_DATALOG: self._set_datalog,
            p.UPLOAD_DATALOG: self._upload_datalog,
            p.SET_WATCH: self._set_watch,
            # The emulator has no display, IR range or sleep timer: acknowledged only.
            p.SELECT_DISPLAY: self._acknowledge,
            p.SET_TX_RANGE: self._acknowledge,
            p.AUTO_OFF: self._acknowledge,
            # Nothing to switch off but the outputs and tasks.
            p.POWER_OFF: self._stop_all,
        }

    def _acknowledge(self, d: bytes) -> bytes:
        return b""

    # -- values --
    def _get_value(self, d: bytes) -> bytes | None:
        source, arg = d[0], d[1]
        if source in (bk.SRC_CONSTANT, bk.SRC_RANDOM):
            return None  # GetValue refuses these
        try:
            v = self.brick.value(source, arg) & 0xFFFF
        except bk.BrickFault:
            return None
        return bytes((v & 0xFF, v >> 8))

    def _set_variable(self, d: bytes) -> bytes | None:
        b = self.brick
        var, src, arg = d[0], d[1], _word(d, 2)
        if var >= bk.N_VARIABLES:
            return None
        try:
            b.variables[var] = bk.wrap16(b.value(src, bk.wrap16(arg) if src == bk.SRC_CONSTANT else arg))
        except bk.BrickFault:
            return None
        return b""

    def _get_versions(self, d: bytes) -> bytes:
        return bytes(x for v in (*ROM_VERSION, *FIRMWARE_VERSION) for x in (v >> 8, v & 0xFF))

    def _battery(self, d: bytes) -> bytes:
        mv = self.brick.battery_mv
        return bytes((mv & 0xFF, mv >> 8 & 0xFF))

    # -- programs and tasks --
    def _begin_task(self, d: bytes) -> bytes:
        return bytes((self._begin_download("task", d),))

    def _begin_sub(self, d: bytes) -> bytes:
        return bytes((self._begin_download("sub", d),))

    def _begin_download(self, kind: str, d: bytes) -> int:
        index, length = d[1], _word(d, 3)
        limit = bk.N_TASKS if kind == "task" else bk.N_SUBS
        if index >= limit:
            return 2
        program = self.brick.program
        slots = program.tasks if kind == "task" else program.subs
        used = sum(p.size() for p in self.brick.programs) - len(slots.get(index, b""))
        if used + length > bk.PROGRAM_MEMORY_BYTES:
            return 1
        self._download = _Download(kind, index, length)
        return 0

    def _transfer(self, d: bytes) -> bytes:
        return bytes((self._transfer_block(d),))

    def _transfer_block(self, d: bytes) -> int:
        seq, length = _word(d, 0), _word(d, 2)
        block, block_sum = d[4 : 4 + length], d[4 + length]
        dl = self._download
        if dl is None:
            return 6
        if sum(block) & 0xFF != block_sum:
            return 3
        if seq not in (dl.next_seq, 0):
            return 4
        dl.code += block
        dl.next_seq += 1
        if seq != 0:
            return 0
        self._download = None
        if len(dl.code) != dl.length:
            return 5
        b = self.brick
        if dl.kind == "task":
            b.stop_task(dl.index)
            b.program.tasks[dl.index] = bytes(dl.code)
        else:
            b.program.subs[dl.index] = bytes(dl.code)
        return 0

    def _delete_tasks(self, d: bytes) -> bytes:
        self.brick.stop_all()
        self.brick.program.tasks.clear()
        return b""

    def _delete_subs(self, d: bytes) -> bytes:
        self.brick.program.subs.clear()
        return b""

    def _stop_all(self, d: bytes) -> bytes:
        self.brick.stop_all()
        return b""

    def _start_task(self, d: bytes) -> bytes:
        self.brick.start_task(d[0])
        return b""

    def _stop_task(self, d: bytes) -> bytes:
        self.brick.stop_task(d[0])
        return b""

    def _select_program(self, d: bytes) -> bytes:
        if d[0] < bk.N_PROGRAMS:
            self.brick.stop_all()
            self.brick.current_program = d[0]
        return b""

    # -- sound --
    def _play_sound(self, d: bytes) -> bytes:
        self.brick.play("sound", d[0])
        return b""

    def _play_tone(self, d: bytes) -> bytes:
        self.brick.play("tone", _word(d, 0), d[2])
        return b""

    # -- outputs --
    def _motor_on_off(self, d: bytes) -> bytes:
        self.brick.set_outputs(d[0])
        return b""

    def _motor_direction(self, d: bytes) -> bytes:
        self.brick.set_directions(d[0])
        return b""

    def _motor_power(self, d: bytes) -> bytes | None:
        b = self.brick
        try:
            b.set_power(d[0], b.value(d[1], d[2]))
        except bk.BrickFault:
            return None
        return b""

    # -- sensors, timers, message --
    def _sensor_type(self, d: bytes) -> bytes:
        self.brick.set_sensor_type(d[0], d[1])
        return b""

    def _sensor_mode(self, d: bytes) -> bytes:
        self.brick.set_sensor_mode(d[0], d[1])
        return b""

    def _sensor_clear(self, d: bytes) -> bytes:
        self.brick.clear_sensor(d[0])
        return b""

    def _clear_timer(self, d: bytes) -> bytes:
        self.brick.clear_timer(d[0])
        return b""

    def _clear_message(self, d: bytes) -> bytes:
        self.brick.message = 0
        return b""

    def _set_watch(self, d: bytes) -> bytes:
        b = self.brick
        b.watch_minutes = d[0] * 60 + d[1] - b.tick // 6000
        return b""

    # -- datalog --
    def _set_datalog(self, d: bytes) -> bytes:
        return bytes((self.brick.create_datalog(_word(d, 0)),))

    def _upload_datalog(self, d: bytes) -> bytes:
        """Entry 0 is the header (type 0xFF, number of entries including it);
        entries 1.. are (source, value) in the order logged."""
        first, count = _word(d, 0), _word(d, 2)
        b = self.brick
        entries = [(DATALOG_HEADER_TYPE, len(b.datalog) + 1)] + b.datalog
        out = bytearray()
        for kind, value in entries[first : first + count]:
            v = value & 0xFFFF
            out += bytes((kind, v & 0xFF, v >> 8))
        return bytes(out)


def _word(d: bytes, at: int) -> int:
    """The little-endian 16-bit argument at ``d[at]``, ``d[at + 1]``."""
    return d[at] | d[at + 1] << 8
