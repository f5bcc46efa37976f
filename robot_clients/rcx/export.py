"""Write a standalone NQC program that runs one evolved behaviour on the RCX.

The seed's "NQC source code ... to run the adapted behaviours": the controller
block of ``firmware/rcx/bridge.nqc`` (wiring, sensor decoding, classification,
motor actions, eq. 5 delays) with the genome baked in as constants instead of
read from the PC-written variables.  No IR link is needed to run it; download
it with ``nqc -TRCX -d behaviour.nqc`` and press Run.
"""

from __future__ import annotations

from robot_kinds.rcx_wallfollower import (
    BITS_PER_STATE,
    DEFAULT_ACTION,
    GENOME_STATES,
    encode_state,
    format_table,
    validate_genome,
)
from robot_clients.rcx.bridge_map import BRIDGE_SOURCE, load_bridge_map

CONTROLLER_BEGIN = "// ==== controller begin"
CONTROLLER_END = "// ==== controller end ===="


class ExportError(ValueError):
    pass


def controller_block(source: str) -> str:
    """The text of bridge.nqc from the controller-begin marker line to the end marker."""
    try:
        start = source.index(CONTROLLER_BEGIN)
        stop = source.index(CONTROLLER_END, start) + len(CONTROLLER_END)
    except ValueError:
        raise ExportError(f"{BRIDGE_SOURCE} has no controller begin/end markers") from None
    return source[start:stop]


def _s1_byte() -> int:
    left, right = DEFAULT_ACTION.left, DEFAULT_ACTION.right
    return int(encode_state((left.direction, right.direction), left.delay_ms, right.delay_ms), 2)


def export_nqc(genome: str, duration_s: float | None = None, title: str | None = None) -> str:
    """NQC source for ``genome``; runs until stopped, or for ``duration_s`` then stops the motors."""
    validate_genome(genome)
    bridge = load_bridge_map()
    table = "\n".join(f"//   {line}" for line in format_table(genome).splitlines())
    defines = [f"#define GENOME_S1 {_s1_byte():<5} // no contact: both forward, 0 ms (seed 5.1)"]
    for i, state in enumerate(GENOME_STATES):
        bits = genome[i * BITS_PER_STATE : (i + 1) * BITS_PER_STATE]
        defines.append(f"#define GENOME_S{int(state)} {int(bits, 2):<5} // {bits}  {state.label}")
    if duration_s is None:
        loop = ["    while (true) controller_tick();"]
    else:
        units = bridge.duration_units(duration_s)
        loop = [
            f"    ClearTimer({bridge.trial_timer});",
            f"    while (Timer({bridge.trial_timer}) < {units}) controller_tick();  // {duration_s:g} s",
            "    Off(OUTPUT_LEFT + OUTPUT_RIGHT);",
        ]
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
        controller_block(BRIDGE_SOURCE.read_text()),
        "",
        "task main()",
        "{",
        "    controller_setup();",
        "    controller_reset();",
        *loop,
        "}",
        "",
    ]
    return "\n".join(lines)
