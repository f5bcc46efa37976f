"""One active lease per robot, bounded restart grace, attempts a robot never started

Revision ID: 0013
Revises: 0012
Create Date: 2026-12-23

Issue 29.  A lease whose grant never reached its daemon stayed active while
the daemon leased a second trial, and every server restart gave the silent
lease another period.  From here on:

* ``uq_leases_one_active_per_robot``: a robot holds at most one active lease,
  and the database says so.  A robot that holds two from before this revision
  keeps its newest; each older one is expired and its trial queued again (its
  attempt stays counted; a result posted for it later still counts if nobody
  has measured the trial since, as for any expired lease).
* ``leases.restart_graces``: how many restart graces the lease has had since
  its robot last spoke to it (a grant, a heartbeat); the grace stops at a
  bound, so a crash-looping server cannot keep a silent lease alive.
* ``leases.attempt_counted``: false when the robot reported the trial failed
  before it had started (the link lost while its parameters were being
  downloaded): that lease did not use up one of the trial's attempts.
"""
from alembic import op
import sqlalchemy as sa

revision = "0013"
down_revision = "0012"
branch_labels = None
depends_on = None

_OLDER_ACTIVE = "state = 'active' AND EXISTS (SELECT 1 FROM leases newer WHERE newer.robot_id = {t}.robot_id AND newer.state = 'active' AND newer.id > {t}.id)"


def upgrade() -> None:
    op.add_column("leases", sa.Column("restart_graces", sa.Integer(), nullable=False, server_default="0"))
    op.add_column("leases", sa.Column("attempt_counted", sa.Boolean(), nullable=False, server_default=sa.true()))
    # The trials of the older duplicates first, while their leases still say which they are.
    op.execute(
        "UPDATE trials SET state = 'queued', lease_deadline = NULL WHERE state = 'leased' AND id IN "
        f"(SELECT l.trial_id FROM leases l WHERE {_OLDER_ACTIVE.format(t='l')})"
    )
    op.execute(f"UPDATE leases SET state = 'expired', ended_at = deadline WHERE {_OLDER_ACTIVE.format(t='leases')}")
    op.create_index(
        "uq_leases_one_active_per_robot", "leases", ["robot_id"], unique=True,
        sqlite_where=sa.text("state = 'active'"), postgresql_where=sa.text("state = 'active'"),
    )


def downgrade() -> None:
    op.drop_index("uq_leases_one_active_per_robot", table_name="leases")
    with op.batch_alter_table("leases") as batch:
        batch.drop_column("attempt_counted")
        batch.drop_column("restart_graces")
