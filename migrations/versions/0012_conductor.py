"""The conductor: a robot's request marks its run as due, the conductor advances it

Revision ID: 0012
Revises: 0011
Create Date: 2026-12-23

Issue 25: lease, heartbeat, result and failure only record what the robot
said.  ``runs.due_at`` says since when a run has something for the conductor
to do (settled results to tell, a batch to breed); the conductor clears it in
the same transaction as the work.  ``trials.awaiting_conductor`` marks a
result whose per-trial rules (twins sharing it, a robot's drift calibration)
have not been applied yet.  Runs and trials from before this revision were
advanced inside the robots' requests: nothing of theirs waits.

The optimizer's state grows by rows: ``optimizer_ops`` holds every ask and
tell after the snapshot in ``runs.optimizer_state`` (as of operation
``runs.optimizer_snapshot_seq``); a run from before has its whole state
there and no operations.
"""
from alembic import op
import sqlalchemy as sa

revision = "0012"
down_revision = "0011"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("runs", sa.Column("optimizer_seq", sa.Integer(), nullable=False, server_default="0"))
    op.add_column("runs", sa.Column("optimizer_snapshot_seq", sa.Integer(), nullable=False, server_default="0"))
    op.create_table(
        "optimizer_ops",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("run_id", sa.Integer(), sa.ForeignKey("runs.id"), nullable=False),
        sa.Column("seq", sa.Integer(), nullable=False),
        sa.Column("op", sa.JSON(), nullable=False),
        sa.UniqueConstraint("run_id", "seq", name="uq_optimizer_ops_run_seq"),
    )
    op.add_column("runs", sa.Column("due_at", sa.DateTime(timezone=True), nullable=True))
    op.add_column("trials", sa.Column("awaiting_conductor", sa.Boolean(), nullable=False, server_default=sa.false()))
    op.create_index(
        "ix_trials_awaiting_conductor",
        "trials",
        ["run_id"],
        sqlite_where=sa.text("awaiting_conductor"),
        postgresql_where=sa.text("awaiting_conductor"),
    )


def downgrade() -> None:
    op.drop_table("optimizer_ops")
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("optimizer_snapshot_seq")
        batch.drop_column("optimizer_seq")
    op.drop_index("ix_trials_awaiting_conductor", table_name="trials")
    with op.batch_alter_table("trials") as batch:
        batch.drop_column("awaiting_conductor")
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("due_at")
