"""a random id for each saved optimizer state, so a live optimizer is found without reading the state

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-17

The run service keeps live optimizers in memory and used to find them by a
sha256 of the stored state, which meant decoding and re-encoding the whole
state on every tell (1.4 MB for a steady-state run of 400 FSMs: most of a
200 ms result).  Each save now writes a fresh random id beside the state.
Runs written before this revision have none: their next tell rebuilds the
optimizer from the state, as after a restart.
"""
from alembic import op
import sqlalchemy as sa

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("runs", sa.Column("optimizer_state_id", sa.String(32), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("optimizer_state_id")
