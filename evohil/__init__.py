"""evohil: hardware-in-the-loop evolution server for real robots."""

__version__ = "0.1.0"
