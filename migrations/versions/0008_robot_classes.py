"""Robot classes (hardware or simulated), revoked robots, and runs that accept only some robots

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-17

A daemon whose backend is a simulator was accepted for a hardware robot's
token and its numbers were stored as real measurements (issue 14).  Every
robot now has a class; robots registered before this migration are
hardware, as the issue's default says.  A run may require a class
(runs.robot_class) and an allow-list (runs.robots_restricted, run_robots);
runs from before require neither, as before.
"""
from alembic import op
import sqlalchemy as sa

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # Plain ADD COLUMN, no batch: on SQLite a batch rebuilds the table, and
    # dropping runs fails its foreign keys in a database with trials.
    op.add_column("robots", sa.Column("robot_class", sa.String(16), nullable=False, server_default="hardware"))
    op.add_column("robots", sa.Column("revoked_at", sa.DateTime(timezone=True), nullable=True))
    op.add_column("runs", sa.Column("robot_class", sa.String(16), nullable=True))
    op.add_column("runs", sa.Column("robots_restricted", sa.Boolean(), nullable=False, server_default=sa.false()))
    op.create_table(
        "run_robots",
        sa.Column("run_id", sa.Integer(), sa.ForeignKey("runs.id"), primary_key=True),
        sa.Column("robot_id", sa.Integer(), sa.ForeignKey("robots.id"), primary_key=True),
    )


def downgrade() -> None:
    op.drop_table("run_robots")
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("robots_restricted")
        batch.drop_column("robot_class")
    with op.batch_alter_table("robots") as batch:
        batch.drop_column("revoked_at")
        batch.drop_column("robot_class")
