"""When each robot first spoke to the server

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-17

The server logs "robot-first-seen" once per robot (issue 15).  The hot path
marks a robot seen with one UPDATE ... RETURNING; with robots.first_seen_at
set there by COALESCE, the same statement tells whether this was the first
time, at no extra cost.  Robots seen before this revision keep their last
contact as the earliest one known.
"""
from alembic import op
import sqlalchemy as sa

revision = "0011"
down_revision = "0010"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("robots", sa.Column("first_seen_at", sa.DateTime(timezone=True), nullable=True))
    op.execute("UPDATE robots SET first_seen_at = last_seen_at WHERE last_seen_at IS NOT NULL")


def downgrade() -> None:
    with op.batch_alter_table("robots") as batch:
        batch.drop_column("first_seen_at")
