"""Persistence: ORM models, state machines and the database handle."""
