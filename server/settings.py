"""Server settings from the environment (prefix EVOHIL_), via pydantic-settings."""

from __future__ import annotations

import socket
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="EVOHIL_", extra="ignore")

    database_url: str = "sqlite:///./evohil.db"
    # Operators authenticate with this bearer token.  Empty means no operator
    # can write: the server refuses to start without one (see app.create_app).
    operator_token: str = ""
    # A lease not heartbeated for this long expires and its trial is re-queued.
    lease_seconds: float = Field(default=30.0, gt=0)
    # How often the server looks for expired leases on its own (they are also
    # reaped whenever a robot asks for work).
    reap_interval_seconds: float = Field(default=2.0, gt=0)
    # How often the conductor looks for runs due on its own (server/service/conductor.py):
    # a robot's result is conducted right after its response; this pass takes the
    # rest (the reaper's expiries, another server's marks, what a crash left).
    conduct_interval_seconds: float = Field(default=1.0, gt=0)
    # Leases a trial may use up (expired or failed) before it is marked failed.
    max_trial_attempts: int = Field(default=3, ge=1)
    # A request body larger than this gets 413 before any work is done.
    max_body_bytes: int = Field(default=256 * 1024, ge=1024)
    host: str = "127.0.0.1"
    port: int = 8000
    # This server's name among several on one database, the same across its
    # restarts (leases remember which server last heard from their robot, so
    # a restart extends only those: expiry.grant_restart_grace).  Empty: the
    # host's name and the port.  ASCII letters, digits, ".", "_", "-", at most
    # 49: PostgreSQL keeps it in application_name (63 bytes, ASCII only).
    server_name: str = Field(default="", pattern=r"^[A-Za-z0-9._-]{0,49}$")
    # The server's own log (server/events.py): domain events at INFO, one line each.
    log_format: Literal["keyvalue", "json"] = "keyvalue"
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    # uvicorn's line per request: off by default, the domain events say what happened.
    access_log: bool = False

    def effective_server_name(self) -> str:
        return self.server_name or f"{socket.gethostname()[:40]}-{self.port}"
