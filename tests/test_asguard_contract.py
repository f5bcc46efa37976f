"""The AsGuard CAN contract: asguard.dbc as cantools reads it, and the typed Python codec over it."""

from __future__ import annotations

import dataclasses
import math
import random
import uuid

import can
import cantools
import pytest

from asguard_vectors import frame
from protocols.asguard import contract
from protocols.asguard.contract import (
    BoardState,
    BoardStatus,
    ContractError,
    Fault,
    FitnessMode,
    GaitParams,
    ImuTelemetry,
    SimTruth,
    TrialAbort,
    TrialResult,
    TrialStart,
    TrialStatus,
    decode,
)
from robot_kinds.asguard_gait import DISTANCE_OMEGA_MAX, GAIT_PARAMETERS, MODES, TROT, Experiment

PC_MESSAGES = {"TRIAL_START", "GAIT_PARAMS", "TRIAL_ABORT"}
BOARD_MESSAGES = {"TRIAL_RESULT", "IMU_TELEMETRY", "BOARD_STATUS", "SIM_TRUTH"}
GAIT_STEP = 1 / 511


@pytest.fixture(scope="module")
def db():
    return contract.database()


# -- the DBC ---------------------------------------------------------------------


def test_the_dbc_loads_in_strict_mode_as_seven_standard_8_byte_frames_between_two_nodes(db):
    strict = cantools.database.load_file(contract.DBC_PATH, strict=True)  # raises on overlaps or signals outside a frame
    assert {m.name for m in strict.messages} == PC_MESSAGES | BOARD_MESSAGES
    assert {node.name for node in db.nodes} == {"EVOHIL", "ASGUARD"}
    for message in db.messages:
        assert message.length == contract.FRAME_DLC and not message.is_extended_frame and message.frame_id < 0x800
        assert message.senders == (["EVOHIL"] if message.name in PC_MESSAGES else ["ASGUARD"]), message.name
        assert all(signal.byte_order == "little_endian" for signal in message.signals), message.name


def test_no_two_signals_share_a_bit_and_every_range_fits_its_bits(db):
    for message in db.messages:
        used: set[int] = set()
        for signal in message.signals:
            bits = set(range(signal.start, signal.start + signal.length))
            assert not bits & used and max(bits) < 64, (message.name, signal.name)
            used |= bits
            low, high = contract.raw_range(signal)
            limit = 1 << (signal.length - 1 if signal.is_signed else signal.length)
            assert (-limit if signal.is_signed else 0) <= low < high <= limit - 1, (message.name, signal.name)


def test_the_dbc_comments_say_who_sends_each_frame_and_every_signal_has_a_comment_and_a_unit_where_scaled(db):
    for message in db.messages:
        sender = "EVOHIL -> ASGUARD" if message.name in PC_MESSAGES else "ASGUARD -> EVOHIL"
        assert message.comment.startswith(sender), message.name
        for signal in message.signals:
            assert signal.comment, (message.name, signal.name)
            if not contract.is_integer_signal(signal) and message.name != "GAIT_PARAMS":  # the gait is in fractions
                assert signal.unit, (message.name, signal.name)


def test_sim_truth_is_the_simulators_frame_a_real_board_never_sends_and_its_truths_saturate(db):
    message = db.get_message_by_name("SIM_TRUTH")
    assert message.frame_id == 0x2F0
    assert "simulators only" in message.comment and "real board never sends it" in message.comment
    assert [(s.name, contract.is_saturating(s), s.unit) for s in sorted(message.signals, key=lambda s: s.start)] == [
        ("trial_id", False, None), ("com_deviation", True, "mm"), ("imu_point_deviation", True, "mm")]


def test_the_bus_is_500_kbits_with_telemetry_at_250_hz_and_a_10_hz_heartbeat():
    assert contract.BITRATE == 500_000
    assert contract.TELEMETRY_RATE_HZ == 250.0 and contract.STATUS_RATE_HZ == 10.0


def test_the_gait_signals_are_seven_9_bit_fractions_in_the_order_of_gait_parameters(db):
    signals = sorted(db.get_message_by_name("GAIT_PARAMS").signals, key=lambda s: s.start)
    assert tuple(s.name for s in signals) == GAIT_PARAMETERS
    assert all(s.length == 9 and s.scale == GAIT_STEP and (s.minimum, s.maximum) == (0, 1) for s in signals)


def test_the_enums_are_the_dbcs_value_tables(db):
    assert contract.value_table_mismatches(db) == []
    assert contract.record_mismatches(db) == []
    assert {mode.name.lower() for mode in FitnessMode} == {Experiment.DISTANCE, Experiment.VERTICAL}
    assert FitnessMode.of_experiment("vertical") is FitnessMode.VERTICAL


def test_a_value_table_that_drifts_from_the_enums_is_reported(db):
    text = contract.DBC_PATH.read_text().replace('5 "NO_GAIT" 4 "ABORTED"', '5 "NO_GAIT" 4 "CANCELLED"')
    drifted = cantools.database.load_string(text, database_format="dbc", strict=True)
    (problem,) = contract.value_table_mismatches(drifted)
    assert "TrialStatus" in problem and "CANCELLED" in problem


# -- round trips -------------------------------------------------------------------


def _close(a, b, step: float) -> bool:
    return a == b if isinstance(a, int) else abs(a - b) <= step / 2 * (1 + 1e-9)


def _assert_round_trip(record) -> None:
    decoded = decode(contract.encode(record))
    assert type(decoded) is type(record)
    steps = {f.name: contract.dbc_message(record.MESSAGE).get_signal_by_name(record.signal_of(f.name)).scale
             for f in dataclasses.fields(decoded)}
    for name, step in steps.items():
        assert _close(getattr(record, name), getattr(decoded, name), step), (record, decoded, name)


def _records(rng: random.Random):
    for trial_id in (0, 1, 2**31, 2**32 - 1):
        for duration_ms in (1, 10_000, 65_535):
            for omega in (0.0, 0.002, DISTANCE_OMEGA_MAX, 32.766):
                yield TrialStart(trial_id, duration_ms, FitnessMode.DISTANCE, omega)
        yield TrialAbort(trial_id)
        for status in TrialStatus:
            yield TrialResult(trial_id, rng.uniform(-65.536, 65.534), rng.uniform(0, 81.91), status)
    for distance in (-65.536, -0.001, 0.0, 65.534):
        for deviation in (0.0, 0.005, 81.91):
            yield TrialResult(7, distance, deviation, TrialStatus.OK)
    for acceleration in (-131.072, -9.808, 0.0, 131.068):
        for roll in (-3.2768, -math.pi, 0.0, 1e-4, 3.2767):
            yield ImuTelemetry(65535, rng.randrange(65536), acceleration, roll)
    for state in BoardState:
        for faults in (Fault.NONE, Fault.MOTOR_FL | Fault.IMU, Fault(0xFF)):
            yield BoardStatus(state, faults, rng.uniform(0, 65.535), rng.randrange(65536), rng.randrange(65536))
    for _ in range(200):
        yield TrialStart(rng.randrange(2**32), rng.randrange(1, 65536), FitnessMode(rng.randrange(2)), rng.uniform(0, 32.766))
        yield ImuTelemetry(rng.randrange(65536), rng.randrange(65536), rng.uniform(-131.072, 131.068), rng.uniform(-3.2768, 3.2767))
    for com in (0.0, 0.005, 12.34, 655.35):
        for imu_point in (0.0, 0.015, 655.35):
            yield SimTruth(rng.randrange(2**32), com, imu_point)
    for _ in range(50):
        yield SimTruth(rng.randrange(2**32), rng.uniform(0, 655.35), rng.uniform(0, 655.35))


def test_every_message_round_trips_to_within_half_a_step():
    records = list(_records(random.Random(11)))
    assert {type(r) for r in records} == {TrialStart, TrialAbort, TrialResult, ImuTelemetry, BoardStatus, SimTruth}
    for record in records:
        _assert_round_trip(record)


def test_gait_params_round_trip_with_at_most_half_a_9_bit_step_of_error():
    rng = random.Random(5)
    values = [k / 4088 for k in range(4089)] + [(k + 0.5) / 511 for k in range(511)] + [rng.random() for _ in range(2000)]
    worst = 0.0
    for start in range(0, len(values) - 6, 7):
        params = values[start : start + 7]
        decoded = decode(contract.encode_gait(params))
        assert isinstance(decoded, GaitParams)
        worst = max(worst, *(abs(a - b) for a, b in zip(params, decoded.params)))
    # 1/1022 is half a step; exact halves may round either way by one ulp of v / step
    assert 0.99 / 1022 < worst <= 1 / 1022 * (1 + 1e-12)


def test_table_2_1s_mode_c_arrives_as_exactly_one():
    decoded = decode(contract.encode_gait([*MODES["c"], *TROT]))
    assert decoded.params[:3] == (1.0, 1.0, 0.0) and decoded.params[3] == decoded.params[4] == decoded.params[5] == 256 * GAIT_STEP
    assert decoded.gait(DISTANCE_OMEGA_MAX).wheel_speed(0.3) == DISTANCE_OMEGA_MAX


def test_the_typed_helpers_take_seconds_enums_and_full_trial_ids():
    start = decode(contract.encode_trial_start(70_000, 10.0, FitnessMode.VERTICAL, 12.566))
    assert start == TrialStart(70_000, 10_000, FitnessMode.VERTICAL, 12.566) and start.duration_s == 10.0
    assert decode(contract.encode_abort(70_000)) == TrialAbort(70_000)
    telemetry = decode(contract.encode_telemetry(70_000, 500, -1.5, 0.25))
    assert telemetry == ImuTelemetry(70_000 & 0xFFFF, 500, -1.5, 0.25) and telemetry.time_s == 2.0
    status = decode(contract.encode_status(BoardState.RUNNING, Fault.LOW_BATTERY, 23.9, 70_000, 1234))
    assert status == BoardStatus(BoardState.RUNNING, Fault.LOW_BATTERY, pytest.approx(23.9, abs=1e-12), 70_000 & 0xFFFF, 1234)
    assert status.elapsed_s == 1.234
    result = decode(contract.encode_result(70_000, 3.21, 14.93, TrialStatus.FALLEN))
    assert result == TrialResult(70_000, 3.21, 14.93, TrialStatus.FALLEN)
    assert decode(contract.encode_sim_truth(70_000, 15.27, 14.88)) == SimTruth(70_000, 15.27, 14.88)


def test_the_boards_measurements_saturate_but_nan_and_infinity_never_pass():
    result = decode(contract.encode_result(1, 100.0, 500.0, TrialStatus.OK))
    assert (result.distance_m, result.vertical_deviation_mm) == (65.534, 81.91)
    telemetry = decode(contract.encode_telemetry(1, 0, -200.0, 7.0))
    assert (telemetry.vertical_acceleration, telemetry.roll_angle) == (-131.072, 3.2767)
    status = decode(contract.encode_status(BoardState.RUNNING, 0, 99.0, 1, 70_000))
    assert (status.battery_v, status.elapsed_ms) == (65.535, 65_535)
    truth = decode(contract.encode_sim_truth(1, 700.0, -3.0))
    assert (truth.com_deviation_mm, truth.imu_point_deviation_mm) == (655.35, 0.0)
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ContractError, match="finite"):
            contract.encode_telemetry(1, 0, bad, 0.0)
        with pytest.raises(ContractError, match="finite"):
            contract.encode_result(1, 0.0, bad, TrialStatus.OK)
        with pytest.raises(ContractError, match="finite"):
            contract.encode_sim_truth(1, bad, 0.0)


# -- what the contract refuses -----------------------------------------------------


@pytest.mark.parametrize("params, match", [
    ([0.5, math.nan, 0.5, 0.5, 0.5, 0.5, 0.5], r"gait\[1\].*finite"),
    ([0.5, 0.5, 1.5, 0.5, 0.5, 0.5, 0.5], r"gait\[2\].*1.5 is outside"),
    ([0.5, 0.5, 0.5, 0.5, 0.5, 0.5, -0.01], r"gait\[6\]"),
    ([0.5] * 6, "7 coordinates"),
    ([0.5] * 8, "7 coordinates"),
    ("0.5" * 7, "list"),
])
def test_a_gait_out_of_its_unit_cube_is_refused_with_a_clear_error(params, match):
    with pytest.raises(ContractError, match=match):
        contract.encode_gait(params)


@pytest.mark.parametrize("call, match", [
    (lambda: contract.encode_trial_start(1, math.nan, 0, 4.0), "duration"),
    (lambda: contract.encode_trial_start(1, 0.0, 0, 4.0), r"duration_ms = 0 is outside \[1, 65535\] ms"),
    (lambda: contract.encode_trial_start(1, 66.0, 0, 4.0), "duration_ms"),
    (lambda: contract.encode_trial_start(1, 10.0, 0, 40.0), r"omega_max = 40.0 is outside \[0, 32.766\] rad/s"),
    (lambda: contract.encode_trial_start(1, 10.0, 0, -0.01), "omega_max"),
    (lambda: contract.encode_trial_start(1, 10.0, 2, 4.0), "fitness_mode"),
    (lambda: contract.encode_trial_start(-1, 10.0, 0, 4.0), "trial_id"),
    (lambda: contract.encode_trial_start(2**32, 10.0, 0, 4.0), "trial_id"),
    (lambda: contract.encode_abort(1.0), "integer"),
    (lambda: contract.encode_result(1, 1.0, 1.0, 7), "status"),
    (lambda: contract.encode_status(5, 0, 24.0, 1, 0), "state"),
    (lambda: contract.encode_status(0, 256, 24.0, 1, 0), "faults"),
    (lambda: contract.encode_telemetry(1, 65536, 0.0, 0.0), "sample_index"),
    (lambda: contract.encode_sim_truth(2**32, 1.0, 1.0), "SIM_TRUTH.trial_id"),
])
def test_a_command_or_report_the_dbc_does_not_allow_is_refused(call, match):
    with pytest.raises(ContractError, match=match):
        call()


def _status_frame(**fields) -> can.Message:
    return contract.encode_status(**{"state": 0, "faults": 0, "battery_v": 24.0, "trial_id": 1, "elapsed_ms": 0, **fields})


@pytest.mark.parametrize("message, match", [
    (frame(0x123, bytes(8)), "unknown CAN id 0x123"),
    (frame(0x7FF, bytes(8)), "0x7ff"),
    (frame(0x100, bytes(7)), r"TRIAL_START \(0x100\) needs DLC 8, got 7"),
    (frame(0x300, b""), r"0x300.*DLC 8, got 0"),
    (frame(0x200, bytes(7) + bytes([7 << 5])), r"TRIAL_RESULT \(0x200\).*status 7.*corrupted"),
    (frame(0x100, bytes(8)), r"0x100.*duration_ms 0"),
    (frame(0x100, bytes(4) + b"\x10\x27\x03\x00"), r"0x100.*fitness_mode 3"),
    (frame(0x300, bytes([5]) + bytes(7)), r"0x300.*state 5"),
    (can.Message(arbitration_id=0x100, is_extended_id=True, data=bytes(8)), "not a classic standard-id data frame"),
    (can.Message(arbitration_id=0x200, is_extended_id=False, is_error_frame=True), "0x200"),
    (can.Message(arbitration_id=0x200, is_extended_id=False, is_remote_frame=True, dlc=8), "0x200"),
])
def test_an_unknown_short_or_corrupted_frame_is_refused_naming_its_id(message, match):
    with pytest.raises(ContractError, match=match):
        decode(message)


# -- on a bus ------------------------------------------------------------------------


def test_frames_sent_on_a_virtual_bus_arrive_and_decode_at_the_other_end():
    channel = f"asguard-contract-{uuid.uuid4()}"
    sent = [
        contract.encode_gait([*MODES["n"], 0.25, 0.5, 0.75]),
        contract.encode_trial_start(4242, 10.0, FitnessMode.DISTANCE, DISTANCE_OMEGA_MAX),
        contract.encode_status(BoardState.RUNNING, Fault.NONE, 24.5, 4242, 100),
        contract.encode_telemetry(4242, 0, 0.125, -0.0101),
        contract.encode_sim_truth(4242, 12.5, 12.25),
        contract.encode_result(4242, 2.468, 12.34, TrialStatus.OK),
        contract.encode_abort(4242),
    ]
    with can.Bus(interface="virtual", channel=channel) as pc, can.Bus(interface="virtual", channel=channel) as board:
        for message in sent:
            pc.send(message)
        received = [board.recv(timeout=1.0) for _ in sent]
        assert pc.recv(timeout=0.0) is None  # a node does not hear itself
    assert all(r is not None for r in received)
    assert [decode(r) for r in received] == [decode(s) for s in sent]
    assert [type(decode(r)) for r in received] == [GaitParams, TrialStart, BoardStatus, ImuTelemetry, SimTruth, TrialResult, TrialAbort]


# -- the wire ------------------------------------------------------------------------


def _crc15(bits: list[int]) -> list[int]:
    """CAN's CRC-15 (polynomial 0x4599) over the bits from start-of-frame to the end of the data."""
    crc = 0
    for bit in bits:
        feedback = bit ^ (crc >> 14)
        crc = (crc << 1) & 0x7FFF
        if feedback:
            crc ^= 0x4599
    return [(crc >> i) & 1 for i in range(14, -1, -1)]


def _bits_on_the_wire(message: can.Message) -> int:
    """The real length of one standard data frame: stuffed SOF..CRC, then 13 fixed bits (as frame_bits counts)."""
    head = [0] + [(message.arbitration_id >> i) & 1 for i in range(10, -1, -1)] + [0, 0, 0]  # SOF, id, RTR, IDE, r0
    head += [(message.dlc >> i) & 1 for i in range(3, -1, -1)]
    head += [(byte >> i) & 1 for byte in message.data for i in range(7, -1, -1)]
    stuffed_part = head + _crc15(head)
    stuff_bits, run, last = 0, 0, None
    for bit in stuffed_part:
        run = run + 1 if bit == last else 1
        last = bit
        if run == 5:  # a stuff bit of the other level, which starts a new run
            stuff_bits += 1
            last, run = 1 - bit, 1
    return len(stuffed_part) + stuff_bits + 13


def test_frame_bits_is_the_worst_case_of_the_bit_stuffed_frames_the_contract_sends():
    assert [contract.frame_bits(n) for n in (0, 1, 8)] == [55, 65, 135]  # Davis et al. 2007: 55 + 10 n for 11-bit ids
    assert contract.bus_load(contract.TELEMETRY_RATE_HZ) == pytest.approx(0.0675)  # the 6-7 % measured before
    rng = random.Random(3)
    frames = [contract.encode_telemetry(rng.randrange(2**32), rng.randrange(65536), rng.uniform(-30, 30), rng.uniform(-3, 3)) for _ in range(300)]
    frames += [frame(0x201, bytes(8)), frame(0x201, b"\xff" * 8), frame(0x100, b"\x0f\x07" * 4)]
    lengths = [_bits_on_the_wire(f) for f in frames]
    assert max(lengths) <= contract.frame_bits(8) and min(lengths) >= 8 * 8 + 47
    with pytest.raises(ContractError):
        contract.frame_bits(9)


def test_the_kinds_longest_trial_is_the_longest_trial_start_can_carry():
    from robot_kinds.asguard_gait import MAX_TRIAL_SECONDS

    assert contract.MAX_TRIAL_SECONDS == MAX_TRIAL_SECONDS == 65.535
