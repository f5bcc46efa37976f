"""Apply the Alembic migrations in migrations/ (``evohil db upgrade`` and server start)."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from alembic import command
from alembic.config import Config
from sqlalchemy import create_engine
from sqlalchemy.engine import make_url

# migrations/ in the repository, package evohil_migrations in the wheel (see setup.py).
MIGRATIONS_DIR = Path(str(files("evohil_migrations")))


def alembic_config(database_url: str) -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", database_url)
    return cfg


# Several server processes starting on one PostgreSQL database migrate one at a time.
MIGRATION_ADVISORY_LOCK = 0x65766F_0002  # "evo" 2


def upgrade(database_url: str, revision: str = "head") -> None:
    """Bring the database to ``revision``.  On PostgreSQL under an advisory lock: the second process waits, then finds nothing to do."""
    if make_url(database_url).get_backend_name() != "postgresql":
        command.upgrade(alembic_config(database_url), revision)
        return
    engine = create_engine(database_url)
    try:
        with engine.connect() as connection:
            connection.exec_driver_sql(f"SELECT pg_advisory_lock({MIGRATION_ADVISORY_LOCK})")
            try:
                command.upgrade(alembic_config(database_url), revision)
            finally:
                connection.exec_driver_sql(f"SELECT pg_advisory_unlock({MIGRATION_ADVISORY_LOCK})")
    finally:
        engine.dispose()
