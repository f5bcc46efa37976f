"""How evohil's emulators say on the wire that they are emulators, and how a daemon passes that on (issue 28).

A hardware backend cannot tell ``evohil sim rcx`` or ``evohil sim asguard``
from a robot by the protocol alone: that is the emulators' point.  So each
emulator sends one thing that real hardware never sends, defined here once
for the emulator that sends it and the backend that looks for it:

* the RCX emulator answers Get Versions (0x15) with firmware
  :data:`RCX_EMULATOR_FIRMWARE`, 0003.e009: major 3 as LEGO's firmware 3.09
  it behaves as, minor 0xe009 a number no LEGO firmware (0x0009, 0x0328, 0x0332)
  ever carried;
* the AsGuard board emulator sets bit :data:`ASGUARD_EMULATOR_STATUS_BIT` of
  its heartbeat (BOARD_STATUS byte 0, above the 3-bit state signal), a bit
  the DBC leaves unused and the board's C codec (firmware/asguard/asguard_can.c)
  always sends as 0 (:func:`protocols.asguard.contract.mark_emulator`).

A backend that sees the mark declares its firmware as
:func:`emulator_firmware` (``"emulator: ..."``); the server, which imports no
wire protocol, keeps its own copy of the prefix (server/schemas.py
EMULATOR_FIRMWARE_PREFIX), refuses such a daemon for a hardware robot and
stores its trials as the emulated robot's.
"""

from __future__ import annotations

# The RCX emulator's answer to Get Versions, (major, minor) of the firmware.
RCX_EMULATOR_FIRMWARE = (0x0003, 0xE009)
# The LEGO firmware the emulator behaves as (RCX 1.0 firmware 3.09): what a real brick would answer.
RCX_EMULATED_FIRMWARE = (0x0003, 0x0009)

# BOARD_STATUS byte 0: bits 0-2 are the state signal; bit 7 is the emulator's mark.
ASGUARD_EMULATOR_STATUS_BIT = 7

# A daemon's declared firmware starts with this when an emulator answered.
EMULATOR_FIRMWARE_PREFIX = "emulator: "


def is_rcx_emulator(firmware: tuple[int, int]) -> bool:
    return tuple(firmware) == RCX_EMULATOR_FIRMWARE


def emulator_firmware(what: str) -> str:
    """The firmware a daemon declares for an emulator, e.g. ``emulator: evohil sim rcx (firmware 0003.e009), NQC bridge v3``."""
    return EMULATOR_FIRMWARE_PREFIX + what


def firmware_text(firmware: tuple[int, int]) -> str:
    """A firmware version as nqc prints it (0003.0009)."""
    return f"{firmware[0]:04x}.{firmware[1]:04x}"
