"""Regenerate the motor-action block of bridge.nqc from the kind module.

The motor action codes 0-7 are defined once, in
``evohil/kinds/rcx_wallfollower.py`` (``MOTOR_ACTIONS``).  NQC cannot import
Python, so the two ``drive_*`` subroutines of ``bridge.nqc`` between the
``BEGIN GENERATED motor actions`` / ``END GENERATED motor actions`` markers are
written by this script.  ``tests/test_rcx_firmware.py`` fails if they are
stale.

    python firmware/rcx/generate.py          # rewrite the block
    python firmware/rcx/generate.py --check  # exit 1 if it is out of date
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

BRIDGE_SOURCE = Path(__file__).resolve().parent / "bridge.nqc"
BEGIN = "// BEGIN GENERATED motor actions: python firmware/rcx/generate.py (from MOTOR_ACTIONS)"
END = "// END GENERATED motor actions"

_NQC_CALL = {"fwd": "OnFwd", "rev": "OnRev"}


def _drive_sub(side: str, output: str, directions: list[str]) -> str:
    """One subroutine: the action code in ``action`` -> this motor's direction."""
    lines = [f"sub drive_{side}()", "{"]
    branches = [(d, [code for code, dir_ in enumerate(directions) if dir_ == d]) for d in ("fwd", "rev")]
    keyword = "if"
    for direction, codes in branches:
        if not codes:
            continue
        test = " || ".join(f"action == {code}" for code in codes)
        lines.append(f"    {keyword} ({test}) {_NQC_CALL[direction]}({output});")
        keyword = "else if"
    lines.append(f"    else Float({output});" if keyword != "if" else f"    Float({output});")
    lines.append("}")
    return "\n".join(lines)


def motor_action_block() -> str:
    from robot_kinds.rcx_wallfollower import MOTOR_ACTIONS

    left = [action[0].value for action in MOTOR_ACTIONS]
    right = [action[1].value for action in MOTOR_ACTIONS]
    return "\n".join(
        [BEGIN, _drive_sub("left", "OUTPUT_LEFT", left), "", _drive_sub("right", "OUTPUT_RIGHT", right), END]
    )


def render(source: str) -> str:
    start, stop = source.index(BEGIN), source.index(END) + len(END)
    return source[:start] + motor_action_block() + source[stop:]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only report whether bridge.nqc is up to date")
    args = parser.parse_args(argv)
    current = BRIDGE_SOURCE.read_text()
    wanted = render(current)
    if args.check:
        if wanted != current:
            print(f"{BRIDGE_SOURCE} is out of date: run python firmware/rcx/generate.py", file=sys.stderr)
            return 1
        return 0
    if wanted != current:
        BRIDGE_SOURCE.write_text(wanted)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(BRIDGE_SOURCE.parents[2]))  # run from anywhere: make `evohil` importable
    sys.exit(main())
