"""The NQC bridge compiles with the real nqc, and its map is what the PC side reads."""

from __future__ import annotations

import importlib.util
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from robot_kinds.rcx_wallfollower import (
    DEFAULT_ACTION,
    GENOME_STATES,
    SensorState as S,
    TouchReadings,
    classify,
    encode_genome,
    encode_state,
)
from protocols.rcx.bridge_map import BRIDGE_SOURCE, genome_variable_refs, load_bridge_map
from protocols.rcx.rcxfile import load_rcx
from robot_kinds.rcx_nqc import FIRMWARE_DIR, export_nqc
from test_rcx_kind import SEED_TABLE_1  # the seed's Table 1, written once for the tests

NQC = shutil.which("nqc")
needs_nqc = pytest.mark.skipif(NQC is None, reason="the nqc compiler is not installed (Debian package `nqc`)")

TARGETS = ["RCX", "RCX2"]
RCX1_VARIABLES, RCX1_TASKS, RCX1_SUBS = 32, 10, 8
# RCX 1.0 firmware leaves about 6 KB for all five program slots; the bridge must
# leave most of it free.
BRIDGE_MAX_BYTES = 2048

SEED_TABLE_1_GENOME = encode_genome(SEED_TABLE_1)


def nqc(*args: str | Path) -> subprocess.CompletedProcess:
    return subprocess.run([NQC, *map(str, args)], capture_output=True, text=True, timeout=30)


def compile_ok(source: Path, target: str, out: Path) -> None:
    result = nqc(f"-T{target}", f"-O{out}", source)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Warning" not in result.stdout + result.stderr, result.stdout + result.stderr


def listing(source: Path, target: str) -> str:
    result = nqc(f"-T{target}", "-L", source)
    assert result.returncode == 0, result.stdout + result.stderr
    return result.stdout


@pytest.fixture(scope="module")
def bridge():
    return load_bridge_map()


# -- compiling -----------------------------------------------------------------


@needs_nqc
@pytest.mark.parametrize("target", TARGETS)
def test_the_bridge_compiles_with_the_real_nqc(target, tmp_path):
    out = tmp_path / "bridge.rcx"
    compile_ok(BRIDGE_SOURCE, target, out)
    image = load_rcx(out)
    assert [t.index for t in image.tasks] == [0]  # one task: the PC starts task 0


@needs_nqc
@pytest.mark.parametrize("target", TARGETS)
def test_the_bridge_listing_fits_the_rcx_1_limits(target, bridge):
    text = listing(BRIDGE_SOURCE, target)
    tasks = re.findall(r"^\*\*\* Task (\d+) = \w+, size: (\d+) bytes", text, re.M)
    subs = re.findall(r"^\*\*\* Sub (\d+) = \w+, size: (\d+) bytes", text, re.M)
    total = int(re.search(r"^Total size: (\d+) bytes", text, re.M).group(1))
    assert len(tasks) <= RCX1_TASKS and len(subs) <= RCX1_SUBS
    assert total == sum(int(size) for _, size in tasks + subs) <= BRIDGE_MAX_BYTES
    if target == "RCX":
        used = {int(v) for v in re.findall(r"var\[(\d+)\]", text)}
        assert max(used) < RCX1_VARIABLES
    # The compiler's own variables stay off the PC's map.
    allocated = {int(n) for n in re.findall(r"^\*\*\* Var (\d+) = ", text, re.M)}
    assert not allocated & set(bridge.variables.values())


@needs_nqc
@pytest.mark.parametrize("target", TARGETS)
def test_an_exported_seed_table_1_behaviour_compiles(target, tmp_path):
    for duration in (None, 50.0):
        source = tmp_path / f"behaviour_{duration}.nqc"
        source.write_text(export_nqc(SEED_TABLE_1_GENOME, duration_s=duration))
        compile_ok(source, target, tmp_path / "behaviour.rcx")


@needs_nqc
def test_the_exported_program_bakes_the_genome_into_constants(tmp_path):
    source = tmp_path / "behaviour.nqc"
    source.write_text(export_nqc(SEED_TABLE_1_GENOME))
    text = listing(source, "RCX")
    for i, _ in enumerate(GENOME_STATES):
        value = int(SEED_TABLE_1_GENOME[8 * i : 8 * i + 8], 2)
        assert re.search(rf"setv\s+var\[\d+\], {value}\s", text), f"S{i + 2} byte {value} not in the program"
    assert "VAR_" not in source.read_text().split("controller begin")[0]


# -- the map the PC reads ------------------------------------------------------


def test_every_genome_state_has_its_own_variable(bridge):
    assert list(bridge.genome_vars) == list(GENOME_STATES)
    assert len(set(bridge.genome_vars.values())) == len(GENOME_STATES)
    numbers = list(bridge.variables.values())
    assert len(numbers) == len(set(numbers)), "two VAR_ defines share a variable"
    assert all(0 <= n < RCX1_VARIABLES for n in numbers)


def test_the_reserved_range_covers_exactly_the_map(bridge):
    assert bridge.reserved == range(0, max(bridge.variables.values()) + 1)


def test_the_controller_reads_each_state_from_its_own_variable(bridge):
    refs = genome_variable_refs(bridge)
    assert refs == {f"GENOME_S{int(s)}": f"VAR_GENOME_S{int(s)}" for s in GENOME_STATES}


def test_s1_is_the_kinds_default_action(bridge):
    left, right = DEFAULT_ACTION.left, DEFAULT_ACTION.right
    assert bridge.genome_s1_byte == int(encode_state((left.direction, right.direction), left.delay_ms, right.delay_ms), 2)


def test_status_and_command_codes_are_distinct_and_named(bridge):
    assert {s.name for s in bridge.Status} >= {"NONE", "IDLE", "RUNNING", "OK", "ABORTED", "LOW_BATTERY"}
    assert bridge.Status.NONE == 0  # a reset brick's variables read 0: never "ok"
    assert {c.name for c in bridge.Command} >= {"IDLE", "START", "ABORT"}
    assert len({c.value for c in bridge.Command}) == len(bridge.Command)


def test_the_genome_goes_out_one_byte_per_state_s1_most_significant(bridge):
    values = bridge.genome_bytes(SEED_TABLE_1_GENOME)
    assert values[bridge.genome_vars[S.FRONT_BUMPER]] == 0b01110101  # rev/rev, 50/50 ms
    assert sorted(values) == sorted(bridge.genome_vars.values())
    assert bridge.duration_units(50.0) == 500 == bridge.duration_default


def test_the_motor_action_block_is_generated_from_the_kind_module():
    spec = importlib.util.spec_from_file_location("rcx_generate", FIRMWARE_DIR / "generate.py")
    generate = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(generate)
    source = BRIDGE_SOURCE.read_text()
    assert generate.render(source) == source, "run python firmware/rcx/generate.py"


# -- wiring --------------------------------------------------------------------


def test_each_published_raw_level_decodes_to_its_switches(bridge):
    wiring = bridge.wiring
    assert sorted(wiring.raw_levels) == list(range(8))
    for pattern, level in wiring.raw_levels.items():
        assert wiring.decode_raw(level) == pattern


def test_thresholds_lie_strictly_between_neighbouring_levels(bridge):
    levels = sorted(bridge.wiring.raw_levels.items(), key=lambda item: -item[1])
    for (pattern, level), (_, lower) in zip(levels, levels[1:]):
        assert lower < bridge.wiring.raw_min[pattern] <= level


def test_six_switches_round_trip_through_the_resistor_network(bridge):
    wiring = bridge.wiring
    assert {wiring.left_input, wiring.right_input, wiring.rotation_input} == {0, 1, 2}
    for mask in range(64):
        touch = TouchReadings(*(bool(mask >> i & 1) for i in range(6)))
        raw = wiring.raw_values(touch)
        decoded = wiring.touch_from_patterns(wiring.decode_raw(raw[wiring.left_input]), wiring.decode_raw(raw[wiring.right_input]))
        assert decoded == touch
        assert classify(decoded) == classify(touch)
