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

from dataclasses import dataclass, field

from . import brick as bk
from . import protocol as p

ROM_VERSION = (0x0003, 0x0001)
FIRMWARE_VERSION = (0x0003, 0x0009)  # RCX 1.0 firmware 3.09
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
        b = self.brick
        if cmd == p.ALIVE:
            return b""
        if cmd == p.GET_VALUE:
            return self._get_value(d[0], d[1])
        if cmd == p.SET_VARIABLE:
            var, src, arg = d[0], d[1], d[2] | d[3] << 8
            if var >= bk.N_VARIABLES:
                return None
            try:
                b.variables[var] = bk.wrap16(b.value(src, bk.wrap16(arg) if src == bk.SRC_CONSTANT else arg))
            except bk.BrickFault:
                return None
            return b""
        if cmd == p.GET_VERSIONS:
            return bytes(x for v in (*ROM_VERSION, *FIRMWARE_VERSION) for x in (v >> 8, v & 0xFF))
        if cmd == p.BATTERY:
            return bytes((b.battery_mv & 0xFF, b.battery_mv >> 8 & 0xFF))
        if cmd in (p.BEGIN_TASK, p.BEGIN_SUB):
            return bytes((self._begin_download("task" if cmd == p.BEGIN_TASK else "sub", d),))
        if cmd == p.TRANSFER:
            return bytes((self._transfer(d),))
        if cmd == p.DELETE_TASKS:
            b.stop_all()
            b.program.tasks.clear()
            return b""
        if cmd == p.DELETE_SUBS:
            b.program.subs.clear()
            return b""
        if cmd == p.STOP_ALL:
            b.stop_all()
            return b""
        if cmd == p.START_TASK:
            b.start_task(d[0])
            return b""
        if cmd == p.STOP_TASK:
            b.stop_task(d[0])
            return b""
        if cmd == p.SELECT_PROGRAM:
            if d[0] < bk.N_PROGRAMS:
                b.stop_all()
                b.current_program = d[0]
            return b""
        if cmd == p.PLAY_SOUND:
            b.play("sound", d[0])
            return b""
        if cmd == p.PLAY_TONE:
            b.play("tone", d[0] | d[1] << 8, d[2])
            return b""
        if cmd == p.MOTOR_ON_OFF:
            b.set_outputs(d[0])
            return b""
        if cmd == p.MOTOR_DIRECTION:
            b.set_directions(d[0])
            return b""
        if cmd == p.MOTOR_POWER:
            try:
                b.set_power(d[0], b.value(d[1], d[2]))
            except bk.BrickFault:
                return None
            return b""
        if cmd == p.SENSOR_TYPE:
            b.set_sensor_type(d[0], d[1])
            return b""
        if cmd == p.SENSOR_MODE:
            b.set_sensor_mode(d[0], d[1])
            return b""
        if cmd == p.SENSOR_CLEAR:
            b.clear_sensor(d[0])
            return b""
        if cmd == p.CLEAR_TIMER:
            b.clear_timer(d[0])
            return b""
        if cmd == p.CLEAR_MESSAGE:
            b.message = 0
            return b""
        if cmd == p.SET_DATALOG:
            return bytes((b.create_datalog(d[0] | d[1] << 8),))
        if cmd == p.UPLOAD_DATALOG:
            return self._upload_datalog(d[0] | d[1] << 8, d[2] | d[3] << 8)
        if cmd == p.SET_WATCH:
            b.watch_minutes = d[0] * 60 + d[1] - b.tick // 6000
            return b""
        if cmd in (p.SELECT_DISPLAY, p.SET_TX_RANGE, p.AUTO_OFF):
            return b""
        if cmd == p.POWER_OFF:
            b.stop_all()
            return b""
        return None

    def _get_value(self, source: int, arg: int) -> bytes | None:
        if source in (bk.SRC_CONSTANT, bk.SRC_RANDOM):
            return None  # GetValue refuses these
        try:
            v = self.brick.value(source, arg) & 0xFFFF
        except bk.BrickFault:
            return None
        return bytes((v & 0xFF, v >> 8))

    def _begin_download(self, kind: str, d: bytes) -> int:
        index, length = d[1], d[3] | d[4] << 8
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

    def _transfer(self, d: bytes) -> int:
        seq, length = d[0] | d[1] << 8, d[2] | d[3] << 8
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

    def _upload_datalog(self, first: int, count: int) -> bytes:
        """Entry 0 is the header (type 0xFF, number of entries including it);
        entries 1.. are (source, value) in the order logged."""
        b = self.brick
        entries = [(DATALOG_HEADER_TYPE, len(b.datalog) + 1)] + b.datalog
        out = bytearray()
        for kind, value in entries[first : first + count]:
            v = value & 0xFFFF
            out += bytes((kind, v & 0xFF, v >> 8))
        return bytes(out)
