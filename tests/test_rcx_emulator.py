"""The RCX emulator (sim_fallback/rcx): the stock nqc binary talks to it over
its pty, it runs nqc-compiled bytecode on the maze robot, and its faults are
the ones asked for."""

from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from robot_kinds.rcx_wallfollower import TouchReadings, classify, controller_table
from sim_fallback.maze import HAND_DESIGNED_GENOME, MazeWorld, run_controller, simulate_trial, trial_conditions
from sim_fallback.maze import robot as rb
from sim_fallback.maze.physics import MazeRobot
from sim_fallback.rcx import ByteFaults, RcxEmulator, ResetPlan, wiring
from sim_fallback.rcx import protocol as p
from sim_fallback.rcx.programs import VAR_DONE, VAR_ROTATION, wall_follower_nqc

NQC = shutil.which("nqc")
ROOT = Path(__file__).resolve().parents[1]
needs_nqc = pytest.mark.skipif(NQC is None, reason="nqc is not installed")

COUNTER_PROGRAM = """
int counter, after_wait, called, looped, rotation, done, q, r, s, a, big;
sub bump() { called = called + 1; }
task helper() { big = 1234; }
task main() {
  SetSensor(SENSOR_3, SENSOR_ROTATION);
  ClearSensor(SENSOR_3);
  ClearTimer(0);
  repeat (5) { looped += 2; }
  repeat (2) { repeat (3) { looped += 100; } }
  bump(); bump();
  q = -7; q /= 2;            // -3: truncates towards zero
  r = 300; r *= 300;         // 90000 wraps to 24464
  s = -9; s = abs(s); a = sign(q);
  start helper;
  Wait(50);
  after_wait = Timer(0);
  OnFwd(OUT_A + OUT_C);
  while (Timer(0) < 25) { counter++; Wait(1); }
  Off(OUT_A + OUT_C);
  rotation = SENSOR_3;
  done = 1;
}
"""
V_COUNTER, V_AFTER_WAIT, V_CALLED, V_LOOPED, V_ROTATION, V_DONE, V_Q, V_R, V_S, V_A, V_BIG = range(11)


def s16(lo: int, hi: int) -> int:
    v = lo | hi << 8
    return v - 0x10000 if v & 0x8000 else v


class PtyClient:
    """The PC side of a pty: nqc, and a tiny byte-level client for polling."""

    def __init__(self, path: str) -> None:
        self.path = path
        self._last_op: int | None = None

    def nqc(self, *args: str, timeout: float = 20.0) -> subprocess.CompletedProcess:
        return subprocess.run([NQC, "-TRCX", f"-S{self.path}", *args], capture_output=True, text=True, timeout=timeout)

    def nqc_get(self, source: int, arg: int) -> int:
        result = self.nqc("-raw", f"12{source:02x}{arg:02x}")
        assert result.returncode == 0, result.stderr
        lo, hi = bytes.fromhex(result.stdout.split("\n")[0].replace(" ", ""))
        return s16(lo, hi)

    def request(self, op: int, data: bytes = b"", echo: bool = True, timeout: float = 5.0) -> bytes | None:
        """Send one request on the pty's PC side, return the reply's data."""
        if op == self._last_op:
            op ^= p.TOGGLE_BIT
        self._last_op = op
        packet = p.frame(op, data)
        fd = os.open(self.path, os.O_RDWR | os.O_NOCTTY)
        try:
            os.set_blocking(fd, False)
            try:
                while os.read(fd, 256):  # drain what earlier clients left unread
                    pass
            except BlockingIOError:
                pass
            os.write(fd, packet)
            expected = (len(packet) if echo else 0) + len(p.frame(0, bytes(REPLY_LENGTH.get(op & 0xF7, 0))))
            got = b""
            deadline = time.monotonic() + timeout
            while len(got) < expected and time.monotonic() < deadline:
                try:
                    got += os.read(fd, 256)
                except BlockingIOError:
                    time.sleep(0.001)
        finally:
            os.close(fd)
        reply = got[len(packet) :] if echo else got
        if len(reply) < 5:
            return None
        body = reply[3:]
        return bytes(body[i] for i in range(2, len(body) - 2, 2))

    def get(self, source: int, arg: int) -> int:
        data = self.request(p.GET_VALUE, bytes((source, arg)))
        assert data is not None
        return s16(data[0], data[1])



class Running(PtyClient):
    """An emulator served from a thread of this process."""

    def __init__(self, emulator: RcxEmulator) -> None:
        self.emulator = emulator
        super().__init__(emulator.open_pty())
        self.stop = threading.Event()
        self.thread = threading.Thread(target=emulator.serve, args=(self.stop,), daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=5)
        self.emulator.close()


REPLY_LENGTH = {p.GET_VALUE: 2, p.BATTERY: 2}


@pytest.fixture
def brick_on(request):
    started: list[Running] = []

    def start(world: MazeWorld, maze_seed: int = 0, **kwargs) -> Running:
        running = Running(RcxEmulator.for_maze(maze_seed, world=world, **kwargs))
        started.append(running)
        return running

    yield start
    for running in started:
        running.close()


def wait_for(predicate, timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


# -- the stock nqc talks to the emulator ---------------------------------------


@needs_nqc
def test_nqc_raw_set_variable_then_get_value_reads_it_back(brick_on, open_field):
    rcx = brick_on(open_field)
    assert rcx.nqc("-raw", "1403020500").returncode == 0  # var 3 = 5
    assert rcx.nqc("-raw", "1404020bff").returncode == 0  # var 4 = -245
    assert rcx.nqc_get(0, 3) == 5
    assert rcx.nqc_get(0, 4) == -245
    assert rcx.emulator.brick.variables[3] == 5


@needs_nqc
def test_nqc_msg_sets_the_message_without_a_reply(brick_on, open_field):
    rcx = brick_on(open_field)
    assert rcx.nqc("-msg", "5").returncode == 0
    wait_for(lambda: rcx.emulator.brick.message == 5)  # nqc may return before the brick has read the bytes
    assert rcx.nqc_get(15, 0) == 5


@needs_nqc
def test_nqc_downloads_and_runs_a_program_that_counts_waits_calls_loops_and_drives(brick_on, open_field, tmp_path):
    rcx = brick_on(open_field)
    source = tmp_path / "prog.nqc"
    source.write_text(COUNTER_PROGRAM)
    download = rcx.nqc("-d", str(source))
    assert download.returncode == 0 and "complete" in download.stderr, download.stdout + download.stderr
    start_pose = rcx.emulator.robot.pose
    assert rcx.nqc("-run").returncode == 0
    wait_for(lambda: rcx.emulator.brick.variables[V_DONE] == 1)
    assert rcx.nqc_get(0, V_AFTER_WAIT) == 5  # Wait(50) = 0.5 s = 5 timer ticks
    assert rcx.nqc_get(0, V_COUNTER) == 200  # Wait(1) per pass from timer 5 to 25: 2 s
    assert rcx.nqc_get(0, V_CALLED) == 2
    assert rcx.nqc_get(0, V_LOOPED) == 10 + 600
    assert (rcx.nqc_get(0, V_Q), rcx.nqc_get(0, V_R), rcx.nqc_get(0, V_S), rcx.nqc_get(0, V_A)) == (-3, 24464, 9, -1)
    assert rcx.nqc_get(0, V_BIG) == 1234  # the started task ran
    # 2 s at 11.8 cm/s (motor gains +-2 %) in the open field: ~40 counts of 5.9 mm
    assert 38 <= rcx.nqc_get(0, V_ROTATION) <= 42
    assert rcx.nqc_get(9, 2) == rcx.nqc_get(0, V_ROTATION)  # the sensor itself, read by GetValue
    assert rcx.emulator.robot.pose != start_pose
    assert rcx.emulator.brick.faults == []


@needs_nqc
def test_downloaded_wall_follower_reproduces_the_maze_simulators_rotation_count(brick_on, maze, tmp_path):
    source = tmp_path / "wf.nqc"
    source.write_text(wall_follower_nqc(HAND_DESIGNED_GENOME))
    seed = 2
    rcx = brick_on(maze, maze_seed=seed)
    assert rcx.nqc("-d", str(source)).returncode == 0
    started = time.monotonic()
    assert rcx.nqc("-run").returncode == 0
    wait_for(lambda: rcx.emulator.brick.variables[VAR_DONE] == 1)
    assert time.monotonic() - started < 50  # 50 s of virtual time, faster than real time (speed is in bench/)
    assert rcx.nqc_get(0, VAR_ROTATION) == simulate_trial(HAND_DESIGNED_GENOME, seed, world=maze).rotation_count


@pytest.fixture
def cli_emulator():
    """``python -m sim_fallback.rcx`` in its own process (as the daemon meets it)."""
    procs: list[subprocess.Popen] = []

    def start(*args: str) -> tuple[subprocess.Popen, PtyClient]:
        proc = subprocess.Popen(
            [sys.executable, "-m", "sim_fallback.rcx", *args], cwd=ROOT, stdout=subprocess.PIPE, text=True
        )
        procs.append(proc)
        return proc, PtyClient(proc.stdout.readline().strip())

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@needs_nqc
def test_polling_over_the_pty_sees_a_running_programs_progress_and_beats_real_time(cli_emulator, tmp_path):
    source = tmp_path / "count.nqc"
    source.write_text("int n; task main() { OnFwd(OUT_A + OUT_C); while (n < 5000) { n++; Wait(1); } Off(OUT_A + OUT_C); }")
    _, rcx = cli_emulator("--maze-seed", "1")
    assert rcx.nqc("-d", str(source)).returncode == 0
    started = time.monotonic()
    assert rcx.request(p.START_TASK, b"\x00") == b""
    seen = [rcx.get(0, 0)]
    while seen[-1] < 5000:
        seen.append(rcx.get(0, 0))
    wall = time.monotonic() - started
    assert seen == sorted(seen)
    assert len(set(seen)) >= 5  # intermediate values, not just "not started / done"
    assert wall < 50  # 50 s of virtual time beat real time (how much faster is measured in bench/rcx_emulator.py)


@needs_nqc
def test_nqc_datalog_upload_does_not_fail(brick_on, open_field, tmp_path):
    source = tmp_path / "log.nqc"
    source.write_text("int a; task main() { CreateDatalog(5); a = 7; AddToDatalog(a); AddToDatalog(Timer(0)); }")
    rcx = brick_on(open_field)
    assert rcx.nqc("-d", str(source)).returncode == 0
    assert rcx.nqc("-run").returncode == 0
    wait_for(lambda: not rcx.emulator.brick.running)
    upload = rcx.nqc("-datalog")
    assert upload.returncode == 0, upload.stderr
    assert "7" in upload.stdout + upload.stderr


# -- protocol details --------------------------------------------------------


def test_echo_precedes_the_reply_and_can_be_switched_off(open_field):
    for echo in (True, False):
        emulator = RcxEmulator.for_maze(0, world=open_field, echo=echo)
        packet = p.frame(p.ALIVE)
        out = emulator.receive(packet)
        reply = p.frame(p.reply_opcode(p.ALIVE))
        assert out == (packet + reply if echo else reply)


def test_a_repeated_opcode_byte_is_acknowledged_but_not_executed(open_field):
    emulator = RcxEmulator.for_maze(0, world=open_field, echo=False)
    brick = emulator.brick
    emulator.receive(p.frame(0x14, bytes((1, 2, 5, 0))))
    again = emulator.receive(p.frame(0x14, bytes((1, 2, 9, 0))))  # same opcode byte: a retry
    assert brick.variables[1] == 5
    assert again == p.frame(0xEB)
    emulator.receive(p.frame(0x1C, bytes((1, 2, 9, 0))))  # toggled: a new command
    assert brick.variables[1] == 9


def test_every_direct_command_the_reader_accepts_is_answered(open_field):
    emulator = RcxEmulator.for_maze(0, world=open_field, echo=False)
    for command, length in p.DATA_LENGTH.items():
        # All-zero arguments are valid for each (variable 0, task 0, an empty block ...).
        data = bytes(length + (1 if command == p.TRANSFER else 0))
        reply = emulator.receive(p.frame(command, data))
        assert reply[len(p.HEADER) : len(p.HEADER) + 2] == bytes((p.reply_opcode(command), command)), hex(command)


def test_a_broken_complement_or_checksum_gets_no_reply(open_field):
    emulator = RcxEmulator.for_maze(0, world=open_field, echo=False)
    good = bytearray(p.frame(0x14, bytes((1, 2, 5, 0))))
    bad_pair = bytes(good[:6]) + b"\x00" + bytes(good[7:])
    bad_sum = bytes(good[:-2]) + bytes((good[-2] ^ 1, good[-1] ^ 1))
    assert emulator.receive(bad_pair) == b"" and emulator.receive(bad_sum) == b""
    assert emulator.brick.variables[1] == 0
    assert emulator.receive(bytes(good)) == p.frame(0xEB)  # without a header it still syncs


def test_unknown_opcode_stops_the_task_with_a_recorded_fault(open_field):
    emulator = RcxEmulator.for_maze(0, world=open_field)
    brick = emulator.brick
    brick.program.tasks[0] = bytes((0x14, 0x00, 0x02, 0x07, 0x00, 0x01, 0x14, 0x01, 0x02, 0x07, 0x00))
    brick.start_task(0)
    emulator.run_ticks(3)
    assert brick.variables[:2] == [7, 0]  # ran up to the bad byte, not past it
    assert not brick.running
    (fault,) = brick.faults
    assert (fault.task, fault.pc, fault.opcode) == (0, 5, 0x01)
    assert "unknown opcode 0x01" in fault.reason


def test_download_rejects_bad_block_checksums_and_missing_begin(open_field):
    emulator = RcxEmulator.for_maze(0, world=open_field, echo=False)

    def transfer(seq: int, block: bytes, cks: int | None = None, op: int = 0x45) -> int:
        data = bytes((seq & 0xFF, seq >> 8, len(block), 0)) + block + bytes(((sum(block) if cks is None else cks) & 0xFF,))
        return emulator.receive(p.frame(op, data))[-4]

    assert transfer(1, b"\x14\x00\x02\x01\x00") == 6  # no begin
    assert emulator.receive(p.frame(0x25, bytes((0, 0, 0, 5, 0))))[-4] == 0
    assert transfer(0, b"\x14\x00\x02\x01\x00", cks=0x00, op=0x4D) == 3
    assert transfer(0, b"\x14\x00\x02\x01\x00") == 0
    assert emulator.brick.program.tasks[0] == b"\x14\x00\x02\x01\x00"
    assert emulator.receive(p.frame(0x2D, bytes((0, 12, 0, 5, 0))))[-4] == 2  # task 12: bad index


# -- faults --------------------------------------------------------------------


def test_byte_faults_drop_and_corrupt_at_about_the_configured_rate():
    faults = ByteFaults(drop_rate=0.05, corrupt_rate=0.10, seed=1)
    data = bytes(random.Random(2).randrange(256) for _ in range(20000))
    out = faults.apply(data)
    assert faults.stats.dropped == len(data) - len(out)
    assert 0.04 < faults.stats.dropped / len(data) < 0.06
    assert 0.08 < faults.stats.corrupted / len(data) < 0.12  # of the bytes not dropped: ~9.5 %
    again = ByteFaults(drop_rate=0.05, corrupt_rate=0.10, seed=1).apply(data)
    assert again == out  # seeded


def test_corrupted_requests_go_unanswered_and_retries_get_through(open_field):
    emulator = RcxEmulator.for_maze(0, world=open_field, echo=False, faults=ByteFaults(corrupt_rate=0.05, seed=3))
    answered = 0
    for i in range(200):
        op = 0x14 if i % 2 == 0 else 0x1C
        reply = emulator.receive(p.frame(op, bytes((2, 2, i & 0xFF, 0))))
        answered += reply == p.frame(op ^ 0xFF)
    # request 17 + reply 9 bytes all intact: 0.95 ** 26 = 26 % of 200
    assert 30 < answered < 85


def test_reset_mid_trial_clears_running_state_and_keeps_the_program(open_field):
    emulator = RcxEmulator.for_maze(0, world=open_field, reset=ResetPlan(after_s=1.0))
    brick = emulator.brick
    brick.program.tasks[0] = bytes((0x24, 0x00, 0x02, 0x01, 0x00, 0x43, 0x02, 0x01, 0x00, 0x27, 0x8A))  # n++; Wait(1); loop
    brick.set_outputs(0x80 | 0x05)
    brick.start_task(0)
    emulator.run_ticks(99)
    assert brick.running and brick.variables[0] == 99
    emulator.run_ticks(2)
    assert brick.resets == 1 and not brick.running
    assert brick.variables[0] == 0 and all(o.mode == 0 for o in brick.outputs)
    assert 0 in brick.program.tasks  # program memory survives
    wiped = RcxEmulator.for_maze(0, world=open_field)
    wiped.brick.program.tasks[0] = b"\x50"
    wiped.reset_now(keep_programs=False)
    assert wiped.brick.program.tasks == {}


# -- coupling to the maze -------------------------------------------------------


def test_maze_robot_stepped_by_a_controller_reproduces_the_plain_simulator(maze):
    rng = random.Random(7)
    for i, genome in enumerate([HAND_DESIGNED_GENOME] + ["".join(rng.choice("01") for _ in range(64)) for _ in range(2)]):
        table = controller_table(genome)
        pose, gains = trial_conditions(maze, 300 + i)
        robot = MazeRobot(maze, pose, gains)
        tl = tr = 0
        dl = dr = rb.FWD
        for _ in range(1500):
            if tl == 0 or tr == 0:
                row = table[classify(robot.touch())]
                if tl == 0:
                    dl, tl = rb.DRIVE_CODE[row.left.direction], max(1, row.left.delay_ms // 10)
                if tr == 0:
                    dr, tr = rb.DRIVE_CODE[row.right.direction], max(1, row.right.delay_ms // 10)
            robot.step(dl, dr)
            tl, tr = tl - 1, tr - 1
        for engine in ("python", "compiled"):
            plain = run_controller(maze, table, pose, 15.0, gains, shortcuts=False, engine=engine)
            assert robot.rotation_count() == plain.rotation_count
            assert robot.pose == plain.end_pose


def test_touch_inputs_read_the_published_resistor_levels():
    assert wiring.touch_raw(TouchReadings(), wiring.LEFT_TOUCH_INPUT) == 805
    singles = [TouchReadings(left_antenna_out=True), TouchReadings(left_antenna_in=True), TouchReadings(bumper_left=True)]
    assert [wiring.touch_raw(t, wiring.LEFT_TOUCH_INPUT) for t in singles] == [750, 733, 707]
    assert wiring.touch_raw(TouchReadings(bumper_right=True, right_antenna_out=True), wiring.RIGHT_TOUCH_INPUT) == 573
    assert wiring.touch_raw(TouchReadings(bumper_right=True), wiring.LEFT_TOUCH_INPUT) == 805
    assert wiring.divider_raw(37) == 805  # none pressed: 10k + 12k + 15k against the 10k pull-up


BRIDGE = ROOT / "firmware" / "rcx" / "bridge.nqc"


@pytest.mark.skipif(not BRIDGE.exists(), reason="no bridge firmware yet")
def test_wiring_agrees_with_the_bridge_firmware():
    import re

    defines = dict(re.findall(r"#define\s+(\w+)\s+(\d+)", BRIDGE.read_text()))
    bit_of = {"out": int(defines["SWITCH_ANTENNA_OUT"]), "in": int(defines["SWITCH_ANTENNA_IN"]), "bumper": int(defines["SWITCH_BUMPER"])}
    for pressed, level in wiring.RAW_LEVELS.items():
        pattern = 0
        for r in pressed:
            name = wiring.SWITCHES[wiring.LEFT_TOUCH_INPUT][wiring.RESISTORS_KOHM.index(r)]
            pattern |= bit_of["bumper" if "bumper" in name else name.rsplit("_", 1)[1]]
        assert int(defines[f"RAW_LEVEL_{pattern}"]) == level
        assert int(defines[f"RESISTOR_OHMS_{bit_of['bumper']}"]) == 1000 * wiring.RESISTORS_KOHM[2]


def test_rotation_count_is_one_per_5_9_mm_of_tail_wheel():
    assert wiring.rotation_count(0.59 * 16) == wiring.ROTATION_COUNTS_PER_REVOLUTION
    assert wiring.rotation_count(-0.6) == -2  # floor, as the maze simulator counts


# -- command line ----------------------------------------------------------------


def test_cli_prints_the_pty_first_and_serves_until_sigterm(cli_emulator):
    proc, rcx = cli_emulator("--maze-seed", "3", "--no-echo")
    assert rcx.path.startswith("/dev/")
    assert rcx.request(p.BATTERY, echo=False) == bytes((8400 & 0xFF, 8400 >> 8))  # no echo: reply only
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 0
