"""Speed of the RCX emulator (sim_fallback/rcx) as a multiple of real time.

    python bench/rcx_emulator.py --json OUT.json [--trials N] [--seed S]

Downloads an nqc-compiled wall follower (sim_fallback/rcx/programs.py: the
hand-designed genome, 50 s of 10 ms ticks) with the stock nqc, then

* end to end: the emulator runs as ``python -m sim_fallback.rcx`` in its own
  process; the clock runs from ``nqc -run`` until a GetValue poll (nqc -raw)
  sees the done flag, so it includes the polling on the pty;
* in process: the same bytecode run by ``RcxEmulator.run_ticks`` with no pty.

``realtime_multiple`` is the end-to-end figure: virtual seconds / wall seconds.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import machine, write_json  # noqa: E402

from sim_fallback.maze import HAND_DESIGNED_GENOME, default_maze, simulate_trial  # noqa: E402
from sim_fallback.rcx import RcxEmulator  # noqa: E402
from sim_fallback.rcx.programs import VAR_DONE, VAR_ROTATION, wall_follower_nqc  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
VIRTUAL_SECONDS = 50.0


def nqc(port: str, *args: str) -> str:
    result = subprocess.run(["nqc", "-TRCX", f"-S{port}", *args], capture_output=True, text=True, timeout=30)
    if result.returncode != 0:
        raise RuntimeError(f"nqc {' '.join(args)} failed: {result.stderr.strip()}")
    return result.stdout


def get_variable(port: str, var: int) -> int:
    lo, hi = bytes.fromhex(nqc(port, "-raw", f"1200{var:02x}").split("\n")[0].replace(" ", ""))
    v = lo | hi << 8
    return v - 0x10000 if v & 0x8000 else v


def end_to_end(source: Path, seed: int) -> tuple[float, int, int]:
    """(wall seconds from -run to done seen, rotation count, polls)."""
    proc = subprocess.Popen([sys.executable, "-m", "sim_fallback.rcx", "--maze-seed", str(seed)], cwd=ROOT,
                            stdout=subprocess.PIPE, text=True)
    try:
        port = proc.stdout.readline().strip()
        nqc(port, "-d", str(source))
        start = time.perf_counter()
        nqc(port, "-run")
        polls = 0
        while get_variable(port, VAR_DONE) != 1:
            polls += 1
        wall = time.perf_counter() - start
        return wall, get_variable(port, VAR_ROTATION), polls
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def in_process(source: Path, seed: int, world) -> tuple[float, int, int]:
    """(wall seconds of the 50 s program with no pty, rotation count, instructions)."""
    emulator = RcxEmulator.for_maze(seed, world=world)
    port = emulator.open_pty()
    stop = threading.Event()
    server = threading.Thread(target=emulator.serve, args=(stop,), daemon=True)
    server.start()
    nqc(port, "-d", str(source))
    stop.set()
    server.join()
    emulator.close()
    brick = emulator.brick
    brick.start_task(0)
    start = time.perf_counter()
    while brick.running:
        emulator.run_ticks(100)
    return time.perf_counter() - start, brick.variables[VAR_ROTATION], brick.instructions


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, default=None, help="where to write the figures")
    parser.add_argument("--trials", type=int, default=3)
    parser.add_argument("--seed", type=int, default=2, help="maze seed (start pose)")
    args = parser.parse_args(argv)
    world = default_maze()
    expected = simulate_trial(HAND_DESIGNED_GENOME, args.seed, world=world).rotation_count
    with tempfile.TemporaryDirectory() as tmp:
        source = Path(tmp) / "wall_follower.nqc"
        source.write_text(wall_follower_nqc(HAND_DESIGNED_GENOME))
        e2e = [end_to_end(source, args.seed) for _ in range(args.trials)]
        local = [in_process(source, args.seed, world) for _ in range(args.trials)]
    wall = statistics.median(w for w, _, _ in e2e)
    local_wall = statistics.median(w for w, _, _ in local)
    figures = {
        "program": "sim_fallback.rcx.programs.wall_follower_nqc(HAND_DESIGNED_GENOME), 5000 ticks",
        "virtual_seconds": VIRTUAL_SECONDS,
        "wall_seconds": round(wall, 4),
        "realtime_multiple": round(VIRTUAL_SECONDS / wall, 1),
        "polls_during_trial_median": statistics.median(p for _, _, p in e2e),
        "in_process_wall_seconds": round(local_wall, 4),
        "in_process_realtime_multiple": round(VIRTUAL_SECONDS / local_wall, 1),
        "instructions_per_trial": local[0][2],
        "rotation_counts": sorted({r for _, r, _ in e2e} | {r for _, r, _ in local}),
        "maze_simulator_rotation_count": expected,
        "trials": args.trials,
        "maze_seed": args.seed,
        "machine": machine(),
    }
    write_json(str(args.json) if args.json else None, figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
