"""experience outbox: experiences whose index entry may lag SQL

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "experience_outbox",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("experience_id", sa.String(length=64), nullable=False),
        sa.Column("at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_experience_outbox")),
    )
    with op.batch_alter_table("experience_outbox", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_experience_outbox_experience_id"), ["experience_id"], unique=False
        )


def downgrade() -> None:
    with op.batch_alter_table("experience_outbox", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_experience_outbox_experience_id"))
    op.drop_table("experience_outbox")
