"""optimizer seam: run direction, candidate number and batch, told flag; GA state in the new form

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-16

Runs written before this revision are bit-string GA runs, maximised.  Their
individuals get number = their place in (generation, index) order and batch
= the number of their generation's first individual; every generation before
the run's current one has been told.  The GA's stored state is rewritten in
the new form (the evaluated parents of the last generation told, the
generation out waiting), so a run in progress carries on breeding exactly
what it would have bred.
"""
from alembic import op
import sqlalchemy as sa

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # Plain ADD COLUMNs: a batch rebuild of individuals would trip the foreign keys that point at it.
    op.add_column("runs", sa.Column("direction", sa.Enum("maximize", "minimize", name="direction", native_enum=False, length=16), nullable=False, server_default="maximize"))
    op.add_column("individuals", sa.Column("number", sa.Integer(), nullable=False, server_default="0"))
    op.add_column("individuals", sa.Column("batch", sa.Integer(), nullable=False, server_default="0"))
    op.add_column("individuals", sa.Column("told", sa.Boolean(), nullable=False, server_default=sa.false()))
    _backfill(op.get_bind())
    # Unique indexes, not constraints: SQLite would have to rebuild the table
    # for a constraint, and other tables' foreign keys point at it.
    op.create_index("uq_individuals_run_number", "individuals", ["run_id", "number"], unique=True)
    op.create_index("ix_individuals_run_batch", "individuals", ["run_id", "batch"], unique=False)


def _backfill(bind) -> None:
    runs = bind.execute(sa.text("SELECT id, generation, optimizer_state, state FROM runs")).all()
    for run_id, current, state, run_state in runs:
        rows = bind.execute(
            sa.text("SELECT id, generation, index_in_generation, genome, status, fitness FROM individuals WHERE run_id = :r ORDER BY generation, index_in_generation"),
            {"r": run_id},
        ).all()
        first_of: dict[int, int] = {}
        for number, (ind_id, generation, _index, _genome, _status, _fitness) in enumerate(rows):
            first_of.setdefault(generation, number)
            told = generation < current
            bind.execute(
                sa.text("UPDATE individuals SET number = :n, batch = :b, told = :t WHERE id = :i"),
                {"n": number, "b": first_of[generation], "t": told, "i": ind_id},
            )
        _rewrite_ga_state(bind, run_id, current, state, rows, run_state)


def _rewrite_ga_state(bind, run_id, current, state, rows, run_state) -> None:
    import json

    state = json.loads(state) if isinstance(state, str) else state
    if not state or "settings" in state:
        return
    numbered = list(enumerate(rows))
    parents = [
        [number, genome, fitness]
        for number, (_i, generation, _x, genome, status, fitness) in numbered
        if generation == current - 1 and status == "evaluated" and fitness is not None
    ]
    waiting = [[number, genome] for number, (_i, generation, _x, genome, _s, _f) in numbered if generation == current]
    finished = run_state in ("completed", "cancelled", "failed")
    new = {
        "optimizer": "bitstring-ga",
        "settings": state["config"],
        "genome_bits": state["genome_bits"],
        "direction": "maximize",
        "seed": state["seed"],
        "generation": current,
        "next_number": len(rows),
        "waiting": [] if finished else waiting,
        "told": {},
        "parents": parents,
        "stop": {"message": "run ended before the optimizer seam", "failed": False} if finished else None,
    }
    bind.execute(sa.text("UPDATE runs SET optimizer_state = :s WHERE id = :r"), {"s": json.dumps(new), "r": run_id})


def downgrade() -> None:
    op.drop_index("ix_individuals_run_batch", table_name="individuals")
    op.drop_index("uq_individuals_run_number", table_name="individuals")
    with op.batch_alter_table("individuals", schema=None) as batch_op:
        batch_op.drop_column("told")
        batch_op.drop_column("batch")
        batch_op.drop_column("number")
    with op.batch_alter_table("runs", schema=None) as batch_op:
        batch_op.drop_column("direction")
