"""The emulated RCX 1.0 brick: memory, variables, timers, tasks, and the
interpreter of the bytecode ``nqc -TRCX`` emits.

Memory.  Five program slots, each with up to 10 tasks and 8 subroutines, about
6 kB of bytecode in all (``PROGRAM_MEMORY_BYTES``, the RCX 1.0 firmware's
figure rounded).  32 global variables shared by all programs, 4 timers.

Time.  The brick lives on a virtual clock of 10 ms ticks (``tick``).  One
call of ``run_tick`` is one tick: tasks whose wait has run out execute, round
robin one instruction each, until all are waiting or the tick's instruction
budget is used up; then the body (the maze robot) moves one tick with the
outputs as they are now.  So every sensor read during tick k sees the robot at
the start of tick k, and every motor command given during tick k drives it
from k to k+1 -- exactly the order of the maze simulator's control loop
(sense, command, move) as long as a task finishes its decision inside one
tick.  ``Wait(n)`` ends at the n-th tick boundary from now, like the
firmware's 10 ms countdown; timers count 100 ms as floor(ticks / 10).

Instruction timing.  The RCX firmware's bytecode speed is not documented.
We charge every instruction ``instruction_us`` of the tick's 10 000 us
(default 50 us: 200 instructions a tick across all tasks).  That bounds how
much a busy task can do per tick (a polling loop such as
``until (Timer(0) > 5);`` does not spin forever inside one tick).  It is an
assumption, adjustable (--instruction-us), not a measurement: the default is
chosen so the bridge's decision tick (70-100 bytecodes, firmware/rcx/bridge.nqc)
fits in one 10 ms tick as the maze simulator assumes; at 100 us it spills
into the next tick now and then and the rotation count drifts by a few.

Faults.  An opcode the interpreter does not know, a truncated instruction,
an unknown value source, a call of a missing subroutine, nested calls (RCX 1
subroutines cannot call subroutines) and loop-counter overflow all log an
error, stop the task and append a ``VmFault`` to ``faults``.  Nothing is
skipped silently.

Arithmetic is 16-bit two's complement.  Division truncates towards zero;
division by zero leaves the variable unchanged; abs(-32768) is 32767.
"""

from __future__ import annotations

import logging
import random
from dataclasses import dataclass, field
from typing import Protocol

from . import devices as dv

log = logging.getLogger(__name__)

N_VARIABLES = 32
N_TIMERS = 4
N_TASKS = 10
N_SUBS = 8
N_PROGRAMS = 5
N_OUTPUTS = 3
N_INPUTS = 3
LOOP_DEPTH = 4
CALL_DEPTH = 1
PROGRAM_MEMORY_BYTES = 6000
TICK_US = 10_000
DEFAULT_INSTRUCTION_US = 50
DEFAULT_BATTERY_MV = 8400

# value sources (rcx-protocol.md "Value sources")
SRC_VARIABLE, SRC_TIMER, SRC_CONSTANT, SRC_MOTOR_STATUS, SRC_RANDOM = 0, 1, 2, 3, 4
SRC_PROGRAM, SRC_SENSOR_VALUE, SRC_SENSOR_TYPE, SRC_SENSOR_MODE = 8, 9, 10, 11
SRC_SENSOR_RAW, SRC_SENSOR_BOOL, SRC_WATCH, SRC_MESSAGE = 12, 13, 14, 15


class Body(Protocol):
    def raw(self, input_index: int) -> int: ...
    def travel_cm(self, input_index: int) -> float | None: ...
    def advance(self, outputs: list[dv.Output]) -> None: ...


class BrickFault(Exception):
    """A bytecode error inside a task: the task is stopped and the fault recorded."""


@dataclass(frozen=True)
class VmFault:
    tick: int
    program: int
    task: int
    pc: int
    opcode: int | None
    reason: str


@dataclass
class Program:
    tasks: dict[int, bytes] = field(default_factory=dict)
    subs: dict[int, bytes] = field(default_factory=dict)

    def size(self) -> int:
        return sum(map(len, self.tasks.values())) + sum(map(len, self.subs.values()))


@dataclass
class TaskRun:
    number: int
    code: bytes
    pc: int = 0
    wake_tick: int = 0
    loops: list[int] = field(default_factory=list)
    calls: list[tuple[bytes, int]] = field(default_factory=list)  # (caller code, return pc)


def wrap16(value: int) -> int:
    return ((value + 0x8000) & 0xFFFF) - 0x8000


def _s16(lo: int, hi: int) -> int:
    return wrap16(lo | hi << 8)


class Brick:
    """State and bytecode interpreter of one RCX; see the module docstring."""

    def __init__(
        self,
        body: Body,
        instruction_us: int = DEFAULT_INSTRUCTION_US,
        battery_mv: int = DEFAULT_BATTERY_MV,
        rng: random.Random | None = None,
    ) -> None:
        self.body = body
        self.instructions_per_tick = max(1, TICK_US // instruction_us)
        self.battery_mv = battery_mv
        self.rng = rng if rng is not None else random.Random(0)
        self.programs = [Program() for _ in range(N_PROGRAMS)]
        self.tick = 0
        self.faults: list[VmFault] = []
        self.sounds: list[tuple[int, str, tuple[int, ...]]] = []  # (tick, "sound"/"tone", args)
        self.sent_messages: list[int] = []  # SendMessage from programs: the serial tower is asleep
        self.instructions = 0
        self.resets = 0
        self._ops = self._op_table()
        self.power_on()

    # -- power ---------------------------------------------------------------
    def power_on(self) -> None:
        """Fresh firmware state; program memory is left alone."""
        self.variables = [0] * N_VARIABLES
        self.timer_start = [self.tick] * N_TIMERS
        self.outputs = [dv.Output() for _ in range(N_OUTPUTS)]
        self.inputs = [dv.Input() for _ in range(N_INPUTS)]
        self.tasks: list[TaskRun | None] = [None] * N_TASKS
        self.current_program = 0
        self.message = 0
        self.datalog: list[tuple[int, int]] = []
        self.datalog_size = 0
        self.watch_minutes = 0
        self._next_slot = 0

    def reset(self, keep_programs: bool = True) -> None:
        """A firmware crash / power-cycle: running tasks, variables, timers,
        sensor and motor settings are lost; program memory survives unless
        ``keep_programs`` is False."""
        self.resets += 1
        if not keep_programs:
            self.programs = [Program() for _ in range(N_PROGRAMS)]
        self.power_on()
        log.warning("brick reset at tick %d (programs %s)", self.tick, "kept" if keep_programs else "lost")

    @property
    def program(self) -> Program:
        return self.programs[self.current_program]

    @property
    def running(self) -> bool:
        return any(t is not None for t in self.tasks)

    def seconds(self) -> float:
        return self.tick * TICK_US / 1e6

    # -- tasks ---------------------------------------------------------------
    def start_task(self, number: int) -> None:
        code = self.program.tasks.get(number)
        if code is None:
            return  # the firmware ignores a start of a task that is not there
        self.tasks[number] = TaskRun(number, code, wake_tick=self.tick)

    def stop_task(self, number: int) -> None:
        if 0 <= number < N_TASKS:
            self.tasks[number] = None

    def stop_all(self) -> None:
        self.tasks = [None] * N_TASKS

    def run_tick(self) -> None:
        budget = self.instructions_per_tick
        tick = self.tick
        tasks = self.tasks
        slot = self._next_slot
        idle = 0
        while budget > 0 and idle < N_TASKS:
            t = tasks[slot]
            slot = slot + 1 if slot < N_TASKS - 1 else 0
            if t is None or t.wake_tick > tick:
                idle += 1
                continue
            idle = 0
            budget -= 1
            self._execute(t)
        self._next_slot = slot
        self.instructions += self.instructions_per_tick - budget
        self._count_edges()
        self.body.advance(self.outputs)
        self.tick += 1

    def _execute(self, t: TaskRun) -> None:
        code, pc = t.code, t.pc
        if pc >= len(code):  # ran off the end: a sub returns, a task ends
            if t.calls:
                t.code, t.pc = t.calls.pop()
            else:
                self.tasks[t.number] = None
            return
        op = code[pc]
        handler = self._ops.get(op)
        try:
            if handler is None:
                raise BrickFault(f"unknown opcode 0x{op:02x}")
            length = handler[0]
            if pc + length > len(code):
                raise BrickFault(f"opcode 0x{op:02x} truncated at the end of the code")
            t.pc = pc + length
            handler[1](t, code, pc)
        except BrickFault as exc:
            fault = VmFault(self.tick, self.current_program, t.number, pc, op, str(exc))
            self.faults.append(fault)
            log.error("task %d stopped: %s at pc %d (program %d)", t.number, exc, pc, self.current_program + 1)
            self.tasks[t.number] = None

    # -- values --------------------------------------------------------------
    def value(self, source: int, arg: int) -> int:
        if source == SRC_VARIABLE:
            if not 0 <= arg < N_VARIABLES:
                raise BrickFault(f"variable {arg} out of range")
            return self.variables[arg]
        if source == SRC_CONSTANT:
            return arg
        if source == SRC_TIMER:
            if not 0 <= arg < N_TIMERS:
                raise BrickFault(f"timer {arg} out of range")
            return ((self.tick - self.timer_start[arg]) // 10) & 0x7FFF
        if source in (SRC_SENSOR_VALUE, SRC_SENSOR_TYPE, SRC_SENSOR_MODE, SRC_SENSOR_RAW, SRC_SENSOR_BOOL):
            return self._sensor(source, arg)
        if source == SRC_MESSAGE:
            return self.message
        if source == SRC_RANDOM:
            return self.rng.randint(0, max(0, arg))
        if source == SRC_MOTOR_STATUS:
            if not 0 <= arg < N_OUTPUTS:
                raise BrickFault(f"output {arg} out of range")
            return self.outputs[arg].status()
        if source == SRC_PROGRAM:
            return self.current_program
        if source == SRC_WATCH:
            return (self.watch_minutes + self.tick // 6000) % 1440
        raise BrickFault(f"unknown value source {source}")

    def _sensor(self, source: int, port: int) -> int:
        if not 0 <= port < N_INPUTS:
            raise BrickFault(f"input {port} out of range")
        sensor = self.inputs[port]
        if source == SRC_SENSOR_TYPE:
            return sensor.sensor_type
        if source == SRC_SENSOR_MODE:
            return sensor.mode | sensor.slope
        raw = self.body.raw(port)
        if source == SRC_SENSOR_RAW:
            return raw
        if source == SRC_SENSOR_BOOL:
            return sensor.update_boolean(raw)
        return sensor.value(raw, self.body.travel_cm(port))

    def _count_edges(self) -> None:
        for port, sensor in enumerate(self.inputs):
            if sensor.mode in (dv.MODE_EDGE, dv.MODE_PULSE):
                sensor.count_edges(self.body.raw(port))

    # -- shared by bytecode and direct commands ------------------------------
    def set_outputs(self, mode_and_mask: int) -> None:
        mode = mode_and_mask & 0xC0
        for i in range(N_OUTPUTS):
            if mode_and_mask >> i & 1:
                self.outputs[i].mode = dv.OUT_ON if mode == 0x80 else dv.OUT_OFF if mode == 0x40 else dv.OUT_FLOAT

    def set_directions(self, dir_and_mask: int) -> None:
        how = dir_and_mask & 0xC0
        for i in range(N_OUTPUTS):
            if dir_and_mask >> i & 1:
                out = self.outputs[i]
                out.forward = True if how == 0x80 else (not out.forward) if how == 0x40 else False

    def set_power(self, mask: int, power: int) -> None:
        for i in range(N_OUTPUTS):
            if mask >> i & 1:
                self.outputs[i].power = max(0, min(7, power))

    def set_sensor_type(self, port: int, sensor_type: int) -> None:
        if 0 <= port < N_INPUTS:
            self.inputs[port].sensor_type = sensor_type

    def set_sensor_mode(self, port: int, mode_and_slope: int) -> None:
        if 0 <= port < N_INPUTS:
            sensor = self.inputs[port]
            sensor.mode, sensor.slope = mode_and_slope & 0xE0, mode_and_slope & 0x1F

    def clear_sensor(self, port: int) -> None:
        if 0 <= port < N_INPUTS:
            self.inputs[port].clear(self.body.travel_cm(port))

    def clear_timer(self, n: int) -> None:
        if 0 <= n < N_TIMERS:
            self.timer_start[n] = self.tick

    def play(self, kind: str, *args: int) -> None:
        self.sounds.append((self.tick, kind, args))

    def create_datalog(self, size: int) -> int:
        """0 ok, 1 not enough memory."""
        free = PROGRAM_MEMORY_BYTES - sum(p.size() for p in self.programs)
        if size * 3 > free:
            return 1
        self.datalog, self.datalog_size = [], size
        return 0

    def add_to_datalog(self, source: int, value: int) -> None:
        if len(self.datalog) < self.datalog_size:
            self.datalog.append((source, value))

    # -- bytecode ------------------------------------------------------------
    def _op_table(self) -> dict[int, tuple[int, object]]:
        """opcode -> (instruction length, handler(task, code, pc))."""
        arith = {0x14: "set", 0x24: "add", 0x34: "sub", 0x44: "div", 0x54: "mul", 0x84: "and", 0x94: "or", 0x64: "sign", 0x74: "abs"}
        table: dict[int, tuple[int, object]] = {op: (5, self._arith_op(kind)) for op, kind in arith.items()}
        table.update(
            {
                0x85: (7, self._op_check_near),
                0x95: (8, self._op_check_far),
                0x27: (2, self._op_jump_near),
                0x72: (3, self._op_jump_far),
                0x82: (3, self._op_set_loop),
                0x37: (2, self._op_dec_loop_near),
                0x92: (3, self._op_dec_loop_far),
                0x17: (2, self._op_call),
                0xF6: (1, self._op_return),
                0x43: (4, self._op_wait),
                0x21: (2, lambda t, c, pc: self.set_outputs(c[pc + 1])),
                0xE1: (2, lambda t, c, pc: self.set_directions(c[pc + 1])),
                0x13: (4, lambda t, c, pc: self.set_power(c[pc + 1], self.value(c[pc + 2], c[pc + 3]))),
                0x32: (3, lambda t, c, pc: self.set_sensor_type(c[pc + 1], c[pc + 2])),
                0x42: (3, lambda t, c, pc: self.set_sensor_mode(c[pc + 1], c[pc + 2])),
                0xD1: (2, lambda t, c, pc: self.clear_sensor(c[pc + 1])),
                0x51: (2, lambda t, c, pc: self.play("sound", c[pc + 1])),
                0x23: (4, lambda t, c, pc: self.play("tone", c[pc + 1] | c[pc + 2] << 8, c[pc + 3])),
                0x71: (2, lambda t, c, pc: self.start_task(c[pc + 1])),
                0x81: (2, lambda t, c, pc: self.stop_task(c[pc + 1])),
                0x50: (1, lambda t, c, pc: self.stop_all()),
                0x90: (1, lambda t, c, pc: setattr(self, "message", 0)),
                0xB2: (3, lambda t, c, pc: self.sent_messages.append(self.value(c[pc + 1], c[pc + 2]) & 0xFF)),
                0xA1: (2, lambda t, c, pc: self.clear_timer(c[pc + 1])),
                0x52: (3, lambda t, c, pc: self.create_datalog(c[pc + 1] | c[pc + 2] << 8)),
                0x62: (3, lambda t, c, pc: self.add_to_datalog(c[pc + 1], self.value(c[pc + 1], c[pc + 2]))),
                # display, auto-off time, IR range, watch: accepted, no effect on the robot
                0x33: (4, lambda t, c, pc: None),
                0xB1: (2, lambda t, c, pc: None),
                0x31: (2, lambda t, c, pc: None),
                0x22: (3, lambda t, c, pc: setattr(self, "watch_minutes", c[pc + 1] * 60 + c[pc + 2])),
            }
        )
        return table

    def _arith_op(self, kind: str):
        def op(t: TaskRun, c: bytes, pc: int) -> None:
            var = c[pc + 1]
            if not 0 <= var < N_VARIABLES:
                raise BrickFault(f"variable {var} out of range")
            src = c[pc + 2]
            arg = _s16(c[pc + 3], c[pc + 4]) if src == SRC_CONSTANT else c[pc + 3] | c[pc + 4] << 8
            v = self.value(src, arg)
            self.variables[var] = self._arith(kind, self.variables[var], v)

        return op

    @staticmethod
    def _arith(kind: str, a: int, b: int) -> int:
        if kind == "set":
            return wrap16(b)
        if kind == "add":
            return wrap16(a + b)
        if kind == "sub":
            return wrap16(a - b)
        if kind == "mul":
            return wrap16(a * b)
        if kind == "div":
            if b == 0:
                return a
            q = abs(a) // abs(b)
            return wrap16(q if (a >= 0) == (b >= 0) else -q)
        if kind == "and":
            return wrap16(a & b)
        if kind == "or":
            return wrap16(a | b)
        if kind == "sign":
            return (b > 0) - (b < 0)
        return min(32767, abs(b))  # abs

    def _compare(self, c: bytes, pc: int) -> bool:
        relation, src1, src2 = c[pc + 1] >> 6, c[pc + 1] & 0x3F, c[pc + 2]
        arg1 = _s16(c[pc + 3], c[pc + 4]) if src1 == SRC_CONSTANT else c[pc + 3] | c[pc + 4] << 8
        a, b = self.value(src1, arg1), self.value(src2, c[pc + 5])
        if relation == 0:
            return a <= b
        if relation == 1:
            return a >= b
        if relation == 2:
            return a != b
        return a == b

    def _op_check_near(self, t: TaskRun, c: bytes, pc: int) -> None:
        if self._compare(c, pc):
            t.pc = pc + 6 + c[pc + 6]  # forward, from the offset byte

    def _op_check_far(self, t: TaskRun, c: bytes, pc: int) -> None:
        if self._compare(c, pc):
            t.pc = pc + 6 + _s16(c[pc + 6], c[pc + 7])

    @staticmethod
    def _op_jump_near(t: TaskRun, c: bytes, pc: int) -> None:
        b = c[pc + 1]
        t.pc = pc + 1 - (b & 0x7F) if b & 0x80 else pc + 1 + b

    @staticmethod
    def _op_jump_far(t: TaskRun, c: bytes, pc: int) -> None:
        lo, hi = c[pc + 1], c[pc + 2]
        distance = (lo & 0x7F) | hi << 7  # bit 7 of the low byte says backwards
        t.pc = pc + 1 - distance if lo & 0x80 else pc + 1 + distance

    def _op_set_loop(self, t: TaskRun, c: bytes, pc: int) -> None:
        if len(t.loops) >= LOOP_DEPTH:
            raise BrickFault("loop counters nested too deep")
        t.loops.append(self.value(c[pc + 1], c[pc + 2]))

    @staticmethod
    def _dec_loop(t: TaskRun, target: int) -> None:
        if not t.loops:
            raise BrickFault("loop counter decremented with no loop set")
        if t.loops[-1] <= 0:
            t.loops.pop()
            t.pc = target
        else:
            t.loops[-1] -= 1

    def _op_dec_loop_near(self, t: TaskRun, c: bytes, pc: int) -> None:
        self._dec_loop(t, pc + 1 + c[pc + 1])

    def _op_dec_loop_far(self, t: TaskRun, c: bytes, pc: int) -> None:
        self._dec_loop(t, pc + 1 + (c[pc + 1] | c[pc + 2] << 8))

    def _op_call(self, t: TaskRun, c: bytes, pc: int) -> None:
        sub = self.program.subs.get(c[pc + 1])
        if sub is None:
            raise BrickFault(f"call of missing subroutine {c[pc + 1]}")
        if len(t.calls) >= CALL_DEPTH:
            raise BrickFault("subroutine called from a subroutine")
        t.calls.append((t.code, t.pc))
        t.code, t.pc = sub, 0

    def _op_return(self, t: TaskRun, c: bytes, pc: int) -> None:
        if t.calls:
            t.code, t.pc = t.calls.pop()
        else:
            self.tasks[t.number] = None

    def _op_wait(self, t: TaskRun, c: bytes, pc: int) -> None:
        src = c[pc + 1]
        arg = _s16(c[pc + 2], c[pc + 3]) if src == SRC_CONSTANT else c[pc + 2] | c[pc + 3] << 8
        ticks = self.value(src, arg)
        if ticks > 0:
            t.wake_tick = self.tick + ticks
