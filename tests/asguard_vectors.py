"""Test vectors for the AsGuard reference C code, each with the result the Python definition gives.

A :class:`Vector` is one command for ``firmware/asguard/vectors_main.c`` (its
line format is documented there) and the output line the Python side
produces for it: ``robot_kinds.asguard_gait`` for the controller,
``robot_kinds.asguard_imu`` for the deviation filter, and
``protocols.asguard.contract`` (cantools over asguard.dbc) for the frames.
tests/test_asguard_firmware.py feeds the commands to the compiled harness and
compares.  Every input is generated here from fixed seeds; no expected value
is written by hand.

For a port to another target: ``python tests/asguard_vectors.py OUT_DIR``
writes ``vectors.in`` and ``vectors.expected``; run the harness on the target
with ``vectors.in`` as its input and compare numerically (see README.md).
"""

from __future__ import annotations

import math
import random
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import can

from protocols.asguard import contract
from robot_kinds import asguard_gait, asguard_imu
from robot_kinds.asguard_gait import (
    DISTANCE_OMEGA_MAX,
    GAIT_PARAMETERS,
    MODES,
    PRONK,
    TROT,
    WHEELS,
    Gait,
    GaitProfile,
    ReferenceAngles,
    omega_max_for_froude,
)
from robot_kinds.asguard_imu import VerticalDeviationFilter, chain_gain, contact_frequency_hz

EXACT = "exact"  # the output line must be equal, character for character
NUMERIC = "numeric"  # the leading words equal, the numbers within a tolerance (zero for bit-exact ones)


@dataclass(frozen=True)
class Vector:
    label: str  # what it checks, for a failure message
    command: str  # the harness input
    expected: str  # the harness output the Python definition gives
    kind: str = NUMERIC
    words: int = 1  # leading non-numeric tokens
    bit_exact: bool = False  # numbers must be equal, not merely close (frames)


def number(value: float) -> str:
    """A double as text that reads back to the same double (repr does; C's %lf parses it)."""
    return repr(float(value))


def numbers(values: Sequence[float]) -> str:
    return " ".join(number(v) for v in values)


# -- the constants the C headers repeat ----------------------------------------


def expected_constants() -> dict[str, float]:
    """Every constant ``vectors_main.c constants`` prints, as the Python kind and the DBC define it."""
    db = contract.database()
    values: dict[str, float] = {
        "ASGUARD_LEGS_PER_WHEEL": asguard_gait.LEGS_PER_WHEEL,
        "ASGUARD_SEGMENT_RAD": asguard_gait.SEGMENT_RAD,
        "ASGUARD_OMEGA_FLOOR_FRACTION": asguard_gait.OMEGA_FLOOR_FRACTION,
        "ASGUARD_PROFILE_POINTS": asguard_imu.PROFILE_POINTS,
        "ASGUARD_GAIT_PARAMETER_COUNT": len(GAIT_PARAMETERS),
        "ASGUARD_WHEEL_COUNT": len(WHEELS),
        "ASGUARD_CUTOFF_FRACTION": asguard_imu.CUTOFF_FRACTION,
        "ASGUARD_SETTLE_SECONDS": asguard_imu.SETTLE_SECONDS,
        "ASGUARD_RECORD_PERIOD_S": asguard_imu.RECORD_PERIOD_S,
        "ASGUARD_BUFFER_SAMPLES": asguard_imu.BUFFER_SAMPLES,
        "ASGUARD_CAN_BITRATE": contract.BITRATE,
        "ASGUARD_CAN_DLC": contract.FRAME_DLC,
        "ASGUARD_CAN_GAIT_PARAMETERS": len(db.get_message_by_name("GAIT_PARAMS").signals),
        "ASGUARD_TELEMETRY_PERIOD_MS": db.get_message_by_name("IMU_TELEMETRY").cycle_time,
        "ASGUARD_STATUS_PERIOD_MS": db.get_message_by_name("BOARD_STATUS").cycle_time,
    }
    values |= {f"ASGUARD_PARAM_{name.upper()}": index for index, name in enumerate(GAIT_PARAMETERS)}
    values |= {f"ASGUARD_WHEEL_{wheel.upper()}": index for index, wheel in enumerate(WHEELS)}
    values |= {f"ASGUARD_CAN_ID_{message.name}": message.frame_id for message in db.messages}
    for prefix, enum_type in (("FITNESS_MODE", contract.FitnessMode), ("TRIAL_STATUS", contract.TrialStatus),
                              ("BOARD_STATE", contract.BoardState), ("FAULT", contract.Fault)):
        values |= {f"ASGUARD_{prefix}_{name}": member.value for name, member in enum_type.__members__.items() if member.value or prefix != "FAULT"}
    return values


def parse_constants(line: str) -> dict[str, float]:
    """The harness's ``constants NAME=VALUE ...`` line as a dict."""
    head, *pairs = line.split()
    assert head == "constants", line
    return {name: float(value) for name, value in (pair.split("=") for pair in pairs)}


# -- the controller (robot_kinds/asguard_gait.py) ------------------------------


def _profiles(rng: random.Random) -> list[tuple[float, float, float, float]]:
    fixed = [
        MODES["c"],
        MODES["n"],
        (0.5, 1.0, 0.75, 0.25),  # phi_1 > phi_2: the points swap
        (0.3, 0.8, 0.4, 0.4),  # equal angles: a constant speed, the larger one
        (0.8, 0.3, 0.4, 0.4),  # the same tie, the other order
        (0.0, 0.0, 0.2, 0.7),  # both speeds below the floor
        (1.0, 0.0, 0.0, 1.0),  # breakpoints at both ends of the segment
        (0.01, 1.0, 0.999, 0.001),  # a steep, nearly full wrap
    ]
    return fixed + [tuple(rng.random() for _ in range(4)) for _ in range(6)]


def _positions(profile: Sequence[float], rng: random.Random) -> list[float]:
    _, _, phi_1, phi_2 = profile
    breakpoints = [phi_1, phi_2, phi_1 + 1, phi_2 - 1]
    near = [b + d for b in breakpoints for d in (-1e-12, 1e-12)]
    grid = [i / 8 - 1.5 for i in range(33)]  # -1.5 .. 2.5, integers included
    odd = [-1e-20, 1 - 1e-17, 0.9999999999999999, 5e-324, -0.0, 123.456]
    return breakpoints + near + grid + odd + [rng.uniform(-3, 3) for _ in range(10)]


def speed_vectors(rng: random.Random) -> Iterator[Vector]:
    for profile in _profiles(rng):
        for position in _positions(profile, rng):
            value = GaitProfile(*profile).speed_fraction(position)
            yield Vector(f"speed_fraction{profile} at {position!r}", f"speed {numbers(profile)} {number(position)}", f"speed {number(value)}")


def _gaits(rng: random.Random) -> list[Gait]:
    gaits = [
        Gait((*MODES["c"], *PRONK), omega_max_for_froude(0.08, "c")),
        Gait((*MODES["c"], *TROT), omega_max_for_froude(0.56, "c")),
        Gait((*MODES["n"], 0.25, 0.5, 0.75), omega_max_for_froude(2.0, "n")),
        Gait((1.0,) * 7, DISTANCE_OMEGA_MAX),
        Gait((0.0, 0.0, 0.3, 0.6, 0.1, 0.2, 0.3), 1.0),  # all at the floor
    ]
    return gaits + [Gait(tuple(rng.random() for _ in range(7)), rng.uniform(0.5, 30.0)) for _ in range(5)]


def _gait_words(gait: Gait) -> str:
    return f"{numbers(gait.params)} {number(gait.omega_max)}"


def contact_vectors(rng: random.Random) -> Iterator[Vector]:
    for gait in _gaits(rng):
        yield Vector(f"contact_frequency_hz({gait})", f"contact {_gait_words(gait)}", f"contact {number(contact_frequency_hz(gait))}")


def angle_vectors(rng: random.Random) -> Iterator[Vector]:
    for gait in _gaits(rng)[:6]:
        for dt, steps in ((0.002, 1), (0.002, 7), (0.002, 5000), (0.0137, 300)):
            reference = ReferenceAngles(gait)
            speeds = {wheel: 0.0 for wheel in reference.angles}
            for _ in range(steps):
                speeds = reference.step(dt)
            expected = f"angles {numbers(list(reference.angles.values()))} {numbers(list(speeds.values()))}"
            yield Vector(f"ReferenceAngles({gait}) after {steps} steps of {dt}", f"angles {_gait_words(gait)} {number(dt)} {steps}", expected)


# -- the deviation filter (robot_kinds/asguard_imu.py) --------------------------


@dataclass(frozen=True)
class Signal:
    """A synthetic world-frame vertical acceleration: sinusoids + bias + white noise."""

    name: str
    rate_hz: float
    seconds: float
    contact_hz: float
    tones: tuple[tuple[float, float], ...]  # (frequency Hz, amplitude m/s^2)
    bias: float
    noise_sd: float
    seed: int

    def samples(self) -> list[float]:
        rng = random.Random(self.seed)
        count = round(self.seconds * self.rate_hz)
        return [
            sum(a * math.sin(2 * math.pi * f * i / self.rate_hz) for f, a in self.tones) + self.bias + rng.gauss(0.0, self.noise_sd)
            for i in range(count)
        ]


def signals() -> list[Signal]:
    slow = contact_frequency_hz(Gait((*MODES["c"], *PRONK), omega_max_for_froude(0.08, "c")))
    fast = contact_frequency_hz(Gait((*MODES["n"], *TROT), omega_max_for_froude(1.2, "n")))
    return [
        Signal("contact tone and harmonic, 500 Hz, 12 s", 500.0, 12.0, slow, ((slow, 1.5), (2 * slow, 0.4)), 0.05, 0.02, 1),
        Signal("250 Hz (record every round(2.5) = 2), 10 s", 250.0, 10.0, fast, ((fast, 3.0), (0.3, 0.5), (20.0, 0.2)), -0.1, 0.05, 2),
        Signal("100 Hz, 65 s: two buffer merges", 100.0, 65.0, slow, ((slow, 1.0), (0.05, 0.2)), 0.02, 0.02, 3),
        Signal("333 Hz, 30 s: one merge, odd record period", 333.0, 30.0, fast, ((fast, 2.0), (3 * fast, 0.3)), 0.0, 0.1, 4),
        Signal("too slow an IMU (50 Hz): rejected", 50.0, 2.0, slow, ((slow, 1.0),), 0.0, 0.0, 5),
        Signal("a zero contact frequency: rejected", 200.0, 1.0, 0.0, ((1.0, 1.0),), 0.0, 0.0, 6),
    ]


def filter_vectors() -> Iterator[Vector]:
    for signal in signals():
        samples = signal.samples()
        command = f"filter {number(signal.rate_hz)} {number(signal.contact_hz)} {len(samples)}\n{numbers(samples)}"
        try:
            deviation = VerticalDeviationFilter(signal.rate_hz, signal.contact_hz)
        except ValueError:
            yield Vector(signal.name, command, "filter rejected", kind=EXACT)
            continue
        height = 0.0
        for sample in samples:
            height = deviation.add(sample)
        merge = deviation._merge  # the C filter reports it too: the number of halvings is part of the behaviour
        expected = f"filter {number(deviation.deviation_mm())} {len(deviation.buffer)} {merge} {number(height)}"
        yield Vector(signal.name, command, expected)
    for frequency, cutoff in ((1.0, 0.4), (2.5, 1.0), (0.1, 3.0), (30.0, 0.5)):
        yield Vector(f"chain_gain({frequency}, {cutoff})", f"gain {number(frequency)} {number(cutoff)}", f"gain {number(chain_gain(frequency, cutoff))}")


# -- the frames (protocols/asguard/contract.py over asguard.dbc) ------------

NAN, INF = float("nan"), float("inf")
HALF_STEPS = [(k + 0.5) / 511 for k in (0, 1, 255, 510)]  # exactly between two 9-bit codes


@dataclass(frozen=True)
class PackCase:
    command: str  # harness command word
    fields: tuple  # in the C struct's order and units
    encode: Callable[[], object]  # the Python encoder call for the same message


def _pack_cases(rng: random.Random) -> list[PackCase]:
    cases: list[PackCase] = []

    def trial_start(trial_id: int, duration_ms: int, mode: int, omega_max: float) -> None:
        cases.append(PackCase("pack_trial_start", (trial_id, duration_ms, mode, omega_max),
                              lambda: contract.encode_trial_start(trial_id, duration_ms / 1000, mode, omega_max)))

    def gait(params: Sequence[float]) -> None:
        cases.append(PackCase("pack_gait", tuple(params), lambda: contract.encode_gait(list(params))))

    def abort(trial_id: int) -> None:
        cases.append(PackCase("pack_abort", (trial_id,), lambda: contract.encode_abort(trial_id)))

    def result(trial_id: int, distance: float, deviation: float, status: int) -> None:
        cases.append(PackCase("pack_result", (trial_id, distance, deviation, status),
                              lambda: contract.encode_result(trial_id, distance, deviation, status)))

    def telemetry(low: int, index: int, acceleration: float, roll: float) -> None:
        cases.append(PackCase("pack_telemetry", (low, index, acceleration, roll),
                              lambda: contract.encode_telemetry(low, index, acceleration, roll)))

    def status(state: int, faults: int, battery: float, low: int, elapsed_ms: int) -> None:
        cases.append(PackCase("pack_status", (state, faults, battery, low, elapsed_ms),
                              lambda: contract.encode_status(state, faults, battery, low, elapsed_ms)))

    def sim_truth(trial_id: int, com_deviation: float, imu_point_deviation: float) -> None:
        cases.append(PackCase("pack_sim_truth", (trial_id, com_deviation, imu_point_deviation),
                              lambda: contract.encode_sim_truth(trial_id, com_deviation, imu_point_deviation)))

    for omega in (0.0, DISTANCE_OMEGA_MAX, omega_max_for_froude(0.08), 32.766, 0.001, 0.003, 0.005, 32.767, -0.001, NAN, INF):
        trial_start(7, 10000, 1, omega)
    for trial_id, duration, mode in ((0, 1, 0), (2**32 - 1, 65535, 1), (12345, 0, 0), (1, 10000, 2), (1, 10000, 3)):
        trial_start(trial_id, duration, mode, 4.0)
    for _ in range(20):
        trial_start(rng.randrange(2**32), rng.randrange(1, 65536), rng.randrange(2), rng.uniform(0, 32.766))

    for params in ((*MODES["c"], *PRONK), (*MODES["n"], *TROT), (0.0,) * 7, (1.0,) * 7, tuple(HALF_STEPS) + (0.5, 0.25, 1 / 3)):
        gait(params)
    for bad in (NAN, 1.5, -0.1, INF, 1.0000001):
        gait((0.5, bad, 0.5, 0.5, 0.5, 0.5, 0.5))
    for _ in range(30):
        gait(tuple(rng.random() for _ in range(7)))

    for trial_id in (0, 1, 2**32 - 1, rng.randrange(2**32)):
        abort(trial_id)

    for distance in (0.0, 22.0, -3.25, 0.001, 0.003, 65.534, 65.535, -65.536, -65.537, 100.0, -100.0, INF, -INF, NAN):
        result(42, distance, 1.23, 0)
    for deviation in (0.0, 0.005, 0.015, 14.93, 81.91, 81.915, 1000.0, -1.0, INF, NAN):
        result(42, 1.0, deviation, 0)
    for code in range(9):
        result(2**32 - 1, 1.0, 1.0, code)
    for _ in range(20):
        result(rng.randrange(2**32), rng.uniform(-70, 70), rng.uniform(0, 90), rng.randrange(7))

    for acceleration in (0.0, 9.81, -9.81, 0.002, 0.006, 131.068, 131.07, -131.072, 140.0, -140.0, NAN):
        telemetry(65535, 2499, acceleration, 0.1)
    for roll in (0.0, 0.00005, 3.2767, 3.3, -3.2768, -4.0, math.pi, NAN):
        telemetry(0, 0, 0.0, roll)
    for _ in range(20):
        telemetry(rng.randrange(65536), rng.randrange(65536), rng.uniform(-35, 35), rng.uniform(-3.4, 3.4))

    for state in range(8):
        status(state, 0, 24.0, 1, 0)
    for faults in (0, 1, 0x11, 0x80, 0xFF):
        status(2, faults, 24.0, 1, 5000)
    for battery in (0.0, 24.1, 12.0005, 65.535, 70.0, -1.0, NAN):
        status(0, 0, battery, 0, 0)
    for elapsed in (0, 1, 9999, 65535, 65536, 70000, 2**32 - 1):
        status(2, 0, 24.0, 3, elapsed)
    for _ in range(20):
        status(rng.randrange(5), rng.randrange(256), rng.uniform(0, 66), rng.randrange(65536), rng.randrange(80000))

    # Both ground truths saturate at 0 and 655.35 mm; ties at 0.005 mm round to even.
    for deviation in (0.0, 0.005, 0.015, 12.34, 81.92, 655.35, 655.355, 700.0, -1.0, INF, NAN):
        sim_truth(42, deviation, 3.21)
        sim_truth(42, 3.21, deviation)
    for trial_id in (0, 2**32 - 1):
        sim_truth(trial_id, 1.0, 1.0)
    for _ in range(20):
        sim_truth(rng.randrange(2**32), rng.uniform(-5, 700), rng.uniform(-5, 700))
    return cases


def _field_words(fields: Sequence) -> str:
    return " ".join(str(f) if isinstance(f, int) else number(f) for f in fields)


def _packed(case: PackCase) -> bytes | None:
    try:
        return bytes(case.encode().data)
    except contract.ContractError:
        return None


def pack_vectors(cases: Sequence[PackCase]) -> Iterator[Vector]:
    for case in cases:
        data = _packed(case)
        expected = "pack error" if data is None else f"pack {data.hex()}"
        # An error's kind is the C codec's own; both sides must refuse the same inputs.
        yield Vector(f"{case.command} {case.fields}", f"{case.command} {_field_words(case.fields)}", expected, kind=NUMERIC if data is None else EXACT, words=2)


def _unpacked_words(message: contract.Record) -> list[float | int]:
    """A decoded message as the C struct holds it: field order and units of asguard_can.h."""
    if isinstance(message, contract.TrialStart):
        return [message.trial_id, message.duration_ms, int(message.fitness_mode), message.omega_max]
    if isinstance(message, contract.GaitParams):
        return list(message.params)
    if isinstance(message, contract.TrialAbort):
        return [message.trial_id]
    if isinstance(message, contract.TrialResult):
        return [message.trial_id, message.distance_m, message.vertical_deviation_mm, int(message.status)]
    if isinstance(message, contract.ImuTelemetry):
        return [message.trial_id_low, message.sample_index, message.vertical_acceleration, message.roll_angle]
    if isinstance(message, contract.SimTruth):
        return [message.trial_id, message.com_deviation_mm, message.imu_point_deviation_mm]
    return [int(message.state), int(message.faults), message.battery_v, message.trial_id_low, message.elapsed_ms]


_MESSAGE_NAMES = {message.frame_id: message.name for message in contract.database().messages}


def _decode_error_name(arbitration_id: int, data: bytes) -> str:
    """The C codec's name for why a frame the Python codec refused is refused (the checks run in this order)."""
    if arbitration_id not in _MESSAGE_NAMES:
        return "unknown_id"
    return "wrong_dlc" if len(data) != contract.FRAME_DLC else "corrupt"


def frame(arbitration_id: int, data: bytes) -> can.Message:
    """A received standard-id data frame."""
    return can.Message(arbitration_id=arbitration_id, is_extended_id=False, dlc=len(data), data=data)


def unpack_vector(arbitration_id: int, data: bytes, label: str) -> Vector:
    command = f"unpack {arbitration_id} {len(data)} {data.hex() or '-'}"
    try:
        message = contract.decode(frame(arbitration_id, data))
    except contract.ContractError:
        return Vector(label, command, f"unpack error {_decode_error_name(arbitration_id, data)}", kind=EXACT)
    words = " ".join(str(v) if isinstance(v, int) else number(v) for v in _unpacked_words(message))
    return Vector(label, command, f"unpack {_MESSAGE_NAMES[arbitration_id]} {words}", words=2, bit_exact=True)


def unpack_vectors(cases: Sequence[PackCase], rng: random.Random) -> Iterator[Vector]:
    for case in cases:
        data = _packed(case)
        if data is not None:
            yield unpack_vector(case.encode().arbitration_id, data, f"unpack of {case.command} {case.fields}")
    for arbitration_id in _MESSAGE_NAMES:
        for edge in (bytes(8), b"\xff" * 8):
            yield unpack_vector(arbitration_id, edge, f"unpack 0x{arbitration_id:03X} {edge.hex()}")
        for _ in range(30):  # many are corrupt: a raw value outside its range or value table
            yield unpack_vector(arbitration_id, rng.randbytes(8), f"unpack random bytes for 0x{arbitration_id:03X}")
    for arbitration_id, data in ((0x100, bytes(7)), (0x101, b""), (0x300, bytes(9)), (0x123, bytes(8)), (0x7FF, bytes(8)), (0x000, bytes(8))):
        yield unpack_vector(arbitration_id, data, f"unpack 0x{arbitration_id:03X} with {len(data)} bytes")


# -- everything, and the comparison ---------------------------------------------


def all_vectors(seed: int = 2026) -> list[Vector]:
    rng = random.Random(seed)
    cases = _pack_cases(rng)
    return [
        *speed_vectors(rng),
        *contact_vectors(rng),
        *angle_vectors(rng),
        *filter_vectors(),
        *pack_vectors(cases),
        *unpack_vectors(cases, rng),
    ]


def relative_error(expected: float, actual: float) -> float:
    if expected == actual:
        return 0.0
    return abs(actual - expected) / max(abs(expected), 1e-300)


def mismatch(vector: Vector, actual: str, rel_tol: float, abs_tol: float = 0.0) -> str | None:
    """Why the harness's line does not match the vector, or None if it does."""
    if vector.kind == EXACT:
        return None if actual == vector.expected else f"expected {vector.expected!r}"
    expected_words, actual_words = vector.expected.split(), actual.split()
    head = vector.words
    if expected_words[:head] != actual_words[:head]:
        return f"expected {vector.expected!r}"
    if vector.expected == "pack error":  # the C line names the error kind too
        return None
    if len(expected_words) != len(actual_words):
        return f"expected {vector.expected!r}"
    for want, got in zip(expected_words[head:], actual_words[head:]):
        e, a = float(want), float(got)
        if vector.bit_exact and e != a:
            return f"expected {vector.expected!r} bit for bit"
        if not math.isclose(a, e, rel_tol=rel_tol, abs_tol=abs_tol):
            return f"expected {vector.expected!r} within {rel_tol:g}"
    return None


def max_relative_error(vector: Vector, actual: str) -> float:
    if vector.kind == EXACT:
        return 0.0
    pairs = zip(vector.expected.split()[vector.words :], actual.split()[vector.words :])
    return max((relative_error(float(e), float(a)) for e, a in pairs), default=0.0)


def main(argv: Sequence[str]) -> int:
    if len(argv) != 1:
        print("usage: python tests/asguard_vectors.py OUT_DIR", file=sys.stderr)
        return 2
    out = Path(argv[0])
    out.mkdir(parents=True, exist_ok=True)
    vectors = all_vectors()
    (out / "vectors.in").write_text("".join(v.command + "\n" for v in vectors))
    (out / "vectors.expected").write_text("".join(v.expected + "\n" for v in vectors))
    print(f"{len(vectors)} vectors in {out}/vectors.in, Python's results in {out}/vectors.expected")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
