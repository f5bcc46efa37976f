"""Domain events in the server's log (issue 15): what a lab follows, at INFO, with ids.

Every trial event the run service stores (run created, batch asked, result,
robot failure, lease expired, run ended, ...) and the fleet's (robot
registered, daemon session started or ended, robot placed) is logged once
its transaction has committed, never for one that rolled back.  One line per
event, ``key=value`` (the default) or JSON (``EVOHIL_LOG_FORMAT=json``).
uvicorn's per-request access log is off unless ``EVOHIL_ACCESS_LOG`` is set.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import sys
from typing import Any

from sqlalchemy import event as sqlalchemy_event
from sqlalchemy.orm import Session

log = logging.getLogger("evohil.events")
_PENDING = "evohil_events"  # Session.info key: events of the transaction in progress
LOG_FORMATS = ("keyvalue", "json")


def pending(db_session: Session, name: str, /, **fields: Any) -> None:
    """Log ``name`` with ``fields`` once this database session's transaction commits (positional: a field may be called ``session``)."""
    db_session.info.setdefault(_PENDING, []).append((name, fields))


@sqlalchemy_event.listens_for(Session, "after_commit")
def _log_committed(session: Session) -> None:
    for name, fields in session.info.pop(_PENDING, ()):
        log.info(name, extra={"evohil_event": name, "evohil_fields": fields})


@sqlalchemy_event.listens_for(Session, "after_rollback")
def _forget_rolled_back(session: Session) -> None:
    session.info.pop(_PENDING, None)


def _plain(value: Any) -> Any:
    if isinstance(value, (dt.datetime, dt.date)):
        return value.isoformat()
    if hasattr(value, "value") and not isinstance(value, (int, float, str)):  # enums
        return value.value
    return value


def _key_value(value: Any) -> str:
    value = _plain(value)
    text = value if isinstance(value, str) else json.dumps(value, default=str, separators=(",", ":"))
    return json.dumps(text) if (not text or any(c in text for c in ' ="')) else text


class EventFormatter(logging.Formatter):
    """``2026-12-17T10:00:00Z INFO event=result run_id=1 ...``, or one JSON object a line; other records as plain messages."""

    def __init__(self, style: str = "keyvalue") -> None:
        if style not in LOG_FORMATS:
            raise ValueError(f"log format must be one of {', '.join(LOG_FORMATS)}, not {style!r}")
        super().__init__()
        self.style = style

    def format(self, record: logging.LogRecord) -> str:
        at = dt.datetime.fromtimestamp(record.created, dt.timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")
        name = getattr(record, "evohil_event", None)
        fields = getattr(record, "evohil_fields", {})
        if self.style == "json":
            line: dict[str, Any] = {"at": at, "level": record.levelname, "logger": record.name}
            if name is not None:
                line.update(event=name, **{k: _plain(v) for k, v in fields.items()})
            else:
                line["message"] = record.getMessage()
            if record.exc_info:
                line["exception"] = self.formatException(record.exc_info)
            return json.dumps(line, default=str)
        if name is not None:
            body = " ".join([f"event={name}", *(f"{k}={_key_value(v)}" for k, v in fields.items())])
        else:
            body = f"logger={record.name} message={_key_value(record.getMessage())}"
        text = f"{at} {record.levelname} {body}"
        return text + ("\n" + self.formatException(record.exc_info) if record.exc_info else "")


def configure_server_logging(style: str = "keyvalue", level: str = "info", stream=None) -> logging.Handler:
    """The server's own loggers (``evohil.*``) on one handler with the event formatter; returns the handler."""
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(EventFormatter(style))
    root = logging.getLogger("evohil")
    for old in [h for h in root.handlers if isinstance(h.formatter, EventFormatter)]:
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level.upper())
    root.propagate = False  # not twice through the root logger's handler
    return handler
