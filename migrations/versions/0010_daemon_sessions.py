"""One daemon session per robot, and the operator's "placed" on a lease

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-17

Two daemons holding the same robot token were both served (issue 14): the
second one's trials were run on a robot the first one was driving.  A robot
now holds at most one daemon session at a time (robots.session_*); a second
session gets 409 until the first ends cleanly or goes silent for a lease
period.  A run whose start-pose policy is ``operator`` waits, per lease,
until someone confirms the robot is placed (leases.placed_at).
"""
from alembic import op
import sqlalchemy as sa

revision = "0010"
down_revision = "0009"
branch_labels = None
depends_on = None

ROBOT_COLUMNS = (
    ("session_id", sa.String(64)),
    ("session_host", sa.String(255)),
    ("session_started_at", sa.DateTime(timezone=True)),
    ("session_expires_at", sa.DateTime(timezone=True)),
)


def upgrade() -> None:
    # Plain ADD COLUMN, no batch (see 0008).
    for name, type_ in ROBOT_COLUMNS:
        op.add_column("robots", sa.Column(name, type_, nullable=True))
    op.add_column("leases", sa.Column("placed_at", sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("leases") as batch:
        batch.drop_column("placed_at")
    with op.batch_alter_table("robots") as batch:
        for name, _ in reversed(ROBOT_COLUMNS):
            batch.drop_column(name)
