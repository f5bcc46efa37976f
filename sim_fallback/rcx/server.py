"""The emulated brick behind a serial IR tower, served on a pseudo-terminal.

    emulator = RcxEmulator.for_maze(maze_seed=3)
    path = emulator.open_pty()          # "/dev/pts/N": give it to nqc -S or pyserial
    emulator.serve(stop_event)          # until stop_event is set (a thread, or cli.main)

Serial side.  Bytes the PC writes to the pty slave arrive at the master.  The
tower's echo is written straight back (``echo=False`` for a USB tower, which
does not echo), then the bytes, after fault injection, go to the packet
reader; each complete request is answered, the reply again passing the
faults.  The slave is put in raw mode; parity and baud rate do not exist on a
pty (protocol.py).  If the PC does not read, replies that do not fit into the
pty buffer are lost, as IR is.

Virtual time.  The brick's clock is ticks of 10 ms (brick.py) and advances in
one loop with the serial side, so the PC can poll while a program runs:

* while a task runs, time runs as fast as the CPU allows (``speed`` None,
  the default) or at ``speed`` times wall time if that is slower; the
  loop runs at most ``BURST_TICKS`` ticks (200 ms virtual) between looks at
  the pty, so a request waits about a millisecond of wall time and the PC's
  polls see the program's progress;
* while no task runs, time follows the wall clock (an idle brick's timers
  and a motor switched on by a direct command behave as in real time).

A 50 s trial therefore takes well under a second or two of wall time (see
bench/rcx_emulator.py); requests are answered between ticks, never in the
middle of one, so every reply is consistent with one tick's state.

Faults: ``ByteFaults`` on the IR path, and an optional ``ResetPlan``: one
reset ``after_s`` virtual seconds after the first task start.
"""

from __future__ import annotations

import errno
import logging
import os
import select
import threading
import time
import tty

from sim_fallback.maze import default_maze
from sim_fallback.maze.physics import MazeRobot
from sim_fallback.maze.world import MazeWorld

from . import brick as bk
from . import protocol as p
from .devices import MazeBody
from .direct import DirectCommands
from .faults import ByteFaults, ResetPlan

log = logging.getLogger(__name__)

BURST_TICKS = 20
IDLE_CATCH_UP_TICKS = 500  # an idle brick that fell further behind the wall clock just skips ahead


class RcxEmulator:
    def __init__(
        self,
        brick: bk.Brick,
        echo: bool = True,
        faults: ByteFaults | None = None,
        reset: ResetPlan | None = None,
        speed: float | None = None,
    ) -> None:
        self.brick = brick
        self.direct = DirectCommands(brick)
        self.echo = echo
        self.faults = faults if faults is not None else ByteFaults()
        self.reset_plan = reset
        self.speed = speed
        self.reader = p.PacketReader()
        self.master_fd: int | None = None
        self.slave_fd: int | None = None
        self.pty_path: str | None = None
        self.requests = 0
        self._first_start_tick: int | None = None
        self._reset_done = False
        self._lock = threading.Lock()

    @classmethod
    def for_maze(
        cls,
        maze_seed: int = 0,
        world: MazeWorld | None = None,
        instruction_us: int = bk.DEFAULT_INSTRUCTION_US,
        battery_mv: int = bk.DEFAULT_BATTERY_MV,
        **kwargs,
    ) -> "RcxEmulator":
        """A brick on the maze robot placed as ``simulate_trial(genome, maze_seed)`` places it."""
        robot = MazeRobot.for_trial(world if world is not None else default_maze(), maze_seed)
        return cls(bk.Brick(MazeBody(robot), instruction_us, battery_mv), **kwargs)

    @property
    def robot(self) -> MazeRobot:
        return self.brick.body.robot  # type: ignore[attr-defined]

    def place(self, pose: tuple[float, float, float]) -> tuple[float, float, float]:
        """The operator's hands (start-pose policy operator, a pose card's mark): the robot now stands at ``pose``
        (x cm, y cm, heading rad); ValueError, and the robot stays, if its body would be inside a wall or a can."""
        from sim_fallback.maze import check_start_pose

        robot = self.robot
        check_start_pose(robot.world, pose)
        with self._lock:  # not between two ticks of a control step
            robot.place(pose)
        return robot.pose

    # -- pty -----------------------------------------------------------------
    def open_pty(self) -> str:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self.master_fd, self.slave_fd = master, slave
        self.pty_path = os.ttyname(slave)
        return self.pty_path

    def close(self) -> None:
        for fd in (self.master_fd, self.slave_fd):
            if fd is not None:
                os.close(fd)
        self.master_fd = self.slave_fd = None

    # -- serial --------------------------------------------------------------
    def receive(self, data: bytes) -> bytes:
        """Everything the brick side writes back for ``data`` from the PC:
        the echo, then the replies.  Usable without a pty (tests)."""
        out = bytearray(data if self.echo else b"")
        with self._lock:
            for request in self.reader.feed(self.faults.apply(data)):
                self.requests += 1
                reply = self.direct.handle(request)
                if reply is not None:
                    out += self.faults.apply(p.frame(p.reply_opcode(request.opcode), reply))
        return bytes(out)

    def _service_pty(self, timeout: float) -> None:
        assert self.master_fd is not None
        ready, _, _ = select.select([self.master_fd], [], [], max(0.0, timeout))
        if not ready:
            return
        try:
            data = os.read(self.master_fd, 4096)
        except BlockingIOError:
            return
        except OSError as exc:  # EIO: nobody holds the slave (we always do, but be safe)
            if exc.errno == errno.EIO:
                time.sleep(0.01)
                return
            raise
        out = self.receive(data)
        if out:
            try:
                os.write(self.master_fd, out)
            except BlockingIOError:
                log.debug("pty buffer full: %d reply bytes lost", len(out))

    # -- time ----------------------------------------------------------------
    def run_ticks(self, n: int) -> None:
        """Advance the brick ``n`` ticks, applying the reset plan."""
        brick = self.brick
        with self._lock:
            for _ in range(n):
                if self._first_start_tick is None and brick.running:
                    self._first_start_tick = brick.tick
                plan = self.reset_plan
                if (
                    plan is not None
                    and not self._reset_done
                    and self._first_start_tick is not None
                    and brick.tick - self._first_start_tick >= round(plan.after_s * 100)
                ):
                    self.reset_now(plan.keep_programs)
                brick.run_tick()

    def reset_now(self, keep_programs: bool = True) -> None:
        self._reset_done = True
        self.brick.reset(keep_programs)
        self.direct.forget()
        self.reader = p.PacketReader()

    def serve(self, stop: threading.Event, max_wall_s: float | None = None) -> None:
        """Serve the pty and run the clock until ``stop`` is set."""
        if self.master_fd is None:
            self.open_pty()
        deadline = None if max_wall_s is None else time.monotonic() + max_wall_s
        anchor_wall, anchor_tick, anchor_rate = time.monotonic(), self.brick.tick, None
        while not stop.is_set():
            now = time.monotonic()
            if deadline is not None and now > deadline:
                break
            running = self.brick.running
            rate = (self.speed if self.speed else None) if running else 1.0
            if rate != anchor_rate:
                anchor_wall, anchor_tick, anchor_rate = now, self.brick.tick, rate
            if rate is None:
                self.run_ticks(BURST_TICKS)
                self._service_pty(0.0)
                continue
            due = anchor_tick + (now - anchor_wall) * rate * 100
            behind = int(due) - self.brick.tick
            if not running and behind > IDLE_CATCH_UP_TICKS:
                anchor_wall, anchor_tick = now, self.brick.tick
                behind = 0
            n = max(0, min(behind, BURST_TICKS))
            if n:
                self.run_ticks(n)
            wait = 0.0 if behind > n else (self.brick.tick + 1 - due) / (rate * 100)
            self._service_pty(min(wait, 0.01))
