"""leases.served_by: the server that granted a lease or took its last heartbeat

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-17

With several servers on one database, a server that restarts gives a grace
period only to the leases it was serving (queue.grant_restart_grace); until
now it could only tell whether any other server was connected.  Leases from
before this migration have no server: they are treated as anybody's.
"""
from alembic import op
import sqlalchemy as sa

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("leases", sa.Column("served_by", sa.String(64), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("leases") as batch:
        batch.drop_column("served_by")
