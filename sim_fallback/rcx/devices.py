"""The brick's outputs and inputs, and the body they are wired to.

An output is on / off (brake) / float, forward / reverse, power 0-7 (the
RCX's three-part motor state).  An input has a sensor type and a mode and
turns the raw reading of the body into a value the way the RCX firmware
does (RCX 1.0 conventions; rcx-protocol.md, "Value sources"):

* raw (00): the raw reading 0-1023;
* boolean (20): 1 below 460, 0 above 562, unchanged in between (hysteresis);
* edge (40) / pulse (60): count of boolean transitions / of presses, counted
  once per 10 ms tick;
* percent (80): 146 - raw / 7 clamped to 0..100 (the light-sensor scaling);
* angle (E0): the rotation count since the last clear.

``MazeBody`` couples outputs A/C and inputs 1-3 to a ``MazeRobot`` according
to wiring.py.  Any object with the same three methods can stand in for it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from sim_fallback.maze.physics import BRAKE, FLT, FULL_POWER, FWD, REV, MazeRobot

from . import wiring

OUT_ON, OUT_OFF, OUT_FLOAT = 0x80, 0x40, 0x00

SENSOR_NONE, SENSOR_SWITCH, SENSOR_TEMPERATURE, SENSOR_LIGHT, SENSOR_ROTATION = range(5)
MODE_RAW, MODE_BOOL, MODE_EDGE, MODE_PULSE, MODE_PERCENT = 0x00, 0x20, 0x40, 0x60, 0x80
MODE_CELSIUS, MODE_FAHRENHEIT, MODE_ANGLE = 0xA0, 0xC0, 0xE0
BOOL_ON_BELOW, BOOL_OFF_ABOVE = 460, 562


@dataclass
class Output:
    mode: int = OUT_FLOAT
    forward: bool = True
    power: int = FULL_POWER

    def drive(self) -> int:
        """Drive code for the maze robot."""
        if self.mode == OUT_FLOAT:
            return FLT
        if self.mode == OUT_OFF:
            return BRAKE
        return FWD if self.forward else REV

    def status(self) -> int:
        """Value source 3: bit 7 on, bit 6 brake, bit 3 forward, bits 0-2 power."""
        return (
            (0x80 if self.mode == OUT_ON else 0)
            | (0x40 if self.mode == OUT_OFF else 0)
            | (0x08 if self.forward else 0)
            | self.power
        )


@dataclass
class Input:
    sensor_type: int = SENSOR_NONE
    mode: int = MODE_RAW
    slope: int = 0
    boolean: int = 0
    counter: int = 0  # edge / pulse counts
    travel_at_clear: float = 0.0
    _last_raw: int = field(default=wiring.UNCONNECTED_RAW, repr=False)

    def update_boolean(self, raw: int) -> int:
        if raw < BOOL_ON_BELOW:
            self.boolean = 1
        elif raw > BOOL_OFF_ABOVE:
            self.boolean = 0
        return self.boolean

    def count_edges(self, raw: int) -> None:
        before = self.boolean
        after = self.update_boolean(raw)
        if before != after and (self.mode == MODE_EDGE or after == 1):
            self.counter += 1

    def value(self, raw: int, travel_cm: float | None) -> int:
        mode = self.mode
        if mode == MODE_ANGLE:
            return wiring.rotation_count((travel_cm or 0.0) - self.travel_at_clear)
        if mode == MODE_RAW:
            return raw
        if mode == MODE_BOOL:
            return self.update_boolean(raw)
        if mode in (MODE_EDGE, MODE_PULSE):
            return self.counter
        if mode == MODE_PERCENT:
            return max(0, min(100, 146 - raw // 7))
        # temperature modes: not wired on this robot; report the raw-derived tenths of a degree
        return (785 - raw) * 10 // 8

    def clear(self, travel_cm: float | None) -> None:
        self.counter = 0
        self.travel_at_clear = travel_cm or 0.0


class MazeBody:
    """Outputs A/C drive the maze robot's sides, inputs read its switches and tail wheel."""

    def __init__(self, robot: MazeRobot) -> None:
        self.robot = robot

    def raw(self, input_index: int) -> int:
        if input_index in wiring.SWITCHES:
            return wiring.touch_raw(self.robot.touch(), input_index)
        if input_index == wiring.ROTATION_INPUT:
            return wiring.ROTATION_RAW
        return wiring.UNCONNECTED_RAW

    def travel_cm(self, input_index: int) -> float | None:
        return self.robot.tail_cm if input_index == wiring.ROTATION_INPUT else None

    def advance(self, outputs: list[Output]) -> None:
        left, right = outputs[wiring.LEFT_MOTOR_OUTPUT], outputs[wiring.RIGHT_MOTOR_OUTPUT]
        self.robot.step(left.drive(), right.drive(), left.power, right.power)
