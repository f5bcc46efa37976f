"""The asguard-can backend against the board emulator on a real python-can virtual bus.

Each test gets its own virtual channel.  Trials are short (1 s of simulated
time) and run as fast as the CPU allows unless a test needs them in flight.
"""

from __future__ import annotations

import itertools
import threading
import time

import can
import pytest

from protocols.asguard import contract
from protocols.asguard.contract import Fault
from robot_clients.backend import RobotLost, TrialAborted, TrialFailed, TrialSpec
from robot_clients.backends import BackendOptionError, create_backend
from robot_kinds.asguard_gait import KIND, KIND_NAME, TROT
from sim_fallback.asguard.board import BoardEmulator, BoardSettings, MotorFaultPlan, trial_seed
from sim_fallback.asguard.rover import simulate_trial

_channels = itertools.count()
GAIT = [1.0, 1.0, 0.0, 0.5, 0.25, 0.5, 0.75]
SECONDS = 1.0


@pytest.fixture
def channel() -> str:
    return f"evohil-test-{next(_channels)}"


def board(channel: str, **settings) -> BoardEmulator:
    return BoardEmulator(can.Bus(interface="virtual", channel=channel), BoardSettings(**settings)).start()


def backend(channel: str, **options):
    return create_backend("asguard-can", {"can_interface": "virtual", "can_channel": channel, **options})


def spec(trial_id: int = 7, genome=GAIT, kind_options=None, seconds: float = SECONDS) -> TrialSpec:
    # The lease id is what goes on the wire; here it equals the trial id.
    return TrialSpec(trial_id=trial_id, lease_id=trial_id, robot_kind=KIND_NAME, genome=genome, trial_seconds=seconds, trial_seed=0,
                     kind_options=kind_options or {})


def no_progress(elapsed, measured):
    pass


def test_a_distance_trial_reports_the_boards_distance_and_a_telemetry_cross_check(channel):
    with board(channel), backend(channel) as robot:
        info = robot.connect()
        assert info["board_state"] == "IDLE" and info["battery_v"] > 20
        outcome = robot.run_trial(spec(), no_progress, threading.Event())
    # The board runs the gait as CAN carried it: 9-bit parameters, omega_max in 2 mrad/s steps.
    sent = KIND.gait(GAIT, KIND.parse_options({}))
    start = contract.decode(contract.encode_trial_start(7, SECONDS, contract.FitnessMode.DISTANCE, sent.omega_max))
    received = contract.decode(contract.encode_gait(sent.params)).gait(start.omega_max)
    expected = simulate_trial(received, SECONDS, seed=trial_seed(0, 7))
    # The fitness went over CAN: 2 mm steps for distance, 0.01 mm for the deviation.
    assert outcome.fitness == pytest.approx(expected.distance_m, abs=0.0011)
    assert outcome.raw["vertical_deviation_mm"] == pytest.approx(expected.imu_deviation_mm, abs=0.006)
    assert outcome.raw["telemetry_samples"] > 0.95 * SECONDS * 250
    # Recomputed on the PC from the 250 Hz box-decimated telemetry, the same chain as the board's at 500 Hz.
    assert outcome.raw["telemetry_vertical_deviation_mm"] == pytest.approx(outcome.raw["vertical_deviation_mm"], rel=0.1)
    # The emulator's SIM_TRUTH, beside the IMU's estimate: the ground truth in 0.01 mm steps.
    assert outcome.raw["sim_com_deviation_mm"] == pytest.approx(expected.com_deviation_mm, abs=0.006)
    assert outcome.raw["sim_imu_point_deviation_mm"] == pytest.approx(expected.imu_point_deviation_mm, abs=0.006)


def test_a_board_that_sends_no_sim_truth_reports_no_ground_truth(channel):
    with board(channel, sim_truth=False), backend(channel) as robot:
        robot.connect()
        outcome = robot.run_trial(spec(), no_progress, threading.Event())
    assert outcome.fitness > 0.3
    assert "sim_com_deviation_mm" not in outcome.raw and "sim_imu_point_deviation_mm" not in outcome.raw


def test_a_vertical_trial_reports_the_deviation_as_its_fitness(channel):
    options = {"experiment": "vertical", "mode": "c", "froude": 0.24}
    with board(channel), backend(channel) as robot:
        robot.connect()
        outcome = robot.run_trial(spec(genome=list(TROT), kind_options=options, seconds=2.0), no_progress, threading.Event())
    assert outcome.fitness == outcome.raw["vertical_deviation_mm"] > 0


def test_progress_comes_from_the_boards_heartbeats(channel):
    seen = []
    with board(channel, realtime_factor=4.0), backend(channel) as robot:
        robot.connect()
        robot.run_trial(spec(), lambda elapsed, measured: seen.append((elapsed, measured)), threading.Event())
    assert len(seen) >= 2 and all("battery_v" in m for _, m in seen)
    assert max(e for e, _ in seen) > 0


def test_a_dropped_result_frame_fails_the_trial_after_the_margin(channel):
    with board(channel, drop_result_of={1}), backend(channel, result_margin_s=0.5) as robot:
        robot.connect()
        with pytest.raises(TrialFailed, match="no TRIAL_RESULT for CAN trial id 7"):
            robot.run_trial(spec(), no_progress, threading.Event())
        # The board is fine: the next trial works.
        assert robot.run_trial(spec(trial_id=8), no_progress, threading.Event()).fitness != 0


def test_a_motor_fault_fails_the_trial_naming_the_motor(channel):
    with board(channel, realtime_factor=4.0, motor_fault=MotorFaultPlan(after_s=0.3, motor=Fault.MOTOR_HR)), backend(channel) as robot:
        robot.connect()
        with pytest.raises(TrialFailed, match="MOTOR_HR|MOTOR_FAULT"):
            robot.run_trial(spec(), no_progress, threading.Event())


def test_a_board_that_dies_mid_trial_fails_the_trial_as_silent(channel):
    emulator = board(channel, realtime_factor=2.0)
    with backend(channel, heartbeat_timeout_s=0.5) as robot:
        robot.connect()
        threading.Timer(0.2, emulator.close).start()
        with pytest.raises(TrialFailed, match="fell silent"):
            robot.run_trial(spec(), no_progress, threading.Event())


def test_an_error_frame_on_the_bus_fails_the_trial(channel):
    with board(channel, realtime_factor=2.0), backend(channel) as robot, can.Bus(interface="virtual", channel=channel) as noise:
        robot.connect()
        threading.Timer(0.2, lambda: noise.send(can.Message(is_error_frame=True, arbitration_id=0x20000080))).start()
        with pytest.raises(TrialFailed, match="error frame"):
            robot.run_trial(spec(), no_progress, threading.Event())


def test_an_abort_stops_the_board_and_raises_trial_aborted(channel):
    abort = threading.Event()
    with board(channel, realtime_factor=1.0), backend(channel) as robot:
        robot.connect()
        threading.Timer(0.2, abort.set).start()
        with pytest.raises(TrialAborted):
            robot.run_trial(spec(), no_progress, abort)
        assert robot.run_trial(spec(trial_id=9), no_progress, threading.Event()).fitness != 0  # the late ABORTED result is drained


def test_no_board_on_the_bus_is_a_clear_connect_error(channel):
    with backend(channel) as robot:
        with pytest.raises(Exception, match="no BOARD_STATUS heartbeat"):
            robot.connect()


@pytest.mark.parametrize("options, message", [({"can_bitrate": "250000"}, "500000"), ({"can_chanel": "x"}, "did you mean can_channel"),
                                              ({"heartbeat_timeout_s": "0"}, "heartbeat_timeout_s")])
def test_bad_backend_options_are_refused_with_the_reason(options, message):
    with pytest.raises(BackendOptionError, match=message):
        create_backend("asguard-can", options)


def test_a_genome_the_kind_refuses_fails_the_trial_and_sends_nothing(channel):
    with board(channel), backend(channel) as robot, can.Bus(interface="virtual", channel=channel) as listener:
        robot.connect()
        with pytest.raises(TrialFailed, match=r"genome\[1\]"):
            robot.run_trial(spec(genome=[0.5, float("nan"), 0, 0, 0, 0, 0]), no_progress, threading.Event())
        heard = [listener.recv(0.2) for _ in range(5)]
    sent_by_pc = [m for m in heard if m is not None and m.arbitration_id < 0x200]
    assert sent_by_pc == []


def test_after_a_failed_trial_the_board_is_stopped_and_the_next_trial_runs(channel):
    """An error frame fails trial 7; the board must not be left running it, or trial 8 would be refused as BAD_REQUEST."""
    with board(channel, realtime_factor=2.0), backend(channel) as robot, can.Bus(interface="virtual", channel=channel) as noise:
        robot.connect()
        threading.Timer(0.2, lambda: noise.send(can.Message(is_error_frame=True, arbitration_id=0x20000080))).start()
        with pytest.raises(TrialFailed, match="error frame"):
            robot.run_trial(spec(7), no_progress, threading.Event())
        assert robot.run_trial(spec(8), no_progress, threading.Event()).fitness > 0.3


def test_a_board_busy_with_someone_elses_trial_is_waited_for(channel):
    with board(channel, realtime_factor=2.0), backend(channel) as robot, can.Bus(interface="virtual", channel=channel) as other_host:
        robot.connect()
        other_host.send(contract.encode_gait(GAIT))
        other_host.send(contract.encode_trial_start(999, SECONDS, contract.FitnessMode.DISTANCE, 12.0))
        outcome = robot.run_trial(spec(7), no_progress, threading.Event())
    assert outcome.raw["can_trial_id"] == 7 and outcome.fitness > 0.3


def test_a_dead_board_is_lost_even_while_other_nodes_talk(channel):
    emulator = board(channel, realtime_factor=2.0)
    stop = threading.Event()

    def motor_controller_chatter():
        with can.Bus(interface="virtual", channel=channel) as node:
            while not stop.wait(0.02):
                node.send(can.Message(arbitration_id=0x700, data=b"\x05", is_extended_id=False))

    chatter = threading.Thread(target=motor_controller_chatter)
    chatter.start()
    try:
        with backend(channel, heartbeat_timeout_s=0.5) as robot:
            robot.connect()
            threading.Timer(0.2, emulator.close).start()
            with pytest.raises(RobotLost, match="fell silent"):
                robot.run_trial(spec(), no_progress, threading.Event())
    finally:
        stop.set()
        chatter.join()


def test_a_distance_the_frame_clipped_is_not_taken_as_the_fitness(channel):
    """A minute of pronking at 4 pi rad/s covers more than the 65.5 m TRIAL_RESULT can carry."""
    with board(channel), backend(channel) as robot:
        robot.connect()
        with pytest.raises(TrialFailed, match="at the CAN signal's limit"):
            robot.run_trial(spec(genome=[1.0, 1.0, 0.0, 0.5, 0.0, 0.0, 0.0], seconds=60.0), no_progress, threading.Event())


def test_closing_a_dead_slcan_link_does_not_raise(tmp_path):
    from sim_fallback.asguard.slcan_device import SlcanDevice

    device = SlcanDevice.open_pty()
    emulator = BoardEmulator(device, BoardSettings()).start()
    robot = create_backend("asguard-can", {"can_interface": "slcan", "can_channel": device.channel})
    robot.connect()
    emulator.close()
    device.close()  # the adapter is gone: python-can's shutdown cannot write its close command
    robot.close()
    robot.close()  # and again, as the daemon's with-block does


def test_a_board_that_dies_just_before_the_deadline_is_lost_not_late(channel):
    emulator = board(channel, realtime_factor=1.0)
    with backend(channel, result_margin_s=0.0, heartbeat_timeout_s=0.3) as robot:
        robot.connect()
        threading.Timer(0.8, emulator.close).start()  # 1 s trial, no margin: the deadline comes before the silence is long
        with pytest.raises(RobotLost, match="fell silent"):
            robot.run_trial(spec(), no_progress, threading.Event())


def test_an_abort_sends_one_trial_abort_and_the_board_answers_it(channel):
    abort = threading.Event()
    with board(channel, realtime_factor=1.0), backend(channel) as robot, can.Bus(interface="virtual", channel=channel) as listener:
        robot.connect()
        threading.Timer(0.2, abort.set).start()
        with pytest.raises(TrialAborted):
            robot.run_trial(spec(), no_progress, abort)
        heard, until = [], time.monotonic() + 0.5  # heartbeats never stop: listen for a while, not until quiet
        while time.monotonic() < until:
            if (frame := listener.recv(0.05)) is not None:
                heard.append(frame)
    aborts = [f for f in heard if f.arbitration_id == contract.encode_abort(7).arbitration_id]
    results = [contract.decode(f) for f in heard if f.arbitration_id == contract.encode_result(7, 0, 0, 0).arbitration_id]
    assert len(aborts) == 1 and [r.status for r in results] == [contract.TrialStatus.ABORTED]


def test_an_abort_while_waiting_for_a_busy_board_is_honoured(channel):
    abort = threading.Event()
    with board(channel, realtime_factor=1.0), backend(channel) as robot, can.Bus(interface="virtual", channel=channel) as other_host:
        robot.connect()
        other_host.send(contract.encode_gait(GAIT))
        other_host.send(contract.encode_trial_start(999, 30.0, contract.FitnessMode.DISTANCE, 12.0))  # someone else's long trial
        threading.Timer(0.5, abort.set).start()
        with pytest.raises(TrialAborted, match="while the board finished another trial"):
            robot.run_trial(spec(7), no_progress, abort)


def test_a_lease_id_beyond_the_contracts_32_bits_fails_the_trial_and_sends_nothing(channel):
    with board(channel), backend(channel) as robot, can.Bus(interface="virtual", channel=channel) as listener:
        robot.connect()
        with pytest.raises(TrialFailed, match="cannot send this trial over CAN"):
            robot.run_trial(spec(trial_id=2**32), no_progress, threading.Event())
        heard = [listener.recv(0.2) for _ in range(5)]
    assert [m for m in heard if m is not None and m.arbitration_id < 0x200] == []
