"""A durable outbox: a measured result is on disk before it is posted.

A robot trial costs real minutes, so a result must survive the server being
down, the network dropping and the daemon itself being killed.  Each report
(a result or a failure) is written atomically (temp file, fsync, rename)
before the first post and removed only when the server has answered it.  A
report the server refused for good is moved to ``rejected/`` with the reason,
never silently deleted.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class PendingReport:
    lease_id: int
    kind: str  # "result" or "failure"
    body: dict[str, Any]
    path: Path


class Outbox:
    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory)
        self.rejected_dir = self.directory / "rejected"
        self.rejected_dir.mkdir(parents=True, exist_ok=True)

    def _path(self, lease_id: int) -> Path:
        return self.directory / f"lease-{lease_id:010d}.json"

    def put(self, lease_id: int, kind: str, body: dict[str, Any]) -> PendingReport:
        if kind not in ("result", "failure"):
            raise ValueError(f"unknown report kind {kind!r}")
        path = self._path(lease_id)
        record = {"lease_id": lease_id, "kind": kind, "body": body, "written_at": time.time()}
        _atomic_write(path, json.dumps(record, sort_keys=True))
        return PendingReport(lease_id, kind, body, path)

    def pending(self) -> list[PendingReport]:
        reports = []
        for path in sorted(self.directory.glob("lease-*.json")):
            record = json.loads(path.read_text())
            reports.append(PendingReport(record["lease_id"], record["kind"], record["body"], path))
        return reports

    def delivered(self, report: PendingReport) -> None:
        report.path.unlink(missing_ok=True)

    def rejected(self, report: PendingReport, reason: str) -> Path:
        record = json.loads(report.path.read_text())
        record["rejected_because"] = reason
        target = self.rejected_dir / report.path.name
        _atomic_write(target, json.dumps(record, sort_keys=True))
        report.path.unlink(missing_ok=True)
        return target


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
