"""The rcx-wallfollower genome: seed eq. 5 and Table 1."""

from __future__ import annotations

import pytest

from robot_kinds import get_kind
from robot_kinds.rcx_wallfollower import (
    MOTOR_ACTIONS,
    GenomeError,
    MotorDirection as D,
    SensorState as S,
    TouchReadings,
    classify,
    decode_genome,
    delays_ms,
    encode_genome,
    validate_genome,
)

# The seed's Table 1 (best evolved behaviour), S2..S9.
SEED_TABLE_1 = {
    S.FRONT_BUMPER: ((D.REVERSE, D.REVERSE), 50, 50),
    S.LEFT_BUMPER: ((D.FORWARD, D.REVERSE), 40, 70),
    S.RIGHT_BUMPER: ((D.REVERSE, D.FORWARD), 30, 30),
    S.LEFT_ANTENNA_OUTWARD: ((D.FORWARD, D.FORWARD), 60, 60),
    S.LEFT_ANTENNA_INWARD: ((D.FLOAT, D.REVERSE), 20, 30),
    S.RIGHT_ANTENNA_INWARD: ((D.REVERSE, D.FORWARD), 60, 70),
    S.RIGHT_ANTENNA_OUTWARD: ((D.REVERSE, D.FORWARD), 70, 40),
    S.BOTH_ANTENNAS_OUTWARD: ((D.FORWARD, D.REVERSE), 20, 10),
}


@pytest.mark.parametrize(
    "bits, expected",
    [
        ((0, 0, 0, 0, 0), (0, 0)),
        ((1, 0, 0, 0, 0), (40, 40)),  # s4 is shared: 40 ms on both sides
        ((1, 1, 1, 1, 1), (70, 70)),  # the maximum, 0-70 ms
        ((0, 1, 0, 0, 1), (20, 10)),
        ((1, 0, 1, 1, 0), (50, 60)),
    ],
)
def test_delays_follow_seed_equation_5(bits, expected):
    assert delays_ms(*bits) == expected


def test_decoding_a_worked_state():
    # S2 bits s1..s8 = 0 1 1 | 1 0 1 | 1 0 -> code 3 (rev/rev), left 40+10=50 ms, right 40+20=60 ms
    genome = "01110110" + "0" * 56
    row = decode_genome(genome)[1]
    assert row.state == S.FRONT_BUMPER
    assert (row.left.direction, row.left.delay_ms, row.right.direction, row.right.delay_ms) == (D.REVERSE, 50, D.REVERSE, 60)


def test_the_seed_table_1_encodes_and_decodes_exactly():
    genome = encode_genome(SEED_TABLE_1)
    assert len(genome) == 64
    rows = decode_genome(genome)
    assert rows[0].state == S.NO_CONTACT and rows[0].left.direction == D.FORWARD and rows[0].left.delay_ms == 0
    for row in rows[1:]:
        (left, right), left_ms, right_ms = SEED_TABLE_1[row.state]
        assert (row.left.direction, row.right.direction, row.left.delay_ms, row.right.delay_ms) == (left, right, left_ms, right_ms)


def test_eight_motor_actions_exclude_float_float():
    assert len(MOTOR_ACTIONS) == len(set(MOTOR_ACTIONS)) == 8
    assert (D.FLOAT, D.FLOAT) not in MOTOR_ACTIONS


def test_delays_that_cannot_share_bit_s4_are_refused():
    with pytest.raises(GenomeError, match="s4"):
        encode_genome({**SEED_TABLE_1, S.FRONT_BUMPER: ((D.REVERSE, D.REVERSE), 30, 40)})


@pytest.mark.parametrize("genome, message", [("01" * 31, "64 bits"), ("2" * 64, "only '0' and '1'"), (None, "string")])
def test_malformed_genomes_are_refused_clearly(genome, message):
    with pytest.raises(GenomeError, match=message):
        validate_genome(genome)


def test_sensor_state_priority_bumpers_before_antennas():
    assert classify(TouchReadings()) == S.NO_CONTACT
    assert classify(TouchReadings(bumper_left=True, bumper_right=True, left_antenna_out=True)) == S.FRONT_BUMPER
    assert classify(TouchReadings(bumper_left=True, right_antenna_in=True)) == S.LEFT_BUMPER
    assert classify(TouchReadings(bumper_right=True)) == S.RIGHT_BUMPER
    assert classify(TouchReadings(left_antenna_out=True, right_antenna_out=True)) == S.BOTH_ANTENNAS_OUTWARD
    assert classify(TouchReadings(left_antenna_out=True)) == S.LEFT_ANTENNA_OUTWARD
    assert classify(TouchReadings(left_antenna_in=True)) == S.LEFT_ANTENNA_INWARD
    assert classify(TouchReadings(right_antenna_in=True)) == S.RIGHT_ANTENNA_INWARD
    assert classify(TouchReadings(right_antenna_out=True)) == S.RIGHT_ANTENNA_OUTWARD


def test_kind_registry_decodes_to_table_rows():
    kind = get_kind("rcx-wallfollower")
    rows = kind.decode(encode_genome(SEED_TABLE_1), {})
    assert rows[2] == {
        "state": "S3", "label": "left bumper",
        "left_direction": "fwd", "left_delay_ms": 40, "right_direction": "rev", "right_delay_ms": 70,
    }
