"""The NQC bridge for the RCX (bridge.nqc), shipped as ``evohil_firmware.rcx``; see README.md here."""
