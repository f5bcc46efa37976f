"""Per-trial IR link overhead of the rcx backend against the link's physical minimum.

Overhead = writing the genome, duration, tag and start command, plus the
final poll that reads the result (done, status, tag, rotation count).  The
backend records the bytes and wall time of both phases with every result;
this benchmark runs trials on the RCX emulator's pty (which has no baud
rate) and converts the bytes actually exchanged into 2400-baud wire time,
next to the physical minimum of the same exchange:

    11 SetVariable (8 genome states, duration, tag, start) + 4 GetValue,
    each request and reply framed as the link frames them, 11 bits a byte.
    The backend adds one confirmation read of "done" after the rotation,
    so its expected ratio to the minimum is (15 + 1) / 15 exchanges' bytes.

The serial tower's echo costs no wire time (the tower hears its own IR as it
sends), so it is left out of the wire time.

    python bench/rcx_link.py --json out/rcx_link.json [--trials 10]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, write_json  # noqa: E402

from robot_clients.backend import TrialSpec  # noqa: E402
from robot_clients.backends.rcx import RcxBackend, compile_bridge  # noqa: E402
from robot_clients.rcx.link import BYTE_SECONDS, encode_packet  # noqa: E402
from sim_fallback.maze import HAND_DESIGNED_GENOME  # noqa: E402

GENOME_STATES = 8
SET_VARIABLES = GENOME_STATES + 3  # genome, duration, tag, start command
GET_VALUES = 4  # done, status, tag, rotation
# The backend reads done once more after the rotation: a brick that reset
# between the reads would otherwise hand over a rotation of 0.
CONFIRMATION_READS = 1


def exchange_bytes(request: bytes, reply: bytes) -> int:
    return len(encode_packet(request)) + len(encode_packet(reply))


def physical_minimum() -> dict:
    set_variable = exchange_bytes(bytes([0x14, 0, 2, 0, 0]), bytes([0xEB]))
    get_value = exchange_bytes(bytes([0x12, 0, 0]), bytes([0xED, 0, 0]))
    total = SET_VARIABLES * set_variable + GET_VALUES * get_value
    return {
        "set_variable_bytes": set_variable,
        "get_value_bytes": get_value,
        "bytes": total,
        "seconds_at_2400_baud": round(total * BYTE_SECONDS, 4),
        "with_confirmation_read_bytes": total + CONFIRMATION_READS * get_value,
    }


def measure(echo: bool, trials: int, bridge: Path) -> dict:
    options = ["--preload", str(bridge), "--maze-seed", "2"] + ([] if echo else ["--no-echo"])
    emulator = subprocess.Popen([sys.executable, "-m", "evohil", "sim", "rcx", *options], stdout=subprocess.PIPE, text=True)
    try:
        pty = emulator.stdout.readline().strip()
        backend = RcxBackend(port=pty, poll_seconds=0.01, echo="on" if echo else "off")
        backend.connect()
        phases = []
        for n in range(trials):
            spec = TrialSpec(n, n, "rcx-wallfollower", HAND_DESIGNED_GENOME, 1.0, 0)
            phases.append(backend.run_trial(spec, lambda *_: None, threading.Event()).raw["overhead"])
        backend.close()
    finally:
        emulator.terminate()
        emulator.wait(timeout=10)

    def wire_bytes(phase: dict) -> int:
        received = phase["bytes_received"] - (phase["bytes_sent"] if echo else 0)
        return phase["bytes_sent"] + received

    per_trial_bytes = [wire_bytes(p["download_and_start"]) + wire_bytes(p["result_read"]) for p in phases]
    per_trial_seconds = [p["download_and_start"]["seconds"] + p["result_read"]["seconds"] for p in phases]
    median_bytes = statistics.median(per_trial_bytes)
    return {
        "echo": echo,
        "trials": trials,
        "measured_on_pty_ms_median": round(statistics.median(per_trial_seconds) * 1000, 3),
        "wire_bytes_median": median_bytes,
        "wire_seconds_at_2400_baud": round(median_bytes * BYTE_SECONDS, 4),
        "retries": sum(p["download_and_start"]["retries"] + p["result_read"]["retries"] for p in phases),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json")
    parser.add_argument("--trials", type=int, default=10)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        bridge = Path(tmp) / "bridge.rcx"
        bridge.write_bytes(compile_bridge())
        serial_tower = measure(echo=True, trials=args.trials, bridge=bridge)
        usb_tower = measure(echo=False, trials=args.trials, bridge=bridge)
    minimum = physical_minimum()
    for result in (serial_tower, usb_tower):
        result["wire_vs_minimum"] = round(result["wire_bytes_median"] / minimum["bytes"], 3)
    write_json(
        args.json,
        {
            "benchmark": "rcx_link",
            "overhead": "genome + duration + tag + start, and the final result poll",
            "physical_minimum": minimum,
            "serial_tower": serial_tower,
            "usb_tower": usb_tower,
            "machine": machine(),
        },
    )


if __name__ == "__main__":
    main()
