"""Emulated robots (issue 28): evohil's emulators say so on the wire, the hardware backends declare it, and the server stores their
trials as an emulated robot's, never as hardware's; a run restricted to hardware refuses them.

Everything real: the RCX emulator (``evohil sim rcx``) on its pty with the bridge nqc compiled, the CAN board emulator on python-can's
virtual bus, the server under uvicorn on SQLite and PostgreSQL, and the daemon with the rcx and asguard-can backends.
"""

from __future__ import annotations

import shutil
import threading

import can
import pytest

from conftest import OPERATOR_TOKEN, STORES
from evohil.operator_client import OperatorClient
from protocols import emulators
from protocols.asguard import contract
from robot_clients.backends import create_backend
from robot_clients.backends.rcx import RcxBackend
from robot_clients.daemon import FatalDaemonError, RobotDaemon, TrialProgressDisplay
from robot_clients.outbox import Outbox
from robot_clients.server_client import ServerClient
from robot_kinds.asguard_gait import KIND_NAME as ASGUARD
from server import schemas
from test_asguard_daemon import RUN as ASGUARD_RUN
from test_asguard_daemon import board
from test_rcx_backend import bridge_rcx, emulator_factory  # noqa: F401 - fixtures

needs_nqc = pytest.mark.skipif(shutil.which("nqc") is None, reason="nqc is not installed (apt-get install nqc; .ci/run does)")
on_both_stores = pytest.mark.parametrize("store", STORES, indirect=True)

RCX_RUN = {"seed": 2, "trial_seconds": 10, "ga": {"population_size": 2, "generations": 1}, "noise": "off"}


def test_the_server_reads_an_emulators_declaration_as_the_daemon_writes_it():
    assert schemas.EMULATOR_FIRMWARE_PREFIX == emulators.EMULATOR_FIRMWARE_PREFIX  # the server imports no protocol: two copies, held equal here
    declared = schemas.LeaseRequest(backend="rcx", simulated=False, firmware=emulators.emulator_firmware("evohil sim rcx"))
    assert declared.emulated and not schemas.LeaseRequest(backend="rcx", simulated=False, firmware="RCX firmware 0003.0009").emulated


def daemon(url: str, token: str, backend, outbox) -> RobotDaemon:
    robot_daemon = None

    def short_wait(seconds: float) -> bool:  # back-off waits, shortened: what happens matters here, not when
        return robot_daemon.stop_requested.wait(min(seconds, 0.05))

    robot_daemon = RobotDaemon(ServerClient(url, token, timeout=5), backend, Outbox(outbox), idle_poll_seconds=0.01,
                               display=TrialProgressDisplay(use_bar=False), sleep=short_wait)
    return robot_daemon


def assert_measured_by_the_emulator(op: OperatorClient, run_id: int, robot: str, firmware_start: str, trials: int) -> None:
    measured = [r for r in op.trials(run_id) if r["outcome"] == "completed"]
    assert len(measured) == trials
    assert all(r["robot"] == robot and r["robot_class"] == "emulated" and r["firmware"].startswith(firmware_start) for r in measured), measured


# -- the RCX emulator ---------------------------------------------------------------------------------------


@needs_nqc
def test_the_rcx_emulator_answers_get_versions_with_a_firmware_no_brick_has_and_the_backend_declares_it(emulator_factory, bridge_rcx):  # noqa: F811
    emulator = emulator_factory("--preload", str(bridge_rcx))
    backend = RcxBackend(port=emulator.pty)
    assert backend.firmware() is None  # not connected: nothing known about what answers
    try:
        info = backend.connect()
        assert info["firmware"] == "0003.e009"
        assert backend.firmware().startswith("emulator: evohil sim rcx (firmware 0003.e009), NQC bridge v")
    finally:
        backend.close()


@needs_nqc
@on_both_stores
def test_an_emulated_rcx_robots_trials_are_stored_as_emulated_and_a_hardware_only_run_refuses_it(live_server, tmp_path, emulator_factory, bridge_rcx):  # noqa: F811
    emulator = emulator_factory("--maze-seed", "4", "--speed", "10", "--preload", str(bridge_rcx))
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    emulated = op.register_robot("rcx-emu", "rcx-wallfollower", "emulated")["token"]
    lab = op.create_run({**RCX_RUN, "name": "lab only", "robots": {"robot_class": "hardware"}})
    bench = op.create_run({**RCX_RUN, "name": "on the emulator"})
    stats = daemon(live_server.url, emulated, RcxBackend(port=emulator.pty, poll_seconds=0.02), tmp_path / "outbox").run(exit_when_idle=True)
    assert stats.results_delivered == 2
    assert op.run(bench["id"])["state"] == "completed"
    assert_measured_by_the_emulator(op, bench["id"], "rcx-emu", "emulator: evohil sim rcx (firmware 0003.e009)", 2)
    assert op.trials(lab["id"]) == [] and op.run(lab["id"])["state"] == "running"  # never leased to the emulator

    # The same emulator behind a hardware robot's token: refused before any trial, with the fix.
    hardware = op.register_robot("rcx-1", "rcx-wallfollower")["token"]
    with pytest.raises(FatalDaemonError, match="registered as hardware, and rcx is talking to evohil's emulator .*--class emulated"):
        daemon(live_server.url, hardware, RcxBackend(port=emulator.pty, poll_seconds=0.02), tmp_path / "outbox-2").run(exit_when_idle=True)
    assert op.trials(lab["id"]) == []


# -- the CAN board emulator ---------------------------------------------------------------------------------


def asguard_backend(channel: str):
    return create_backend("asguard-can", {"can_interface": "virtual", "can_channel": channel, "heartbeat_timeout_s": 0.5})


def test_the_can_board_emulator_marks_its_heartbeat_and_a_board_without_the_mark_is_declared_as_hardware():
    with board("marks"):
        backend = asguard_backend("marks")
        assert backend.firmware() is None
        try:
            backend.connect()
            assert backend.firmware().startswith("emulator: evohil sim asguard")
        finally:
            backend.close()
    # A board as the C firmware packs its heartbeat (the emulator's bit never set).
    stop = threading.Event()
    bus = can.Bus(interface="virtual", channel="real-board")

    def beat() -> None:
        while not stop.wait(0.1):
            bus.send(contract.encode_status(contract.BoardState.IDLE, 0, 24.0, 0, 0))

    beating = threading.Thread(target=beat, daemon=True)
    beating.start()
    backend = asguard_backend("real-board")
    try:
        backend.connect()
        assert backend.firmware() == "AsGuard board, CAN contract asguard.dbc"
    finally:
        backend.close()
        stop.set()
        beating.join(timeout=5)
        bus.shutdown()


def test_the_emulators_mark_is_a_bit_the_contract_leaves_unused():
    status = contract.encode_status(contract.BoardState.RUNNING, contract.Fault.IMU, 23.5, 0x1234, 800)
    marked = contract.mark_emulator(status)
    assert contract.decode(marked) == contract.decode(status)  # every signal the same: a PC from before issue 28 sees a board
    assert contract.is_from_emulator(marked) and not contract.is_from_emulator(status)
    with pytest.raises(contract.ContractError):
        contract.mark_emulator(contract.encode_abort(1))


@on_both_stores
def test_an_emulated_rovers_trials_are_stored_as_emulated_and_a_hardware_only_run_refuses_it(live_server, tmp_path):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    emulated = op.register_robot("rover-emu", ASGUARD, "emulated")["token"]
    lab = op.create_run({**ASGUARD_RUN, "name": "lab only", "robots": {"robot_class": "hardware"}})
    bench = op.create_run({**ASGUARD_RUN, "name": "on the emulator", "cmaes": {"popsize": 4, "max_generations": 1}})
    with board("rover-emu"):
        stats = daemon(live_server.url, emulated, asguard_backend("rover-emu"), tmp_path / "outbox").run(exit_when_idle=True)
        assert stats.results_delivered == 4 and op.run(bench["id"])["state"] == "completed"
        assert_measured_by_the_emulator(op, bench["id"], "rover-emu", "emulator: evohil sim asguard", 4)
        assert op.trials(lab["id"]) == []
        hardware = op.register_robot("rover-1", ASGUARD)["token"]
        with pytest.raises(FatalDaemonError, match="registered as hardware, and asguard-can is talking to evohil's emulator"):
            daemon(live_server.url, hardware, asguard_backend("rover-emu"), tmp_path / "outbox-2").run(exit_when_idle=True)
    assert op.trials(lab["id"]) == []
