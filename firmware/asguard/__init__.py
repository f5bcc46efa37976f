"""The AsGuard CAN contract (asguard.dbc) and the board's reference C99 code, shipped as ``evohil_firmware.asguard``; see README.md here."""
