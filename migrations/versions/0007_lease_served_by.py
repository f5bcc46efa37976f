"""leases.served_by, the server that granted a lease or took its last heartbeat; an index of the leases in flight

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-17

With several servers on one database, a server that restarts beside another
gives a grace period only to the leases it was serving
(queue.grant_restart_grace); until now it could only tell whether any other
server was connected, and then gave none.  Leases from before this
migration have no server, so beside another server nobody extends them, as
before; a server alone extends every lease in flight, as before.

Every lease request first looks for a lease past its deadline, and the
reaper does too: ``ix_leases_active_deadline`` covers only the active ones,
so that look-up stays small however many trials a database has seen (it
scanned the whole table: 17 ms a lease request at 200,000 leases).
"""
from alembic import op
import sqlalchemy as sa

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None

ACTIVE = sa.text("state = 'active'")


def upgrade() -> None:
    op.add_column("leases", sa.Column("served_by", sa.String(64), nullable=True))
    op.create_index("ix_leases_active_deadline", "leases", ["deadline"], sqlite_where=ACTIVE, postgresql_where=ACTIVE)


def downgrade() -> None:
    op.drop_index("ix_leases_active_deadline", table_name="leases")
    with op.batch_alter_table("leases") as batch:
        batch.drop_column("served_by")
