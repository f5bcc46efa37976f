"""The board's reference C99 code agrees with the Python definition: controller, IMU filter, frames.

The harness firmware/asguard/vectors_main.c is compiled once per session with
the real gcc (strict C99, warnings as errors, no fused multiply-add), fed
every vector of tests/asguard_vectors.py on stdin, and its lines compared
with what robot_kinds and the cantools codec give for the same inputs.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from collections.abc import Iterable
from pathlib import Path

import pytest

import asguard_vectors as av
from protocols.asguard import contract
from protocols.asguard.contract import FIRMWARE_DIR

GCC = shutil.which("gcc")
pytestmark = pytest.mark.skipif(GCC is None, reason="gcc is not installed")

SOURCES = ["asguard_gait.c", "imu_deviation.c", "asguard_can.c", "vectors_main.c"]
CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2", "-ffp-contract=off"]
# The float build is also held to these (a Cortex-M4F port would compile like this).
FLOAT_CFLAGS = [*CFLAGS, "-DASGUARD_REAL_FLOAT", "-Wconversion", "-Wdouble-promotion", "-Wshadow"]
DOUBLE_REL_TOL = 1e-9
LIBRARY_HEADERS = {"stdint.h", "stdbool.h", "math.h", "string.h"}  # all the reference code may include


def compile_harness(out: Path, flags: list[str]) -> Path:
    built = subprocess.run([GCC, *flags, "-o", str(out), *(str(FIRMWARE_DIR / s) for s in SOURCES), "-lm"],
                           capture_output=True, text=True, timeout=60)
    assert built.returncode == 0 and not built.stderr, built.stderr
    return out


def run_harness(harness: Path, commands: Iterable[str]) -> list[str]:
    ran = subprocess.run([str(harness)], input="".join(c + "\n" for c in commands), capture_output=True, text=True, timeout=60)
    assert ran.returncode == 0, ran.stderr
    return ran.stdout.splitlines()


@pytest.fixture(scope="session")
def harness(tmp_path_factory) -> Path:
    return compile_harness(tmp_path_factory.mktemp("asguard_c") / "vectors", CFLAGS)


@pytest.fixture(scope="session")
def vectors() -> list[av.Vector]:
    return av.all_vectors()


@pytest.fixture(scope="session")
def c_lines(harness, vectors) -> list[str]:
    lines = run_harness(harness, (v.command for v in vectors))
    assert len(lines) == len(vectors)
    return lines


def mismatches(vectors, lines, commands: tuple[str, ...], rel_tol: float = DOUBLE_REL_TOL) -> tuple[int, list[str]]:
    """(how many vectors of these commands ran, a description of each that disagreed)."""
    checked, problems = 0, []
    for vector, line in zip(vectors, lines):
        if vector.command.split()[0] in commands:
            checked += 1
            why = av.mismatch(vector, line, rel_tol)
            if why:
                problems.append(f"{vector.label}: C printed {line[:160]!r}, {why[:160]}")
    return checked, problems


# -- the code itself -------------------------------------------------------------


def test_the_reference_code_includes_only_the_c_library_headers_it_may_and_never_allocates():
    for path in [*FIRMWARE_DIR.glob("*.h"), *(FIRMWARE_DIR / s for s in SOURCES[:3])]:
        text = path.read_text()
        system = set(re.findall(r"#include\s*<([^>]+)>", text))
        assert system <= LIBRARY_HEADERS, (path.name, system)
        assert not re.search(r"\b(malloc|calloc|realloc|free)\s*\(", text), path.name


def test_the_c_constants_are_the_python_kinds_and_the_dbcs(harness):
    (line,) = run_harness(harness, ["constants"])
    assert av.parse_constants(line) == av.expected_constants()


def _c_signal_table() -> dict[tuple[str, str], tuple]:
    """The `static const asguard_can_signal MESSAGE__SIGNAL = {...}` lines of asguard_can.c."""
    table = {}
    pattern = re.compile(r"^static const asguard_can_signal (\w+?)__(\w+)\s*=\s*\{([^}]*)\};", re.M)
    for message, signal, body in pattern.findall((FIRMWARE_DIR / "asguard_can.c").read_text()):
        start, length, signed, scale, minimum, maximum, saturate = (word.strip() for word in body.split(","))
        table[(message, signal.lower())] = (int(start), int(length), signed == "true", float(scale), float(minimum), float(maximum), saturate == "SATURATE")
    return table


def test_the_c_signal_table_is_the_dbc_line_for_line():
    expected = {
        (message.name, signal.name): (signal.start, signal.length, signal.is_signed, float(signal.scale),
                                      float(signal.minimum), float(signal.maximum), contract.is_saturating(signal))
        for message in contract.database().messages
        for signal in message.signals
    }
    assert _c_signal_table() == expected


# -- C against Python --------------------------------------------------------------


def test_the_c_controller_is_the_python_profile_integrator_and_contact_frequency(vectors, c_lines):
    checked, problems = mismatches(vectors, c_lines, ("speed", "contact", "angles"))
    assert checked > 800 and not problems, problems[:5]


def test_the_c_deviation_filter_is_the_python_one_through_buffer_merges(vectors, c_lines):
    checked, problems = mismatches(vectors, c_lines, ("filter", "gain"))
    assert checked >= 8 and not problems, problems[:5]
    outcomes = [line.split() for vector, line in zip(vectors, c_lines) if vector.command.startswith("filter")]
    merges = [int(words[3]) for words in outcomes if words[1] != "rejected"]
    assert max(merges) >= 4 and 1 in merges  # two merges ran, and a trial without any
    assert sum(words[1] == "rejected" for words in outcomes) == 2  # too slow an IMU, no contact frequency


def test_the_c_codec_packs_every_frame_bit_for_bit_as_cantools_and_refuses_the_same_values(vectors, c_lines):
    checked, problems = mismatches(vectors, c_lines, tuple(c for c in {v.command.split()[0] for v in vectors} if c.startswith("pack_")))
    refused = sum(v.expected == "pack error" for v in vectors)
    assert checked > 200 and refused > 20 and not problems, problems[:5]


def test_the_c_codec_unpacks_and_refuses_frames_as_the_python_codec(vectors, c_lines):
    checked, problems = mismatches(vectors, c_lines, ("unpack",))
    kinds = {line.split()[2] for vector, line in zip(vectors, c_lines) if line.startswith("unpack error")}
    assert checked > 300 and not problems, problems[:5]
    assert kinds == {"unknown_id", "wrong_dlc", "corrupt"}


def test_sim_truth_round_trips_through_the_c_codec_and_both_ground_truths_saturate_as_in_python(harness):
    cases = [(7, 12.34, 0.02), (2**32 - 1, 700.0, -1.0), (0, 655.355, 0.005)]
    packed = run_harness(harness, [f"pack_sim_truth {i} {av.number(com)} {av.number(imu)}" for i, com, imu in cases])
    assert packed == [f"pack {bytes(contract.encode_sim_truth(*case).data).hex()}" for case in cases]
    frame_id = contract.dbc_message("SIM_TRUTH").frame_id
    unpacked = run_harness(harness, [f"unpack {frame_id} 8 {line.split()[1]}" for line in packed])
    python = [contract.decode(contract.encode_sim_truth(*case)) for case in cases]
    assert all(line.startswith("unpack SIM_TRUTH ") for line in unpacked), unpacked
    assert [[float(word) for word in line.split()[2:]] for line in unpacked] == [[d.trial_id, d.com_deviation_mm, d.imu_point_deviation_mm] for d in python]
    assert [(d.com_deviation_mm, d.imu_point_deviation_mm) for d in python[1:]] == [(655.35, 0.0), (655.35, 0.0)]  # clipped, not refused
    assert run_harness(harness, ["pack_sim_truth 1 nan 0.0", "pack_sim_truth 1 0.0 inf"]) == ["pack error not_finite"] * 2


# -- the float build ---------------------------------------------------------------

FLOAT_REL_TOL = {"contact": 1e-5, "angles": 1e-3, "filter": 1e-4, "gain": 1e-5}


def test_a_float_build_agrees_within_single_precision_and_packs_the_same_bytes(tmp_path_factory, vectors):
    harness = compile_harness(tmp_path_factory.mktemp("asguard_c_float") / "vectors", FLOAT_CFLAGS)
    # The profile at single points is left out: an input 1e-12 from a breakpoint
    # is on the breakpoint in float; the integrator and the filter show the effect.
    chosen = [v for v in vectors if v.command.split()[0] in FLOAT_REL_TOL or v.command.startswith(("pack_", "unpack"))]
    lines = run_harness(harness, (v.command for v in chosen))
    problems = []
    for vector, line in zip(chosen, lines):
        command = vector.command.split()[0]
        why = av.mismatch(vector, line, FLOAT_REL_TOL.get(command, 0.0), abs_tol=1e-12)
        if why:
            problems.append(f"{vector.label}: {line[:120]!r} {why[:120]}")
    assert len(chosen) > 600 and not problems, problems[:5]
