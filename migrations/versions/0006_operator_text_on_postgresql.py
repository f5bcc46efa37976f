"""individuals.operator without a length limit on PostgreSQL

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-17

A steady-state FSM offspring's operator names every mutation applied to it
("crossover+insert-state+delete-state+add-prioritized-state+add-transition+
delete-transition+parametric" is 101 characters), longer than the 64 the
column allowed.  SQLite never enforces a VARCHAR length, so only PostgreSQL
refused the row: the result that bred the offspring failed with a 500 and
the run could not go on.  PostgreSQL's column becomes TEXT (no table
rewrite); SQLite's is left as it is, since changing its declared type would
mean rebuilding the table with its foreign keys switched off, for no change
in what it stores.
"""
from alembic import op
import sqlalchemy as sa

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.alter_column("individuals", "operator", existing_type=sa.String(64), type_=sa.Text(), existing_nullable=False)


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.alter_column("individuals", "operator", existing_type=sa.Text(), type_=sa.String(64), existing_nullable=False,
                        postgresql_using="left(operator, 64)")
