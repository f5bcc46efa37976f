"""The Alembic migrations, shipped in the evohil wheel as package ``evohil_migrations`` (see setup.py)."""
