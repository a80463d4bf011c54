"""server-held tasks; sessions name their task and count their stored bytes; per-fleet quota overrides;
step observations that retention has emptied

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-25

A task is the truth an episode is scored against (instruction, environment version, reference path or goal),
registered by a fleet's admin; a session that names one is scored by the server against it, and only such
experience is `server_scored`. Existing sessions have no task.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "tasks",
        sa.Column("fleet_id", sa.String(length=24), server_default="default", nullable=False),
        sa.Column("id", sa.String(length=200), nullable=False),
        sa.Column("instruction", sa.Text(), nullable=False),
        sa.Column("environment_id", sa.String(length=200), nullable=False),
        sa.Column("environment_version", sa.Integer(), nullable=False),
        sa.Column("reference_path", sa.JSON(), nullable=True),
        sa.Column("goal", sa.String(length=200), nullable=False),
        sa.Column("created_by", sa.String(length=100), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("fleet_id", "id", name=op.f("pk_tasks")),
    )
    with op.batch_alter_table("sessions", schema=None) as batch_op:
        batch_op.add_column(sa.Column("task_id", sa.String(length=200), nullable=True))
        batch_op.add_column(sa.Column("stored_bytes", sa.BigInteger(), server_default="0", nullable=False))
    with op.batch_alter_table("fleets", schema=None) as batch_op:
        batch_op.add_column(sa.Column("quotas", sa.JSON(), nullable=True))
    with op.batch_alter_table("steps", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("observation_expired", sa.Boolean(), server_default=sa.false(), nullable=False)
        )
        batch_op.create_index("ix_steps_observation_expired_id", ["observation_expired", "id"], unique=False)


def downgrade() -> None:
    with op.batch_alter_table("steps", schema=None) as batch_op:
        batch_op.drop_index("ix_steps_observation_expired_id")
        batch_op.drop_column("observation_expired")
    with op.batch_alter_table("fleets", schema=None) as batch_op:
        batch_op.drop_column("quotas")
    with op.batch_alter_table("sessions", schema=None) as batch_op:
        batch_op.drop_column("stored_bytes")
        batch_op.drop_column("task_id")
    op.drop_table("tasks")
