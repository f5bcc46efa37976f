"""surrogate: predicted fitness and error, measurements behind a fitness

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-12
"""
from alembic import op
import sqlalchemy as sa

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("individuals", schema=None) as batch_op:
        batch_op.add_column(sa.Column("fitness_trials", sa.Integer(), nullable=False, server_default="0"))
        batch_op.add_column(sa.Column("predicted_fitness", sa.Float(), nullable=True))
        batch_op.add_column(sa.Column("predicted_error", sa.Float(), nullable=True))
    # Rows written before this revision carry one real trial each when evaluated.
    op.execute("UPDATE individuals SET fitness_trials = 1 WHERE fitness_source = 'real'")


def downgrade() -> None:
    with op.batch_alter_table("individuals", schema=None) as batch_op:
        batch_op.drop_column("predicted_error")
        batch_op.drop_column("predicted_fitness")
        batch_op.drop_column("fitness_trials")
