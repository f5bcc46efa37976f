"""Write robot_kinds/rcx_pose_card.py: the seed's arena and its pose card, drawn by the maze simulator.

The kinds sit beneath the simulators (tests/test_layers.py), so the kind
cannot ask the simulator for its arena or draw marks in it: it carries them
as data, written by this script.  tests/test_pose_card.py checks that the data
is what this script writes today, so an arena change cannot leave the card
behind.

    python scripts/make_rcx_pose_card.py            # rewrite the module
    python scripts/make_rcx_pose_card.py --check    # exit 1 if it is out of date
"""

from __future__ import annotations

import argparse
import math
import pprint
import random
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

MODULE = REPO / "robot_kinds" / "rcx_pose_card.py"
MARKS = 64  # the longest card a run may ask for (server.schemas.PoseCard)


def module_text() -> str:
    from sim_fallback.maze import default_maze, random_start_pose

    world = default_maze()
    rng = random.Random("evohil pose card 0")  # one card for every run, drawn once
    marks = []
    for _ in range(MARKS):
        x, y, heading = random_start_pose(world, rng)  # anywhere free, 1 cm clear, any heading: a fresh placement
        marks.append((round(x, 1), round(y, 1), float(round(math.degrees(heading)) % 360)))  # what a hand can place
    return (
        '"""The seed\'s arena (the hexagonal maze) and its pose card, as data: written by scripts/make_rcx_pose_card.py\n'
        "from the maze simulator; do not edit by hand (tests/test_pose_card.py checks it against the simulator).\n\n"
        "ARENA: the walls in cm (outer polygon, islands, cans as x, y, radius), to draw the card in.\n"
        "MARKS: (x cm, y cm, heading in degrees counter-clockwise from +x), mark 1 first; a card of N marks is the first N.\n"
        '"""\n\n'
        f"ARENA = {pprint.pformat(world.description(), width=120, sort_dicts=True)}\n\n"
        f"MARKS = {pprint.pformat(tuple(marks), width=120)}\n"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if the module is not what the simulator draws now")
    args = parser.parse_args()
    text = module_text()
    if args.check:
        current = MODULE.read_text() if MODULE.exists() else ""
        print("up to date" if current == text else f"{MODULE} is out of date: run python scripts/make_rcx_pose_card.py")
        return 0 if current == text else 1
    MODULE.write_text(text)
    print(f"wrote {MODULE}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
