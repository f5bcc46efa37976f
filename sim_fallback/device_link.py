"""A fixed device path for an emulator's pseudo-terminal, as udev names an IR tower or a USB-CAN adapter.

Both emulators' ``--link PATH``: an emulator killed and started again appears
at the same path, so that a daemon configured with it reconnects as it would
to a real adapter plugged back in (issue 29's soak).
"""

from __future__ import annotations

import os


def point_link_at(link: str, pty: str) -> None:
    """``link`` -> ``pty``, replacing a link an earlier emulator left (renamed over it: an opener never finds no link half-way)."""
    staged = f"{link}.{os.getpid()}"
    os.symlink(pty, staged)
    os.replace(staged, link)
