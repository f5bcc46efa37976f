"""``evohil sim rcx`` / ``python -m sim_fallback.rcx``: an emulated RCX on a new
pseudo-terminal.  The first line printed is the pty path; it serves until
SIGTERM or SIGINT.

``--link PATH`` also names the pty PATH (a symlink, as udev names a tower
/dev/serial/by-id/...): an emulator killed and started again with the same
PATH is the same device path to the daemon, as a tower plugged back in is."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from pathlib import Path

from . import brick as bk
from .faults import ByteFaults, ResetPlan
from .control import serve_control
from .server import RcxEmulator
from sim_fallback.device_link import point_link_at


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="evohil sim rcx", description=" ".join(__doc__.replace("``", "").split("\n\n")[0].split()))  # the whole first paragraph, not its first line
    parser.add_argument("--maze-seed", type=int, default=0, help="start pose / motor gains as simulate_trial(genome, SEED)")
    parser.add_argument("--no-echo", action="store_true", help="behave like the USB tower: no echo of sent bytes")
    parser.add_argument("--drop-rate", type=float, default=0.0, help="fraction of IR bytes lost")
    parser.add_argument("--corrupt-rate", type=float, default=0.0, help="fraction of IR bytes corrupted")
    parser.add_argument("--fault-seed", type=int, default=None, help="seed of the fault injection")
    parser.add_argument("--reset-after", type=float, default=None, metavar="SECONDS",
                        help="reset the brick once, SECONDS of virtual time after the first task start")
    parser.add_argument("--reset-wipes-program", action="store_true", help="the reset also loses program memory")
    parser.add_argument("--speed", type=float, default=None,
                        help="cap virtual time at this multiple of wall time while a task runs (default: CPU speed)")
    parser.add_argument("--instruction-us", type=int, default=bk.DEFAULT_INSTRUCTION_US,
                        help="virtual time charged per bytecode instruction")
    parser.add_argument("--battery-mv", type=int, default=bk.DEFAULT_BATTERY_MV, help="battery voltage the brick reports, in mV (default %(default)s)")
    parser.add_argument("--preload", metavar="FILE.rcx",
                        help="start with this nqc-compiled program in slot 1, as a brick flashed earlier keeps it")
    parser.add_argument("--control", metavar="SOCKET",
                        help="also listen on this Unix socket for the operator's hands: `evohil sim place SOCKET X_CM Y_CM HEADING_DEG` puts the robot there (a pose card's mark)")
    parser.add_argument("--link", metavar="PATH", help="also make PATH a symlink to the pty (kept across restarts with the same PATH)")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return parser


def preload_program(brick: bk.Brick, rcx_image: bytes, slot: int = 0) -> None:
    """Put an .rcx image into program memory without a download (flash once, keep it)."""
    from protocols.rcx.rcxfile import FragmentKind, parse_rcx

    image = parse_rcx(rcx_image)
    brick.programs[slot] = bk.Program(
        tasks={f.index: f.code for f in image.fragments if f.kind == FragmentKind.TASK},
        subs={f.index: f.code for f in image.fragments if f.kind == FragmentKind.SUB},
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    reset = None if args.reset_after is None else ResetPlan(args.reset_after, keep_programs=not args.reset_wipes_program)
    emulator = RcxEmulator.for_maze(
        args.maze_seed,
        instruction_us=args.instruction_us,
        battery_mv=args.battery_mv,
        echo=not args.no_echo,
        faults=ByteFaults(args.drop_rate, args.corrupt_rate, args.fault_seed),
        reset=reset,
        speed=args.speed,
    )
    if args.preload:
        preload_program(emulator.brick, Path(args.preload).read_bytes())
    path = emulator.open_pty()
    if args.link:
        point_link_at(args.link, path)
    print(path, flush=True)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    control = None
    try:
        control = serve_control(emulator, args.control) if args.control else None
        emulator.serve(stop)
    finally:
        if control is not None:
            control.shutdown()
            control.server_close()
            if os.path.exists(args.control):
                os.unlink(args.control)
        emulator.close()
        if args.link and os.path.islink(args.link) and os.readlink(args.link) == path:
            os.unlink(args.link)  # unplugged: the name goes with the device (a killed emulator leaves it dangling)
    return 0
