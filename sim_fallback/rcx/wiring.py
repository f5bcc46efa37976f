"""How the simulated tactile robot is wired to the emulated RCX: which switch
sits on which input behind which resistor, which output drives which side,
and what a rotation-sensor count is.  The numbers come from the firmware's
single definition (the #defines of firmware/rcx/bridge.nqc, parsed by
protocols/rcx/bridge_map.py); this module only turns them into the
emulator's terms.

Outputs (seed section 4: one motor per side):

    output A  left side       output C  right side       output B  unused

Inputs 1 and 2 each carry three touch switches through a resistor network:
three resistors in series, each bridged by its switch, so a pressed switch
shorts its resistor out (raw = 1023 * R / (R + 10 kOhm) with R the resistance
left in series).  Which switch shorts which resistor, and the published raw
level of every combination, are the firmware's SWITCH_*, RESISTOR_OHMS_* and
RAW_LEVEL_* defines; the emulator serves exactly those levels, so the
bridge's thresholds decode them as a real brick would.  The centre bumper
presses both bumper switches (TouchReadings).

Input 3 (index 2) is the rotation sensor, 16 counts per revolution of its
axle, geared to the free tail wheel so that one count is the maze simulator's
5.9 mm of tail-wheel travel (robot.CM_PER_COUNT): one axle revolution is
16 x 5.9 mm = 9.44 cm of travel.  The count is
floor(travel_since_clear / 0.59 cm + 1e-6), the very expression the maze
simulator uses, so a sensor cleared at the start of a trial counts what
``simulate_trial`` reports.
"""

from __future__ import annotations

import math

from robot_kinds.rcx_wallfollower import TouchReadings
from protocols.rcx.bridge_map import load_bridge_map
from sim_fallback.maze.robot import CM_PER_COUNT

# The wiring is the firmware's: firmware/rcx/bridge.nqc states it once in its
# #defines (ports, which switch shorts which resistor, the published raw
# levels) and the emulator builds the same robot from that single definition.
_BRIDGE_WIRING = load_bridge_map().wiring

LEFT_MOTOR_OUTPUT = "ABC".index(_BRIDGE_WIRING.left_output)
RIGHT_MOTOR_OUTPUT = "ABC".index(_BRIDGE_WIRING.right_output)

LEFT_TOUCH_INPUT = _BRIDGE_WIRING.left_input
RIGHT_TOUCH_INPUT = _BRIDGE_WIRING.right_input
ROTATION_INPUT = _BRIDGE_WIRING.rotation_input

PULL_UP_KOHM = 10
_SWITCH_FIELD = {"ANTENNA_OUT": "{side}_antenna_out", "ANTENNA_IN": "{side}_antenna_in", "BUMPER": "bumper_{side}"}
_BIT_OF_KOHM = {ohms // 1000: bit for bit, ohms in _BRIDGE_WIRING.resistor_ohms.items()}
_SWITCH_OF_BIT = {bit: name for name, bit in _BRIDGE_WIRING.switch_bits.items()}
RESISTORS_KOHM = tuple(sorted(_BIT_OF_KOHM))

# input index -> TouchReadings field bridged across each resistor of RESISTORS_KOHM
SWITCHES: dict[int, tuple[str, ...]] = {
    port: tuple(_SWITCH_FIELD[_SWITCH_OF_BIT[_BIT_OF_KOHM[r]]].format(side=side) for r in RESISTORS_KOHM)
    for port, side in ((LEFT_TOUCH_INPUT, "left"), (RIGHT_TOUCH_INPUT, "right"))
}

# frozenset of shorted resistors (kOhm) -> raw reading of the published build
RAW_LEVELS: dict[frozenset[int], int] = {
    frozenset(r for r in RESISTORS_KOHM if pattern & _BIT_OF_KOHM[r]): raw for pattern, raw in _BRIDGE_WIRING.raw_levels.items()
}

UNCONNECTED_RAW = 1023  # an open input reads full scale
ROTATION_RAW = 1023  # the rotation sensor's raw level is not modelled

ROTATION_COUNTS_PER_REVOLUTION = 16
CM_PER_ROTATION_COUNT = CM_PER_COUNT  # 0.59 cm, see the module docstring
CM_PER_AXLE_REVOLUTION = ROTATION_COUNTS_PER_REVOLUTION * CM_PER_ROTATION_COUNT


def divider_raw(series_kohm: float) -> int:
    """The ideal divider: raw = 1023 * R / (R + 10 kOhm)."""
    return round(1023 * series_kohm / (series_kohm + PULL_UP_KOHM))


def pressed_resistors(touch: TouchReadings, input_index: int) -> frozenset[int]:
    fields = SWITCHES[input_index]
    return frozenset(r for r, name in zip(RESISTORS_KOHM, fields) if getattr(touch, name))


def touch_raw(touch: TouchReadings, input_index: int) -> int:
    """Raw reading (0-1023) of a touch input for the six switches' states."""
    return RAW_LEVELS[pressed_resistors(touch, input_index)]


def rotation_count(travel_cm: float) -> int:
    """Rotation-sensor counts for a signed tail-wheel travel since the last clear."""
    return math.floor(travel_cm / CM_PER_ROTATION_COUNT + 1e-6)
