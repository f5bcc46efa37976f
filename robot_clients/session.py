"""The daemon's session: one per robot at a time, on the server and on this PC.

The server refuses a second daemon session for a robot (409) while the first
is alive.  The session id is kept in the daemon's outbox folder, so a daemon
restarted after a crash on the same PC takes up its own session at once
instead of waiting for it to lapse.  That same folder is locked (flock) for as
long as the daemon runs: a second daemon on this PC with the same outbox is
stopped before it touches the robot's port, and two daemons never post each
other's reports.  The kernel drops the lock when the process dies.
"""

from __future__ import annotations

import fcntl
import os
import re
import secrets
from pathlib import Path


_SESSION_ID = re.compile(r"[A-Za-z0-9_-]{8,64}")


class SessionInUse(RuntimeError):
    """Another daemon on this PC holds the same outbox (and so the same robot token)."""


class DaemonSession:
    LOCK_FILE = "daemon.lock"
    ID_FILE = "session-id"

    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory)
        self._lock_fd: int | None = None
        self.session_id: str | None = None

    def claim(self) -> str:
        """Lock the folder and return the session id (the folder's own, made on its first use)."""
        self.directory.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.directory / self.LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            holder = (self.directory / self.LOCK_FILE).read_text().strip() or "another process"
            raise SessionInUse(
                f"another daemon ({holder}) is already running with the outbox {self.directory}, that is with this robot's token; stop it first"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()}\n".encode())
        self._lock_fd = fd
        id_file = self.directory / self.ID_FILE
        try:
            self.session_id = id_file.read_text().strip()
        except FileNotFoundError:
            self.session_id = ""
        if not _SESSION_ID.fullmatch(self.session_id):  # missing or damaged: a new one (the server's pattern, ASCII only)
            self.session_id = secrets.token_hex(16)
            tmp = id_file.with_suffix(".tmp")
            tmp.write_text(self.session_id + "\n")
            os.replace(tmp, id_file)
        return self.session_id

    def release(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # closing drops the flock
            self._lock_fd = None
