"""Provenance on every lease: the backend, its version, the robot's firmware, the daemon's host, the battery

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-17

Which robot measured a trial was stored (leases.robot_id), but not with what:
a simulated daemon's numbers could not be told from a robot's afterwards
(issue 14).  The daemon now declares its backend with each lease request
and reports the robot's battery with each result.  Leases from before have
none of it (null), which is what is known about them.
"""
from alembic import op
import sqlalchemy as sa

revision = "0009"
down_revision = "0008"
branch_labels = None
depends_on = None

COLUMNS = (
    ("backend", sa.String(64)),
    ("backend_version", sa.String(64)),
    ("firmware", sa.String(128)),
    ("daemon_host", sa.String(255)),
    ("battery_start_v", sa.Float()),
    ("battery_end_v", sa.Float()),
)


def upgrade() -> None:
    for name, type_ in COLUMNS:
        op.add_column("leases", sa.Column(name, type_, nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("leases") as batch:
        for name, _ in reversed(COLUMNS):
            batch.drop_column(name)
