"""The AsGuard board emulator (sim_fallback/asguard): the CAN contract's frames on a python-can
``virtual`` bus, the same board behind an emulated SLCAN adapter on a pty (python-can's own slcan
driver on the host side), and ``python -m sim_fallback.asguard --tcp 0`` as a process."""

from __future__ import annotations

import os
import re
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import can
import pytest

from protocols.asguard import contract
from protocols.asguard.contract import BoardState, BoardStatus, Fault, FitnessMode, ImuTelemetry, SimTruth, TrialResult, TrialStatus
from robot_kinds.asguard_gait import DISTANCE_OMEGA_MAX, MODES, TROT, Gait
from sim_fallback.asguard import RoverSettings, simulate_trial
from sim_fallback.asguard.board import BoardEmulator, BoardSettings, MotorFaultPlan, trial_seed
from sim_fallback.asguard.cli import board_settings, build_parser
from sim_fallback.asguard.slcan_device import ChannelMode, SlcanAdapter, SlcanDevice, SlcanError, StatusFlag, format_frame, parse_frame

ROOT = Path(__file__).resolve().parents[1]
TROT_C = (*MODES["c"], *TROT)  # continuous drive, diagonal pairs: walks forward steadily
DURATION_S = 1.2
TELEMETRY_FRAMES = round(DURATION_S * contract.TELEMETRY_RATE_HZ)


# -- the PC's side --------------------------------------------------------------------
@dataclass
class Heard:
    """Everything the PC heard until a trial's result (or the timeout)."""

    result: TrialResult | None = None
    telemetry: list[ImuTelemetry] = field(default_factory=list)
    statuses: list[BoardStatus] = field(default_factory=list)
    sim_truths: list[SimTruth] = field(default_factory=list)
    arrived: list[contract.Record] = field(default_factory=list)  # every decoded frame in order, the result last
    wall_s: float = 0.0


def start_trial(bus: can.BusABC, trial_id: int, params: tuple[float, ...] | None = TROT_C, duration_s: float = DURATION_S) -> None:
    if params is not None:
        bus.send(contract.encode_gait(params))
    bus.send(contract.encode_trial_start(trial_id, duration_s, FitnessMode.DISTANCE, DISTANCE_OMEGA_MAX))


def listen(bus: can.BusABC, trial_id: int | None, timeout: float, on_frame=None) -> Heard:
    """Decode frames until the TRIAL_RESULT of ``trial_id`` (None: just for ``timeout``)."""
    heard, started = Heard(), time.monotonic()
    while (left := started + timeout - time.monotonic()) > 0:
        frame = bus.recv(min(left, 0.05))
        if frame is None:
            continue
        message = contract.decode(frame)
        if on_frame is not None:
            on_frame(message)
        heard.arrived.append(message)
        if isinstance(message, BoardStatus):
            heard.statuses.append(message)
        elif isinstance(message, ImuTelemetry):
            heard.telemetry.append(message)
        elif isinstance(message, SimTruth):
            heard.sim_truths.append(message)
        elif isinstance(message, TrialResult) and message.trial_id == trial_id:
            heard.result = message
            break
    heard.wall_s = time.monotonic() - started
    return heard


def board_side_gait(params: tuple[float, ...]) -> Gait:
    """The gait as the board receives it: the parameters and omega_max after the wire's quantisation."""
    sent = contract.decode(contract.encode_gait(params))
    start = contract.decode(contract.encode_trial_start(1, DURATION_S, FitnessMode.DISTANCE, DISTANCE_OMEGA_MAX))
    return Gait(sent.params, start.omega_max)


def emulator_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith(("asguard board", "slcan "))]


@pytest.fixture(autouse=True)
def no_threads_left():
    yield
    deadline = time.monotonic() + 2.0
    while emulator_threads() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not emulator_threads(), "the emulator left threads running"


@pytest.fixture
def virtual_board():
    """Start a board on a fresh virtual channel; returns (pc_bus, board)."""
    opened: list = []

    def start(**settings) -> tuple[can.BusABC, BoardEmulator]:
        channel = f"asguard-{uuid.uuid4().hex}"
        board_bus = can.Bus(interface="virtual", channel=channel)
        pc_bus = can.Bus(interface="virtual", channel=channel)
        board = BoardEmulator(board_bus, BoardSettings(**settings)).start()
        opened.append((board, board_bus, pc_bus))
        return pc_bus, board

    yield start
    for board, board_bus, pc_bus in opened:
        board.close()
        board_bus.shutdown()
        pc_bus.shutdown()


@pytest.fixture(scope="module")
def expected_trial():
    """What simulate_trial says trial 11 of TROT_C does, on the board's seed for it."""
    return simulate_trial(board_side_gait(TROT_C), DURATION_S, seed=trial_seed(0, 11), record=True)


# -- the board on a virtual bus -----------------------------------------------------------
def test_a_trial_streams_heartbeats_and_telemetry_and_reports_what_simulate_trial_predicts(virtual_board, expected_trial):
    pc, _ = virtual_board(realtime_factor=3.0)  # 0.5 + 1.2 s simulated in 0.57 s wall: heartbeats fall in each state
    idle = listen(pc, None, 0.15).statuses[-1]
    start_trial(pc, 11)
    heard = listen(pc, 11, timeout=5.0)

    assert heard.result is not None and heard.result.status == TrialStatus.OK
    assert heard.result.distance_m == pytest.approx(expected_trial.distance_m, abs=0.001 + 1e-9)  # one 0.002 m step
    assert heard.result.vertical_deviation_mm == pytest.approx(expected_trial.imu_deviation_mm, abs=0.005 + 1e-9)
    assert expected_trial.distance_m > 0.5  # it really walked
    assert heard.wall_s >= 0.9 * (0.5 + DURATION_S) / 3.0  # paced, landing included, not as fast as the CPU

    assert [t.sample_index for t in heard.telemetry] == list(range(TELEMETRY_FRAMES))
    assert {t.trial_id_low for t in heard.telemetry} == {11}
    # The signal clips at -131.072 / +131.068 m/s^2 as an ADC would, in 0.004 m/s^2 steps.
    expected_accelerations = [min(max(a, -131.072), 131.068) for _, a, _ in expected_trial.telemetry]
    assert [t.vertical_acceleration for t in heard.telemetry] == pytest.approx(expected_accelerations, abs=0.002 + 1e-9)

    assert BoardState.POSITIONING in {s.state for s in heard.statuses}
    running = [s for s in heard.statuses if s.state == BoardState.RUNNING]
    assert running and all(s.trial_id_low == 11 for s in running)
    assert 0 < running[-1].elapsed_ms <= DURATION_S * 1000
    assert running[-1].battery_v < idle.battery_v  # the motors' load
    after = listen(pc, None, 0.15).statuses[-1]
    assert after.state == BoardState.DONE and after.trial_id_low == 11 and after.faults == Fault.NONE
    assert after.battery_v < idle.battery_v  # a trial's worth of sag


def test_the_simulators_ground_truth_arrives_just_before_the_result_as_simulate_trial_has_it(virtual_board, expected_trial):
    pc, _ = virtual_board()
    start_trial(pc, 11)
    heard = listen(pc, 11, timeout=5.0)

    assert heard.result is not None and heard.result.status == TrialStatus.OK
    (truth,) = heard.sim_truths
    assert truth.trial_id == 11
    between = heard.arrived[heard.arrived.index(truth) + 1 : -1]
    assert heard.arrived[-1] is heard.result and all(isinstance(m, BoardStatus) for m in between)  # only heartbeats in between
    # The same seed, the same simulation: equal to within half a 0.01 mm step.
    assert truth.com_deviation_mm == pytest.approx(expected_trial.com_deviation_mm, abs=0.005 + 1e-9)
    assert truth.imu_point_deviation_mm == pytest.approx(expected_trial.imu_point_deviation_mm, abs=0.005 + 1e-9)
    assert expected_trial.com_deviation_mm > 0 and expected_trial.imu_point_deviation_mm > 0
    assert listen(pc, None, 0.15).sim_truths == []  # one per trial


def test_a_board_with_lab_variation_runs_each_trial_of_one_gait_differently_as_simulate_trial_predicts(virtual_board):
    pc, _ = virtual_board(rover=RoverSettings.for_variation("lab"))
    lab = RoverSettings.for_variation("lab")
    distances = []
    for trial_id in (21, 22):
        start_trial(pc, trial_id)
        heard = listen(pc, trial_id, timeout=10.0)
        expected = simulate_trial(board_side_gait(TROT_C), DURATION_S, settings=lab, seed=trial_seed(0, trial_id))
        assert heard.result is not None and heard.result.distance_m == pytest.approx(expected.distance_m, abs=0.001 + 1e-9)
        distances.append(heard.result.distance_m)
    assert distances[0] != distances[1]
    assert board_settings(build_parser().parse_args(["--trial-variation", "lab"])).rover == lab
    assert board_settings(build_parser().parse_args([])).rover == RoverSettings()


def test_with_sim_truth_off_the_board_sends_none_as_a_real_board_would(virtual_board):
    pc, _ = virtual_board(sim_truth=False)
    start_trial(pc, 52)
    heard = listen(pc, 52, 5.0)
    assert heard.result.status == TrialStatus.OK and heard.sim_truths == []
    assert listen(pc, None, 0.15).sim_truths == []


def test_the_cli_sends_sim_truth_unless_told_no_sim_truth():
    parser = build_parser()
    assert board_settings(parser.parse_args([])).sim_truth is True
    assert board_settings(parser.parse_args(["--no-sim-truth"])).sim_truth is False


def test_heartbeats_come_at_ten_hertz_while_idle(virtual_board):
    pc, _ = virtual_board()
    statuses = listen(pc, None, 1.0).statuses
    assert 9 <= len(statuses) <= 11
    assert all(s.state == BoardState.IDLE for s in statuses)


def test_trial_start_without_a_gait_since_the_last_result_answers_no_gait(virtual_board):
    pc, _ = virtual_board()
    start_trial(pc, 1, params=None)
    refused = listen(pc, 1, 2.0)
    assert refused.result.status == TrialStatus.NO_GAIT and refused.sim_truths == []  # nothing ran: no truth to tell
    start_trial(pc, 2)
    ran = listen(pc, 2, 5.0)
    assert ran.result.status == TrialStatus.OK and [t.trial_id for t in ran.sim_truths] == [2]
    start_trial(pc, 3, params=None)  # the gait of trial 2 was used up by its result
    assert listen(pc, 3, 2.0).result.status == TrialStatus.NO_GAIT


def test_abort_stops_the_running_trial_and_a_second_start_meanwhile_is_a_bad_request(virtual_board):
    pc, _ = virtual_board(realtime_factor=1.0)
    start_trial(pc, 21, duration_s=10.0)
    telemetry = listen(pc, None, 0.8).telemetry  # 0.5 s positioning, then running
    assert telemetry, "no telemetry while running"
    start_trial(pc, 22)
    refused = listen(pc, 22, 1.0)
    assert refused.result.status == TrialStatus.BAD_REQUEST and refused.sim_truths == []

    pc.send(contract.encode_abort(999))  # not the running trial: ignored
    pc.send(contract.encode_abort(21))
    heard = listen(pc, 21, 1.0)
    assert heard.result is not None and heard.result.status == TrialStatus.ABORTED
    assert heard.wall_s < 0.5
    assert [t.trial_id for t in heard.sim_truths] == [21]  # the truth of what ran until the abort
    last_sample = (telemetry + refused.telemetry + heard.telemetry)[-1].sample_index
    assert last_sample < 0.2 * 10.0 * contract.TELEMETRY_RATE_HZ  # stopped after ~0.3 s of 10, not run out
    quiet = listen(pc, None, 0.25)
    assert not quiet.telemetry
    assert quiet.statuses[-1].state == BoardState.DONE


def test_an_abort_is_answered_at_once_even_while_positioning_and_the_next_trial_may_follow_straight_away(virtual_board):
    pc, _ = virtual_board(realtime_factor=1.0)  # positioning takes 0.5 s of wall time
    start_trial(pc, 61, duration_s=5.0)
    pc.send(contract.encode_abort(61))
    heard = listen(pc, 61, 1.0)
    assert heard.result.status == TrialStatus.ABORTED and heard.result.distance_m == 0.0
    assert heard.sim_truths == [SimTruth(61, 0.0, 0.0)]  # nothing timed yet
    assert heard.wall_s < 0.25  # at once: positioning alone takes 0.5 s (the bound leaves room for a second test worker on 2 cores)
    start_trial(pc, 62, duration_s=0.2)  # no waiting for the aborted simulation to unwind
    assert listen(pc, 62, 3.0).result.status == TrialStatus.OK


def test_the_result_of_a_dropped_trial_never_comes_and_the_next_trial_is_answered(virtual_board):
    pc, _ = virtual_board(drop_result_of={1})
    start_trial(pc, 31)
    heard = listen(pc, 31, 0.8)
    assert heard.result is None and heard.sim_truths == []  # the truth is dropped with the result
    assert heard.statuses[-1].state == BoardState.DONE and heard.statuses[-1].trial_id_low == 31
    start_trial(pc, 32)
    assert listen(pc, 32, 5.0).result.status == TrialStatus.OK


def test_a_motor_fault_ends_the_trial_and_shows_in_the_heartbeat_until_the_next_start(virtual_board):
    pc, _ = virtual_board(motor_fault=MotorFaultPlan(after_s=0.4, trial_number=1, motor=Fault.MOTOR_HR))
    start_trial(pc, 41)
    heard = listen(pc, 41, 5.0)
    assert heard.result.status == TrialStatus.MOTOR_FAULT and [t.trial_id for t in heard.sim_truths] == [41]
    assert len(heard.telemetry) == pytest.approx(0.4 * contract.TELEMETRY_RATE_HZ, abs=1)
    status = listen(pc, None, 0.15).statuses[-1]
    assert status.state == BoardState.FAULT and status.faults == Fault.MOTOR_HR
    start_trial(pc, 42)
    assert listen(pc, 42, 5.0).result.status == TrialStatus.OK
    assert listen(pc, None, 0.15).statuses[-1].faults == Fault.NONE


def test_without_telemetry_only_heartbeats_and_the_result_come(virtual_board):
    pc, _ = virtual_board(telemetry=False)
    start_trial(pc, 51)
    heard = listen(pc, 51, 5.0)
    assert heard.result.status == TrialStatus.OK and heard.telemetry == []


def test_bus_noise_is_survived_and_counted(virtual_board, expected_trial):
    pc, board = virtual_board()
    trial_start_id = contract.encode_trial_start(1, 1.0, FitnessMode.DISTANCE, 1.0).arbitration_id
    gait_params_id = contract.encode_gait(TROT_C).arbitration_id
    noise = [
        can.Message(is_error_frame=True),
        can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False),  # not in the contract
        can.Message(arbitration_id=trial_start_id, data=b"\x00" * 3, is_extended_id=False),  # wrong DLC
        can.Message(arbitration_id=trial_start_id, data=b"\xff" * 8, is_extended_id=True),  # 29-bit id
        can.Message(arbitration_id=gait_params_id, is_remote_frame=True, dlc=8, is_extended_id=False),
        can.Message(arbitration_id=trial_start_id, data=b"\x01\x00\x00\x00\x00\x00\x00\x00", is_extended_id=False),  # 0 ms
    ]
    for frame in noise:
        pc.send(frame)
    start_trial(pc, 11)
    heard = listen(pc, 11, 5.0)
    assert heard.result.status == TrialStatus.OK
    assert heard.result.distance_m == pytest.approx(expected_trial.distance_m, abs=0.001 + 1e-9)
    assert board.undecodable_frames == len(noise)


# -- SLCAN, the adapter alone -----------------------------------------------------------------
def test_the_adapter_answers_python_cans_open_sequence_and_acks_frames():
    adapter = SlcanAdapter(bus_bitrate=500_000)
    # What can/interfaces/slcan.py sends at open: C, S6, an empty "no FD" code, O, O again.
    opened = adapter.feed(b"C\rS6\r\rO\rO\r")
    assert opened.reply == b"\r\r\r\r\a" and adapter.mode is ChannelMode.NORMAL and adapter.on_bus
    sent = adapter.feed(b"t1018" + b"0011223344556677" + b"\rT1ABCDEF02BEEF\rr1230\r")
    assert sent.reply == b"z\rZ\rz\r"
    assert [(f.arbitration_id, f.is_extended_id, f.is_remote_frame, bytes(f.data)) for f in sent.frames] == [
        (0x101, False, False, bytes.fromhex("0011223344556677")), (0x1ABCDEF0, True, False, b"\xbe\xef"), (0x123, False, True, b"")]
    assert adapter.feed(b"V\rN\rF\r").reply == b"V1013\rNEV01\rF00\r"
    assert adapter.feed(b"S6\r").reply == b"\a"  # no bit rate change while open
    assert adapter.feed(b"C\r").reply == b"\r" and not adapter.on_bus
    assert adapter.feed(b"t1011AA\r").reply == b"\a"  # no transmitting while closed


@pytest.mark.parametrize("line", [b"t10", b"t1012AA", b"t80000", b"t10G0", b"t1019" + b"00" * 9, b"T2000000000", b"Q", b"x" * 200, b"S9", b"\xff\xfe"])
def test_the_adapter_answers_bel_to_malformed_lines_and_goes_on(line):
    adapter = SlcanAdapter()
    adapter.feed(b"S6\rO\r")
    result = adapter.feed(line + b"\r" + b"t3000\r")
    assert result.reply == b"\az\r" and len(result.frames) == 1 and result.frames[0].arbitration_id == 0x300


def test_frames_for_the_host_are_lawicel_lines_and_only_pass_at_the_bus_bitrate():
    frame = can.Message(arbitration_id=0x201, data=bytes.fromhex("0B00070011FF2200"), is_extended_id=False)
    assert format_frame(frame) == b"t20180B00070011FF2200\r"
    assert parse_frame("t20180B00070011FF2200").data == frame.data
    with pytest.raises(SlcanError):
        parse_frame("t2018")
    adapter = SlcanAdapter(bus_bitrate=500_000)
    assert adapter.frame_for_host(frame) is None  # closed: off the bus
    adapter.feed(b"S5\rO\r")  # 250 kbit/s on a 500 kbit/s bus
    assert adapter.frame_for_host(frame) is None
    assert adapter.feed(b"F\r").reply == f"F{int(StatusFlag.BUS_ERROR):02X}\r".encode()


def test_an_open_with_no_bit_rate_runs_at_a_canables_default_and_says_how_to_open_it(caplog):
    """Issue 28: python-can's slcan without bitrate= sends O alone, and heard nothing, with no word why."""
    adapter = SlcanAdapter(bus_bitrate=500_000)
    with caplog.at_level("WARNING", logger="sim_fallback.asguard.slcan_device"):
        assert adapter.feed(b"C\rO\r").reply == b"\r\r"  # opened, as a CANable 2.0 opens
    assert adapter.mode is ChannelMode.NORMAL and adapter.bitrate == 125_000 and not adapter.on_bus
    assert "its default, 125000 bit/s (a CANable 2.0's is 125000), and the bus at 500000 bit/s: no frame passes" in caplog.text
    assert "only error frames" not in caplog.text  # one warning, not two
    assert "open the channel with bitrate=500000 (python-can) or send S6" in caplog.text
    assert adapter.feed(b"F\r").reply == f"F{int(StatusFlag.BUS_ERROR):02X}\r".encode()
    lawicel = SlcanAdapter(bus_bitrate=500_000, unset_bitrate=None)
    caplog.clear()
    with caplog.at_level("WARNING", logger="sim_fallback.asguard.slcan_device"):
        assert lawicel.feed(b"O\r").reply == b"\a" and lawicel.mode is ChannelMode.CLOSED
    assert "refused O: no bit rate was set" in caplog.text and "bitrate=500000" in caplog.text
    remembering = SlcanAdapter(bus_bitrate=500_000, unset_bitrate=500_000)
    assert remembering.feed(b"O\r").reply == b"\r" and remembering.on_bus
    with pytest.raises(ValueError):
        SlcanAdapter(unset_bitrate=123)


# -- SLCAN on a pty, python-can's slcan driver on the host side ----------------------------------
@pytest.mark.parametrize("unset_bitrate, heartbeats", [(125_000, False), (500_000, True)])
def test_python_cans_slcan_without_a_bitrate_hears_what_a_real_adapter_would(caplog, unset_bitrate, heartbeats):
    with SlcanDevice.open_pty(adapter=SlcanAdapter(unset_bitrate=unset_bitrate)) as device, BoardEmulator(device, BoardSettings()):
        with caplog.at_level("WARNING", logger="sim_fallback.asguard.slcan_device"):
            bus = can.Bus(interface="slcan", channel=device.channel, sleep_after_open=0)  # no bitrate=
            try:
                heard = listen(bus, None, 0.5)
            finally:
                bus.shutdown()
    assert bool(heard.statuses) is heartbeats
    assert "with no bit rate set (no S command)" in caplog.text and "bitrate=500000" in caplog.text


def test_the_same_trial_runs_over_slcan_on_a_pty(expected_trial):
    with SlcanDevice.open_pty() as device, BoardEmulator(device, BoardSettings()):
        assert device.channel.startswith("/dev/")
        bus = can.Bus(interface="slcan", channel=device.channel, bitrate=contract.BITRATE, sleep_after_open=0)
        try:
            assert bus.get_version(1.0) == (10, 13)
            assert listen(bus, None, 0.25).statuses, "no heartbeat over the pty"
            start_trial(bus, 11)
            heard = listen(bus, 11, 10.0)
        finally:
            bus.shutdown()
        deadline = time.monotonic() + 2.0
        while device.adapter.mode is not ChannelMode.CLOSED and time.monotonic() < deadline:
            time.sleep(0.005)
        assert device.adapter.mode is ChannelMode.CLOSED  # python-can said C at shutdown
    assert heard.result is not None and heard.result.status == TrialStatus.OK
    assert heard.result.distance_m == pytest.approx(expected_trial.distance_m, abs=0.001 + 1e-9)
    assert [t.sample_index for t in heard.telemetry] == list(range(TELEMETRY_FRAMES))


def test_a_host_that_does_not_read_loses_frames_to_an_overrun_and_the_sender_is_not_stuck():
    with SlcanDevice.open_pty() as device:
        host = os.open(device.channel, os.O_RDWR | os.O_NOCTTY)
        try:
            os.write(host, b"S6\rO\r")
            deadline = time.monotonic() + 2.0
            while not device.adapter.on_bus and time.monotonic() < deadline:
                time.sleep(0.005)
            frame = can.Message(arbitration_id=0x201, data=bytes(8), is_extended_id=False)
            started = time.monotonic()
            for _ in range(20_000):  # ~440 kB: more than the pty and the adapter's FIFO hold
                device.send(frame, timeout=0)
            assert time.monotonic() - started < 5.0
            assert device.adapter.flags & StatusFlag.DATA_OVERRUN
            os.write(host, b"F\r")  # answered behind the backlog, which the host now reads
            received, deadline = b"", time.monotonic() + 5.0
            while not received.endswith(b"F08\r") and time.monotonic() < deadline:
                if select.select([host], [], [], 0.1)[0]:
                    received += os.read(host, 1 << 16)
            assert received.endswith(b"F08\r")
            assert received.count(b"t2018") < 20_000
            assert not device.adapter.flags  # reading F cleared them
        finally:
            os.close(host)


def test_tcp_serves_one_host_at_a_time_and_a_new_connection_starts_from_power_on():
    with SlcanDevice.open_tcp(0) as device:
        port = int(device.channel.rsplit(":", 1)[1])
        first = socket.create_connection(("127.0.0.1", port), timeout=2.0)
        first.sendall(b"S6\rO\r")
        assert first.recv(16) == b"\r\r"
        second = socket.create_connection(("127.0.0.1", port), timeout=2.0)
        assert second.recv(16) == b""  # turned away: the adapter is taken
        second.close()
        first.close()  # gone without "C", as a killed host goes
        third = socket.create_connection(("127.0.0.1", port), timeout=2.0)
        third.sendall(b"t1000\r")
        assert third.recv(16) == b"\a"  # channel closed again: no frames until S6 and O
        third.close()


# -- the CLI as a process, over TCP -------------------------------------------------------------
def first_line(process: subprocess.Popen, timeout: float) -> str:
    ready, _, _ = select.select([process.stdout], [], [], timeout)
    assert ready, "the emulator printed nothing"
    return process.stdout.readline().decode().strip()


def test_the_cli_says_why_python_cans_slcan_without_a_bitrate_hears_nothing():
    process = subprocess.Popen([sys.executable, "-m", "sim_fallback.asguard", "--tcp", "0"], cwd=ROOT,  # no -v: a warning shows anyway
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        bus = can.Bus(interface="slcan", channel=first_line(process, timeout=20.0), sleep_after_open=0)
        try:
            assert listen(bus, None, 0.5).statuses == []  # as with a CANable at its default 125 kbit/s on a 500 kbit/s bus
        finally:
            bus.shutdown()
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=10) == 0
        assert "open the channel with bitrate=500000" in process.stderr.read().decode()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=5)
        process.stdout.close()
        process.stderr.close()


def test_the_cli_serves_slcan_on_tcp_and_stops_cleanly_on_sigterm(expected_trial):
    process = subprocess.Popen([sys.executable, "-m", "sim_fallback.asguard", "--tcp", "0"], cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        channel = first_line(process, timeout=20.0)
        assert re.fullmatch(r"socket://127\.0\.0\.1:\d+", channel), channel
        assert not channel.endswith(":0")
        bus = can.Bus(interface="slcan", channel=channel, bitrate=contract.BITRATE, sleep_after_open=0)
        try:
            start_trial(bus, 11)
            heard = listen(bus, 11, 10.0)
        finally:
            bus.shutdown()
        assert heard.result is not None and heard.result.status == TrialStatus.OK
        assert heard.result.distance_m == pytest.approx(expected_trial.distance_m, abs=0.001 + 1e-9)
        assert len(heard.telemetry) == TELEMETRY_FRAMES
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=10) == 0
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=5)
        process.stdout.close()
        process.stderr.close()
