"""Reference controllers for the rcx-wallfollower kind, written with
encode_genome() so they stay valid whatever the genome layout becomes."""

from __future__ import annotations

from robot_kinds.rcx_wallfollower import GENOME_STATES, MotorDirection, SensorState, encode_genome

F, R, X = MotorDirection.FORWARD, MotorDirection.REVERSE, MotorDirection.FLOAT
S = SensorState

# What a person would write without any search: back off and turn away from
# whatever a bumper hit, steer away from a wall an antenna feels.  An antenna
# bent inwards means a wall alongside (steer gently away by floating the far
# side); bent outwards means something ahead that side (turn away on the spot).
HAND_DESIGNED_GENOME = encode_genome(
    {
        S.FRONT_BUMPER: ((R, R), 70, 70),  # straight back
        S.LEFT_BUMPER: ((X, R), 70, 70),  # back up the right side: nose swings right
        S.RIGHT_BUMPER: ((R, X), 70, 70),  # back up the left side: nose swings left
        S.LEFT_ANTENNA_OUTWARD: ((F, R), 40, 40),  # obstacle ahead-left: spin right
        S.LEFT_ANTENNA_INWARD: ((F, X), 40, 40),  # wall alongside on the left: arc right
        S.RIGHT_ANTENNA_INWARD: ((X, F), 40, 40),  # wall alongside on the right: arc left
        S.RIGHT_ANTENNA_OUTWARD: ((R, F), 40, 40),  # obstacle ahead-right: spin left
        S.BOTH_ANTENNAS_OUTWARD: ((F, R), 70, 70),  # wall ahead: spin right
    }
)


def uniform_genome(action: tuple[MotorDirection, MotorDirection], delay_ms: int = 70) -> str:
    """Every state S2..S9 gets the same command (S1 stays forward)."""
    return encode_genome({state: (action, delay_ms, delay_ms) for state in GENOME_STATES})


ALL_FORWARD_GENOME = uniform_genome((F, F))
ALL_REVERSE_GENOME = uniform_genome((R, R))
