"""initial schema

Revision ID: 0001
Revises: (none)
Create Date: 2026-12-12
"""
from alembic import op
import sqlalchemy as sa


revision = '0001'
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table('robots',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('name', sa.String(length=100), nullable=False),
    sa.Column('kind', sa.String(length=64), nullable=False),
    sa.Column('token_hash', sa.String(length=64), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('last_seen_at', sa.DateTime(timezone=True), nullable=True),
    sa.PrimaryKeyConstraint('id'),
    sa.UniqueConstraint('name'),
    sa.UniqueConstraint('token_hash')
    )
    op.create_table('runs',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('name', sa.String(length=200), nullable=False),
    sa.Column('robot_kind', sa.String(length=64), nullable=False),
    sa.Column('optimizer', sa.String(length=32), nullable=False),
    sa.Column('config', sa.JSON(), nullable=False),
    sa.Column('optimizer_state', sa.JSON(), nullable=False),
    sa.Column('state', sa.Enum('running', 'paused', 'completed', 'cancelled', 'failed', name='runstate', native_enum=False, length=16), nullable=False),
    sa.Column('generation', sa.Integer(), nullable=False),
    sa.Column('seed', sa.Integer(), nullable=False),
    sa.Column('trial_seconds', sa.Float(), nullable=False),
    sa.Column('target_fitness', sa.Float(), nullable=True),
    sa.Column('end_reason', sa.Text(), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('updated_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('finished_at', sa.DateTime(timezone=True), nullable=True),
    sa.PrimaryKeyConstraint('id')
    )
    op.create_table('individuals',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('run_id', sa.Integer(), nullable=False),
    sa.Column('generation', sa.Integer(), nullable=False),
    sa.Column('index_in_generation', sa.Integer(), nullable=False),
    sa.Column('genome', sa.Text(), nullable=False),
    sa.Column('parent_a_id', sa.Integer(), nullable=True),
    sa.Column('parent_b_id', sa.Integer(), nullable=True),
    sa.Column('operator', sa.String(length=64), nullable=False),
    sa.Column('status', sa.Enum('pending', 'evaluated', 'given_up', name='individualstatus', native_enum=False, length=16), nullable=False),
    sa.Column('fitness', sa.Float(), nullable=True),
    sa.Column('fitness_source', sa.Enum('real', 'predicted', name='fitnesssource', native_enum=False, length=16), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['parent_a_id'], ['individuals.id'], ),
    sa.ForeignKeyConstraint(['parent_b_id'], ['individuals.id'], ),
    sa.ForeignKeyConstraint(['run_id'], ['runs.id'], ),
    sa.PrimaryKeyConstraint('id'),
    sa.UniqueConstraint('run_id', 'generation', 'index_in_generation')
    )
    with op.batch_alter_table('individuals', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_individuals_run_id'), ['run_id'], unique=False)

    op.create_table('trials',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('run_id', sa.Integer(), nullable=False),
    sa.Column('individual_id', sa.Integer(), nullable=False),
    sa.Column('robot_kind', sa.String(length=64), nullable=False),
    sa.Column('state', sa.Enum('queued', 'leased', 'done', 'failed', 'cancelled', name='trialstate', native_enum=False, length=16), nullable=False),
    sa.Column('attempt', sa.Integer(), nullable=False),
    sa.Column('max_attempts', sa.Integer(), nullable=False),
    sa.Column('robot_id', sa.Integer(), nullable=True),
    sa.Column('lease_deadline', sa.DateTime(timezone=True), nullable=True),
    sa.Column('trial_seed', sa.Integer(), nullable=False),
    sa.Column('trial_seconds', sa.Float(), nullable=False),
    sa.Column('replaces_trial_id', sa.Integer(), nullable=True),
    sa.Column('fitness', sa.Float(), nullable=True),
    sa.Column('raw_result', sa.JSON(), nullable=True),
    sa.Column('failure_reason', sa.Text(), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('leased_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('finished_at', sa.DateTime(timezone=True), nullable=True),
    sa.ForeignKeyConstraint(['individual_id'], ['individuals.id'], ),
    sa.ForeignKeyConstraint(['replaces_trial_id'], ['trials.id'], ),
    sa.ForeignKeyConstraint(['robot_id'], ['robots.id'], ),
    sa.ForeignKeyConstraint(['run_id'], ['runs.id'], ),
    sa.PrimaryKeyConstraint('id')
    )
    with op.batch_alter_table('trials', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_trials_individual_id'), ['individual_id'], unique=False)
        batch_op.create_index(batch_op.f('ix_trials_run_id'), ['run_id'], unique=False)
        batch_op.create_index('ix_trials_state_kind', ['state', 'robot_kind'], unique=False)

    op.create_table('leases',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('trial_id', sa.Integer(), nullable=False),
    sa.Column('robot_id', sa.Integer(), nullable=False),
    sa.Column('attempt', sa.Integer(), nullable=False),
    sa.Column('state', sa.Enum('active', 'completed', 'failed', 'expired', name='leasestate', native_enum=False, length=16), nullable=False),
    sa.Column('granted_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('deadline', sa.DateTime(timezone=True), nullable=False),
    sa.Column('last_heartbeat_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('progress', sa.JSON(), nullable=True),
    sa.Column('ended_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('result_digest', sa.String(length=64), nullable=True),
    sa.Column('failure_reason', sa.Text(), nullable=True),
    sa.ForeignKeyConstraint(['robot_id'], ['robots.id'], ),
    sa.ForeignKeyConstraint(['trial_id'], ['trials.id'], ),
    sa.PrimaryKeyConstraint('id')
    )
    with op.batch_alter_table('leases', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_leases_robot_id'), ['robot_id'], unique=False)
        batch_op.create_index(batch_op.f('ix_leases_trial_id'), ['trial_id'], unique=False)

    op.create_table('trial_events',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('run_id', sa.Integer(), nullable=False),
    sa.Column('trial_id', sa.Integer(), nullable=True),
    sa.Column('lease_id', sa.Integer(), nullable=True),
    sa.Column('at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('event', sa.String(length=32), nullable=False),
    sa.Column('detail', sa.JSON(), nullable=True),
    sa.ForeignKeyConstraint(['lease_id'], ['leases.id'], ),
    sa.ForeignKeyConstraint(['run_id'], ['runs.id'], ),
    sa.ForeignKeyConstraint(['trial_id'], ['trials.id'], ),
    sa.PrimaryKeyConstraint('id')
    )
    with op.batch_alter_table('trial_events', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_trial_events_run_id'), ['run_id'], unique=False)
        batch_op.create_index(batch_op.f('ix_trial_events_trial_id'), ['trial_id'], unique=False)



def downgrade() -> None:
    with op.batch_alter_table('trial_events', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_trial_events_trial_id'))
        batch_op.drop_index(batch_op.f('ix_trial_events_run_id'))

    op.drop_table('trial_events')
    with op.batch_alter_table('leases', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_leases_trial_id'))
        batch_op.drop_index(batch_op.f('ix_leases_robot_id'))

    op.drop_table('leases')
    with op.batch_alter_table('trials', schema=None) as batch_op:
        batch_op.drop_index('ix_trials_state_kind')
        batch_op.drop_index(batch_op.f('ix_trials_run_id'))
        batch_op.drop_index(batch_op.f('ix_trials_individual_id'))

    op.drop_table('trials')
    with op.batch_alter_table('individuals', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_individuals_run_id'))

    op.drop_table('individuals')
    op.drop_table('runs')
    op.drop_table('robots')
