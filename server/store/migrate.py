"""Apply the Alembic migrations in migrations/ (``evohil db upgrade`` and server start)."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from alembic import command
from alembic.config import Config

# migrations/ in the repository, package evohil_migrations in the wheel (see setup.py).
MIGRATIONS_DIR = Path(str(files("evohil_migrations")))


def alembic_config(database_url: str) -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", database_url)
    return cfg


def upgrade(database_url: str, revision: str = "head") -> None:
    command.upgrade(alembic_config(database_url), revision)
