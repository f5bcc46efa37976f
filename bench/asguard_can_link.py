"""The CAN link's cost per AsGuard trial, against the physical minimum at 500 kbit/s, and the telemetry's bus load.

Three links to the board emulator (sim_fallback/asguard/board.py), each the
host side a real python-can bus: ``virtual`` (in-process), ``slcan`` on a
pseudo-terminal, and ``slcan`` over TCP (``socket://127.0.0.1:PORT``, what
``evohil sim asguard --tcp`` serves).  Measured:

* ``round_trip_ms``: TRIAL_START with no gait -> the board's NO_GAIT
  TRIAL_RESULT, one frame each way (the board answers from its receive
  thread; no physics);
* ``trial_overhead_ms``: what the link adds to one trial, GAIT_PARAMS and
  TRIAL_START down and TRIAL_RESULT up: the round trip plus one more frame
  down, estimated as 1.5 round trips;
* ``physical_minimum_ms``: the same three frames' worst-case bits on the
  wire (``contract.frame_bits``, with bit stuffing) at the contract's bitrate;
* ``telemetry``: a 2 s trial paced at real time, the IMU_TELEMETRY frames
  the host received against the 250 Hz the contract promises, and the bus
  load of telemetry and heartbeat from the frame sizes.

    python bench/asguard_can_link.py --json out/asguard_can_link.json [--round-trips 300]
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import time
from pathlib import Path

import can

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, percentile, write_json  # noqa: E402

from protocols.asguard import contract  # noqa: E402
from protocols.asguard.contract import TrialResult, TrialStatus  # noqa: E402
from sim_fallback.asguard.board import BoardEmulator, BoardSettings  # noqa: E402
from sim_fallback.asguard.slcan_device import SlcanDevice  # noqa: E402

GAIT = [1.0, 1.0, 0.0, 0.5, 0.25, 0.5, 0.75]
TRIAL_FRAMES = 3  # GAIT_PARAMS, TRIAL_START, TRIAL_RESULT


@contextlib.contextmanager
def link(kind: str, realtime_factor: float = 0.0):
    """(host bus, board) for one kind of link."""
    settings = BoardSettings(realtime_factor=realtime_factor)
    if kind == "virtual":
        with can.Bus(interface="virtual", channel="bench-link") as board_side, BoardEmulator(board_side, settings).start(), \
                can.Bus(interface="virtual", channel="bench-link") as host:
            yield host
        return
    device = SlcanDevice.open_pty() if kind == "slcan-pty" else SlcanDevice.open_tcp(0)
    with device, BoardEmulator(device, settings).start(), \
            can.Bus(interface="slcan", channel=device.channel, bitrate=contract.BITRATE, sleep_after_open=0) as host:
        yield host


def wait_for_result(host: can.BusABC, trial_id: int, timeout: float) -> TrialResult | None:
    deadline = time.perf_counter() + timeout
    while (left := deadline - time.perf_counter()) > 0:
        frame = host.recv(left)
        if frame is None:
            return None
        try:
            message = contract.decode(frame)
        except contract.ContractError:
            continue
        if isinstance(message, TrialResult) and message.trial_id == trial_id:
            return message
    return None


def round_trips(kind: str, count: int) -> list[float]:
    seconds = []
    with link(kind) as host:
        for trial_id in range(1, count + 1):
            started = time.perf_counter()
            host.send(contract.encode_trial_start(trial_id, 1.0, contract.FitnessMode.DISTANCE, 12.0))
            result = wait_for_result(host, trial_id, 2.0)
            if result is None or result.status != TrialStatus.NO_GAIT:
                raise RuntimeError(f"{kind}: no NO_GAIT answer to trial {trial_id}")
            seconds.append(time.perf_counter() - started)
    return seconds


def telemetry_rate(kind: str, seconds: float) -> dict:
    """A trial paced at real time: how many telemetry frames arrive, and how regularly."""
    with link(kind, realtime_factor=1.0) as host:
        host.send(contract.encode_gait(GAIT))
        host.send(contract.encode_trial_start(99, seconds, contract.FitnessMode.DISTANCE, 4.0))
        telemetry, statuses = 0, 0
        deadline = time.perf_counter() + seconds + 5
        while time.perf_counter() < deadline:
            frame = host.recv(0.5)
            if frame is None:
                continue
            message = contract.decode(frame)
            if isinstance(message, contract.ImuTelemetry):
                telemetry += 1
            elif isinstance(message, contract.BoardStatus):
                statuses += 1
            elif isinstance(message, TrialResult) and message.trial_id == 99:
                break
    expected = round(seconds * contract.TELEMETRY_RATE_HZ)
    return {"expected_frames": expected, "received_frames": telemetry, "received_share": round(telemetry / expected, 4)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--round-trips", type=int, default=300)
    parser.add_argument("--telemetry-seconds", type=float, default=2.0)
    args = parser.parse_args()

    frame_s = contract.frame_bits(8) / contract.BITRATE
    physical_ms = 1000 * TRIAL_FRAMES * frame_s
    links = {}
    for kind in ("virtual", "slcan-pty", "slcan-tcp"):
        trips = round_trips(kind, args.round_trips)
        median_ms = 1000 * statistics.median(trips)
        links[kind] = {
            "round_trip_ms": {"median": round(median_ms, 3), "p90": round(1000 * percentile(trips, 0.9), 3), "p99": round(1000 * percentile(trips, 0.99), 3)},
            "trial_overhead_ms": round(1.5 * median_ms, 3),
            "overhead_over_physical_minimum": round(1.5 * median_ms / physical_ms, 2),
            "telemetry": telemetry_rate(kind, args.telemetry_seconds),
        }
        print(f"{kind:10s} round trip {median_ms:.3f} ms (p99 {links[kind]['round_trip_ms']['p99']} ms), "
              f"~{1.5 * median_ms:.2f} ms a trial vs {physical_ms:.2f} ms on the wire; telemetry {links[kind]['telemetry']['received_share']:.1%}")
    figures = {
        "benchmark": "asguard_can_link",
        "command": "python bench/asguard_can_link.py " + " ".join(sys.argv[1:]),
        "machine": machine(),
        "bitrate": contract.BITRATE,
        "frame_bits_dlc8": contract.frame_bits(8),
        "physical_minimum_ms": round(physical_ms, 3),
        "trial_frames": TRIAL_FRAMES,
        "bus_load": {"telemetry": round(contract.bus_load(contract.TELEMETRY_RATE_HZ), 4),
                     "heartbeat": round(contract.bus_load(contract.STATUS_RATE_HZ), 4)},
        "links": links,
    }
    write_json(args.json, figures)


if __name__ == "__main__":
    main()
