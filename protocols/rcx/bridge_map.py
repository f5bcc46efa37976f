"""The PC side of the NQC bridge's variable map and wiring.

Every number here is parsed from the ``#define`` lines of
``firmware/rcx/bridge.nqc``, the one place they are written (the kind's
:mod:`robot_kinds.rcx_nqc` reads the file).  This layer knows which variable
holds what; it knows nothing about bytes on the wire (that is the daemon's
``robot_clients.rcx.link``, or the emulator's own) nor about leases and
trials (the backend).  The daemon and the RCX emulator both read it.
"""

from __future__ import annotations

import enum
import functools
import re
from dataclasses import dataclass, field
from pathlib import Path

from robot_kinds.rcx_nqc import BRIDGE_SOURCE, BridgeSourceError, duration_units, numeric_defines, parse_defines
from robot_kinds.rcx_wallfollower import (
    BITS_PER_STATE,
    GENOME_STATES,
    SensorState,
    TouchReadings,
    validate_genome,
)

_RESERVE = re.compile(r"^\s*#pragma\s+reserve\s+(\d+)\s+(\d+)")
_VARIABLE_REF = re.compile(r"^@\((\w+)\)$")


class BridgeMapError(BridgeSourceError):
    """bridge.nqc lacks a definition the PC side needs, or defines it oddly."""


def _prefixed(numbers: dict[str, int], prefix: str) -> dict[str, int]:
    return {name[len(prefix) :]: value for name, value in numbers.items() if name.startswith(prefix)}


@dataclass(frozen=True)
class Wiring:
    """How the six touch switches and the rotation sensor reach the RCX inputs.

    Ports are 0-based (NQC ``SENSOR_1`` is port 0); outputs are letters.
    A *pattern* is the sum of the ``switch_bits`` pressed on one input.
    """

    left_input: int
    right_input: int
    rotation_input: int
    left_output: str
    right_output: str
    switch_bits: dict[str, int]  # "BUMPER" / "ANTENNA_OUT" / "ANTENNA_IN" -> bit
    resistor_ohms: dict[int, int]  # switch bit -> the resistor it shorts
    raw_levels: dict[int, int]  # pattern -> published raw reading
    raw_min: dict[int, int]  # pattern -> lowest raw value decoded as it (all but the lowest level)

    def pattern_of(self, bumper: bool, antenna_out: bool, antenna_in: bool) -> int:
        bits = self.switch_bits
        return bits["BUMPER"] * bumper + bits["ANTENNA_OUT"] * antenna_out + bits["ANTENNA_IN"] * antenna_in

    def raw_values(self, touch: TouchReadings) -> dict[int, int]:
        """Raw readings {port: 0-1023} the bridge sees for these switches (for emulators)."""
        left = self.pattern_of(touch.bumper_left, touch.left_antenna_out, touch.left_antenna_in)
        right = self.pattern_of(touch.bumper_right, touch.right_antenna_out, touch.right_antenna_in)
        return {self.left_input: self.raw_levels[left], self.right_input: self.raw_levels[right]}

    def decode_raw(self, raw: int) -> int:
        """The bridge's decode_raw(): raw value -> pattern, by the same thresholds."""
        for pattern, minimum in sorted(self.raw_min.items(), key=lambda item: -item[1]):
            if raw >= minimum:
                return pattern
        return min(self.raw_levels, key=self.raw_levels.__getitem__)

    def touch_from_patterns(self, left: int, right: int) -> TouchReadings:
        bits = self.switch_bits
        return TouchReadings(
            bumper_left=bool(left & bits["BUMPER"]),
            bumper_right=bool(right & bits["BUMPER"]),
            left_antenna_in=bool(left & bits["ANTENNA_IN"]),
            left_antenna_out=bool(left & bits["ANTENNA_OUT"]),
            right_antenna_in=bool(right & bits["ANTENNA_IN"]),
            right_antenna_out=bool(right & bits["ANTENNA_OUT"]),
        )


@dataclass(frozen=True)
class BridgeMap:
    """Variable numbers, codes and units of one bridge.nqc."""

    version: int
    genome_vars: dict[SensorState, int]  # S2..S9 -> variable
    variables: dict[str, int]  # every VAR_x as "x" -> variable, genome included
    reserved: range  # variables the bridge keeps off the compiler's allocation
    Status: type[enum.IntEnum]
    Command: type[enum.IntEnum]
    duration_unit_ms: int
    duration_default: int
    trial_timer: int
    control_tick_ms: int
    genome_s1_byte: int  # the byte the bridge uses for S1 (fixed, not in the genome)
    wiring: Wiring
    defines: dict[str, str] = field(repr=False)

    def var(self, name: str) -> int:
        """Variable number of ``VAR_<NAME>`` (``bridge.var("rotation")``)."""
        try:
            return self.variables[name.upper()]
        except KeyError:
            raise BridgeMapError(f"bridge.nqc has no VAR_{name.upper()}") from None

    def number(self, name: str) -> int:
        """The value of a numeric ``#define`` (``bridge.number("WALK_MOVE_MIN")``)."""
        try:
            return int(self.defines[name], 0)
        except (KeyError, ValueError):
            raise BridgeMapError(f"bridge.nqc has no numeric #define {name}") from None

    def genome_bytes(self, genome: str) -> dict[int, int]:
        """{variable: 0-255} to write for a genome, s1 the most significant bit of each byte."""
        validate_genome(genome)
        return {
            self.genome_vars[state]: int(genome[i * BITS_PER_STATE : (i + 1) * BITS_PER_STATE], 2)
            for i, state in enumerate(GENOME_STATES)
        }

    def duration_units(self, seconds: float) -> int:
        return duration_units(seconds, self.duration_unit_ms)


def _wiring(numbers: dict[str, int], defines: dict[str, str]) -> Wiring:
    def port(name: str) -> int:
        match = re.fullmatch(r"SENSOR_([1-3])", defines.get(name, ""))
        if not match:
            raise BridgeMapError(f"{name} must be SENSOR_1..SENSOR_3, got {defines.get(name)!r}")
        return int(match.group(1)) - 1

    def output(name: str) -> str:
        match = re.fullmatch(r"OUT_([ABC])", defines.get(name, ""))
        if not match:
            raise BridgeMapError(f"{name} must be OUT_A..OUT_C, got {defines.get(name)!r}")
        return match.group(1)

    return Wiring(
        left_input=port("INPUT_LEFT"),
        right_input=port("INPUT_RIGHT"),
        rotation_input=port("INPUT_ROTATION"),
        left_output=output("OUTPUT_LEFT"),
        right_output=output("OUTPUT_RIGHT"),
        switch_bits=_prefixed(numbers, "SWITCH_"),
        resistor_ohms={int(k): v for k, v in _prefixed(numbers, "RESISTOR_OHMS_").items()},
        raw_levels={int(k): v for k, v in _prefixed(numbers, "RAW_LEVEL_").items()},
        raw_min={int(k): v for k, v in _prefixed(numbers, "RAW_MIN_").items()},
    )


def parse_bridge_map(source: str) -> BridgeMap:
    defines = parse_defines(source)
    numbers = numeric_defines(defines)
    variables = _prefixed(numbers, "VAR_")
    try:
        genome_vars = {state: variables[f"GENOME_S{int(state)}"] for state in GENOME_STATES}
        reserve = next(m for m in map(_RESERVE.match, source.splitlines()) if m)
        status = enum.IntEnum("BridgeStatus", _prefixed(numbers, "STATUS_"))
        command = enum.IntEnum("BridgeCommand", _prefixed(numbers, "CMD_"))
        return BridgeMap(
            version=numbers["BRIDGE_VERSION"],
            genome_vars=genome_vars,
            variables=variables,
            reserved=range(int(reserve.group(1)), int(reserve.group(2)) + 1),
            Status=status,
            Command=command,
            duration_unit_ms=numbers["DURATION_UNIT_MS"],
            duration_default=numbers["DURATION_DEFAULT"],
            trial_timer=numbers["TIMER_TRIAL"],
            control_tick_ms=numbers["CONTROL_TICK_MS"],
            genome_s1_byte=numbers["GENOME_S1"],
            wiring=_wiring(numbers, defines),
            defines=defines,
        )
    except (KeyError, StopIteration) as exc:
        raise BridgeMapError(f"bridge.nqc lacks {exc}") from None


@functools.lru_cache(maxsize=None)
def load_bridge_map(path: Path = BRIDGE_SOURCE) -> BridgeMap:
    """The map of the bridge shipped in firmware/rcx/ (parsed once per path)."""
    return parse_bridge_map(Path(path).read_text())


def genome_variable_refs(bridge: BridgeMap) -> dict[str, str]:
    """GENOME_Sn -> the VAR_ it reads (``@(VAR_GENOME_S2)``), as bridge.nqc spells it."""
    refs = {}
    for name, value in bridge.defines.items():
        match = _VARIABLE_REF.match(value)
        if name.startswith("GENOME_S") and match:
            refs[name] = match.group(1)
    return refs
