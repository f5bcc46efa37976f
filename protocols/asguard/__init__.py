"""The AsGuard-like leg-wheel board's CAN contract (:mod:`protocols.asguard.contract`), the DBC codec both the daemon and the board emulator speak."""
