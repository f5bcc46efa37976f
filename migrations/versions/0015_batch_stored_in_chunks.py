"""A big batch stored in chunks of transactions

Revision ID: 0015
Revises: 0014
Create Date: 2026-12-24

Issue 25: storing a 10,000-individual generation in one write transaction
held SQLite's write lock for 1.5 s, and every robot's lease waited behind
it.  A batch of more than a chunk is now stored one chunk per transaction
(server/service/batches.py).  While it is, ``runs.storing_ask_first`` is the
first candidate number of the ask being stored and ``runs.storing_ask_count``
how many candidates it gave; both are cleared with the last chunk.  A
conductor that finds them set after a crash asks the rebuilt optimizer again
for the same candidates and stores the rest.
"""
from alembic import op
import sqlalchemy as sa

revision = "0015"
down_revision = "0014"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("runs", sa.Column("storing_ask_first", sa.Integer(), nullable=True))
    op.add_column("runs", sa.Column("storing_ask_count", sa.Integer(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("storing_ask_count")
        batch.drop_column("storing_ask_first")
