"""A robot's last refusal, and archived runs and robots

Revision ID: 0014
Revises: 0013
Create Date: 2026-12-24

Issue 28: a robot whose daemon is refused (its backend of the other class)
was listed as "never seen", because the refusal rolls back the request's
transaction, its mark of contact included.  ``robots.last_refused_at`` and
``robots.last_refusal`` are written in a transaction of their own after the
refusal.  ``archived_at`` on runs and robots takes them off the default
lists; nothing of theirs is deleted.
"""
from alembic import op
import sqlalchemy as sa

revision = "0014"
down_revision = "0013"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("robots", sa.Column("last_refused_at", sa.DateTime(timezone=True), nullable=True))
    op.add_column("robots", sa.Column("last_refusal", sa.String(length=1000), nullable=True))
    op.add_column("robots", sa.Column("archived_at", sa.DateTime(timezone=True), nullable=True))
    op.add_column("runs", sa.Column("archived_at", sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("archived_at")
    with op.batch_alter_table("robots") as batch:
        batch.drop_column("archived_at")
        batch.drop_column("last_refusal")
        batch.drop_column("last_refused_at")
