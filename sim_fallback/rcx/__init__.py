"""An emulated LEGO RCX 1.0 behind a serial IR tower, on a pseudo-terminal,
driving the simulated maze robot (sim_fallback.maze).

    from sim_fallback.rcx import RcxEmulator
    emulator = RcxEmulator.for_maze(maze_seed=3)   # robot placed as simulate_trial(g, 3)
    path = emulator.open_pty()                    # nqc -TRCX -S<path> ..., or the IR link layer
    emulator.serve(stop_event)

Layers, one module each: protocol.py (packet framing, the brick's parser),
direct.py (direct commands, toggle bit, downloads), brick.py (memory, clock,
tasks, the bytecode interpreter), devices.py (outputs, inputs, the maze body),
wiring.py (which switch and motor sits where: the single definition),
faults.py (byte faults, resets), server.py (the pty and virtual time),
cli.py (``evohil sim rcx`` / ``python -m sim_fallback.rcx``).
"""

from .brick import Brick, VmFault
from .devices import MazeBody
from .faults import ByteFaults, ResetPlan
from .server import RcxEmulator

__all__ = ["Brick", "ByteFaults", "MazeBody", "RcxEmulator", "ResetPlan", "VmFault"]
