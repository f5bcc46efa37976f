"""noise-aware evolution: why each individual exists, the run service's noise phases, trials pinned to a robot

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-16

Every individual written before this revision was asked for by the
optimizer (purpose ``search``).  ``runs.noise_state`` starts empty: runs
written before it have no ``noise`` key in their config, which the run
service reads as the preset ``off``, the seed's behaviour.
"""
from alembic import op
import sqlalchemy as sa

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column(
        "individuals",
        sa.Column("purpose", sa.Enum("search", "remeasure", "race", "reference", name="individualpurpose", native_enum=False, length=16), nullable=False, server_default="search"),
    )
    op.add_column("runs", sa.Column("noise_state", sa.JSON(), nullable=True))
    # A plain column without a foreign-key constraint: SQLite cannot add one without rebuilding the table.
    op.add_column("trials", sa.Column("pinned_robot_id", sa.Integer(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        batch.drop_column("pinned_robot_id")
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("noise_state")
    with op.batch_alter_table("individuals") as batch:
        batch.drop_column("purpose")
