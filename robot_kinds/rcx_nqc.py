"""rcx-wallfollower's program for the brick: the NQC bridge's source, and one evolved behaviour as a standalone NQC program.

The kind's firmware is ``firmware/rcx/bridge.nqc``.  The PC drives it over IR
through its variable map (:mod:`protocols.rcx.bridge_map`, parsed from the
``#define`` lines read here); its controller block, with a genome baked in
as constants instead of read from the PC-written variables, is the seed's
"NQC source code ... to run the adapted behaviours" that :func:`export_nqc`
writes (wiring, sensor decoding, classification, motor actions, eq. 5
delays).  No IR link is needed to run it; download it with
``nqc -TRCX -d behaviour.nqc`` and press Run.

This sits with the kind, beneath the protocols, because the server's export
route asks the kind for it (``RobotKind.export_program``) and a kind imports
nothing above it.
"""

from __future__ import annotations

import re
from importlib.resources import files
from pathlib import Path

from robot_kinds.rcx_wallfollower import (
    BITS_PER_STATE,
    DEFAULT_ACTION,
    GENOME_STATES,
    encode_state,
    format_table,
    validate_genome,
)

# firmware/rcx/ in the repository, package evohil_firmware.rcx in the wheel (see setup.py).
FIRMWARE_DIR = Path(str(files("evohil_firmware.rcx")))
BRIDGE_SOURCE = FIRMWARE_DIR / "bridge.nqc"

CONTROLLER_BEGIN = "// ==== controller begin"
CONTROLLER_END = "// ==== controller end ===="
MEDIA_TYPE = "text/plain; charset=utf-8"

_DEFINE = re.compile(r"^\s*#define\s+(\w+)\s+(.+?)\s*(?://.*)?$")
_NUMBER = re.compile(r"^(0[xX][0-9a-fA-F]+|-?\d+)$")


class BridgeSourceError(ValueError):
    """bridge.nqc lacks what the PC side needs, or a number will not fit the bridge's variables."""


def parse_defines(source: str) -> dict[str, str]:
    """``#define NAME VALUE`` lines -> {NAME: VALUE text}, comments stripped."""
    defines: dict[str, str] = {}
    for line in source.splitlines():
        match = _DEFINE.match(line)
        if match:
            defines[match.group(1)] = match.group(2)
    return defines


def numeric_defines(defines: dict[str, str]) -> dict[str, int]:
    return {name: int(value, 0) for name, value in defines.items() if _NUMBER.match(value)}


def duration_units(seconds: float, unit_ms: int) -> int:
    """A length in the bridge's timer units of ``unit_ms`` (its DURATION_UNIT_MS): an RCX variable holds 1-32767 of them."""
    units = round(seconds * 1000 / unit_ms)
    if not 0 < units <= 32767:
        raise BridgeSourceError(f"trial of {seconds} s is outside 1-32767 units of {unit_ms} ms")
    return units


def controller_block(source: str) -> str:
    """The text of bridge.nqc from the controller-begin marker line to the end marker."""
    try:
        start = source.index(CONTROLLER_BEGIN)
        stop = source.index(CONTROLLER_END, start) + len(CONTROLLER_END)
    except ValueError:
        raise BridgeSourceError(f"{BRIDGE_SOURCE} has no controller begin/end markers") from None
    return source[start:stop]


def _s1_byte() -> int:
    left, right = DEFAULT_ACTION.left, DEFAULT_ACTION.right
    return int(encode_state((left.direction, right.direction), left.delay_ms, right.delay_ms), 2)


def _trial_loop(source: str, duration_s: float | None) -> list[str]:
    if duration_s is None:
        return ["    while (true) controller_tick();"]
    numbers = numeric_defines(parse_defines(source))
    try:
        timer, unit_ms = numbers["TIMER_TRIAL"], numbers["DURATION_UNIT_MS"]
    except KeyError as exc:
        raise BridgeSourceError(f"{BRIDGE_SOURCE} lacks {exc}") from None
    return [
        f"    ClearTimer({timer});",
        f"    while (Timer({timer}) < {duration_units(duration_s, unit_ms)}) controller_tick();  // {duration_s:g} s",
        "    Off(OUTPUT_LEFT + OUTPUT_RIGHT);",
    ]


def export_nqc(genome: str, duration_s: float | None = None, title: str | None = None) -> str:
    """NQC source for ``genome``; runs until stopped, or for ``duration_s`` then stops the motors."""
    validate_genome(genome)
    source = BRIDGE_SOURCE.read_text()
    table = "\n".join(f"//   {line}" for line in format_table(genome).splitlines())
    defines = [f"#define GENOME_S1 {_s1_byte():<5} // no contact: both forward, 0 ms (seed 5.1)"]
    for i, state in enumerate(GENOME_STATES):
        bits = genome[i * BITS_PER_STATE : (i + 1) * BITS_PER_STATE]
        defines.append(f"#define GENOME_S{int(state)} {int(bits, 2):<5} // {bits}  {state.label}")
    lines = [
        f"// {title or 'Evolved tactile wall-following behaviour'} for the LEGO RCX",
        "// (seed rcx-tactile-wall-following-ga-lwr.txt, Table 1 layout), exported by evohil.",
        f"// genome {genome}",
        "//",
        table,
        "//",
        "// Build and download:  nqc -TRCX -d this_file.nqc   (RCX 2: -TRCX2)",
        "",
        *defines,
        "",
        controller_block(source),
        "",
        "task main()",
        "{",
        "    controller_setup();",
        "    controller_reset();",
        *_trial_loop(source, duration_s),
        "}",
        "",
    ]
    return "\n".join(lines)
