"""``evohil sim asguard`` / ``python -m sim_fallback.asguard``: an emulated AsGuard board behind an SLCAN adapter.

It serves on a new pseudo-terminal (the default) or on TCP at 127.0.0.1; the
first line printed is the channel for python-can's slcan interface, and it
serves until SIGTERM or SIGINT (exit code 0).  ``--link PATH`` also names the
pty PATH (a symlink, as udev names a USB-CAN adapter): an emulator killed and
started again with the same PATH is the same channel to the daemon.

    python -m sim_fallback.asguard --tcp 0      # prints socket://127.0.0.1:PORT
    can.Bus(interface="slcan", channel="socket://127.0.0.1:PORT", bitrate=500000, sleep_after_open=0)
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading

from protocols.asguard.contract import BITRATE, Fault

from robot_kinds.asguard_gait import TRIAL_VARIATIONS

from .board import BoardEmulator, BoardSettings, MotorFaultPlan
from .rover import RoverSettings
from .slcan_device import CANABLE_DEFAULT_BITRATE, SlcanAdapter, SlcanDevice
from sim_fallback.device_link import point_link_at

MOTORS = {"fl": Fault.MOTOR_FL, "fr": Fault.MOTOR_FR, "hl": Fault.MOTOR_HL, "hr": Fault.MOTOR_HR}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="evohil sim asguard", description=" ".join(__doc__.replace("``", "").split("\n\n")[0].split()))  # the whole first paragraph, not its first line
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal (the default)")
    where.add_argument("--tcp", type=int, metavar="PORT", help="serve on 127.0.0.1:PORT (0: a free port; the real one is printed)")
    parser.add_argument("--realtime-factor", type=float, default=0.0,
                        help="simulated seconds per wall second while a trial runs (default 0: as fast as the CPU allows)")
    parser.add_argument("--no-telemetry", action="store_true", help="send no IMU_TELEMETRY frames")
    parser.add_argument("--no-sim-truth", action="store_true",
                        help="send no SIM_TRUTH frames (the simulator's ground truth before each result), as a real board sends none")
    parser.add_argument("--drop-result-of", type=int, nargs="+", default=[], metavar="N",
                        help="lose the TRIAL_RESULT of the board's N-th trial (1-based, trials it ran)")
    parser.add_argument("--motor-fault-after", type=float, metavar="SECONDS",
                        help="a motor fails this many simulated seconds into the trial of --motor-fault-trial")
    parser.add_argument("--motor-fault-trial", type=int, default=1, metavar="N", help="which trial the motor fault hits (default 1)")
    parser.add_argument("--motor-fault-wheel", choices=sorted(MOTORS), default="fl", help="which wheel's motor fails: %(choices)s (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="base seed; each trial's is derived from it and the trial id")
    parser.add_argument("--trial-variation", choices=TRIAL_VARIATIONS, default="none",
                        help="how trials of one gait differ: none (only the IMU's noise) or lab (start heading, ground friction, motor gains "
                        "and encoder zeros drawn per trial, as the kind option trial_variation of asguard-gait): default %(default)s")
    parser.add_argument("--link", metavar="PATH", help="with --pty: also make PATH a symlink to the pty (kept across restarts with the same PATH)")
    parser.add_argument("--adapter-default-bitrate", type=int, default=CANABLE_DEFAULT_BITRATE, metavar="BIT/S",
                        help=f"the adapter's bit rate when the host opens it without setting one (python-can's slcan without bitrate=): default %(default)s, "
                        f"as a CANable 2.0; {BITRATE} lets such a host through; 0 refuses the open, as a LAWICEL CANUSB. Either way a warning is logged")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return parser


def board_settings(args: argparse.Namespace) -> BoardSettings:
    fault = None
    if args.motor_fault_after is not None:
        fault = MotorFaultPlan(args.motor_fault_after, args.motor_fault_trial, MOTORS[args.motor_fault_wheel])
    return BoardSettings(
        realtime_factor=args.realtime_factor,
        telemetry=not args.no_telemetry,
        sim_truth=not args.no_sim_truth,
        seed=args.seed,
        rover=RoverSettings.for_variation(args.trial_variation),
        drop_result_of=frozenset(args.drop_result_of),
        motor_fault=fault,
    )


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        settings = board_settings(args)
    except ValueError as error:
        parser.error(str(error))
    if args.link and args.tcp is not None:
        parser.error("--link names a pty; a TCP channel keeps its port")
    try:
        adapter = SlcanAdapter(bus_bitrate=BITRATE, unset_bitrate=args.adapter_default_bitrate or None)
    except ValueError as error:
        parser.error(f"--adapter-default-bitrate: {error}")
    device = SlcanDevice.open_tcp(args.tcp, adapter=adapter) if args.tcp is not None else SlcanDevice.open_pty(adapter=adapter)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        with BoardEmulator(device, settings):
            if args.link:
                point_link_at(args.link, device.channel)
            print(device.channel, flush=True)
            while not stop.wait(0.5):
                pass
    finally:
        device.close()
        if args.link and os.path.islink(args.link) and os.readlink(args.link) == device.channel:
            os.unlink(args.link)  # unplugged: the name goes with the device (a killed emulator leaves it dangling)
    return 0
