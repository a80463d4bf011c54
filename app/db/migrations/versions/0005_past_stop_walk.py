"""a session's walk past its stop, for learning

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-25

A session on a server-held task whose policy stops may ask its robot to walk on a few places
(`config.look_past_stop`); the walk in progress (the walking policy's state and the places judged so far) is
kept beside the episode's own state, which it never changes. Existing sessions have none.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("sessions", schema=None) as batch_op:
        batch_op.add_column(sa.Column("past_stop_walk", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("sessions", schema=None) as batch_op:
        batch_op.drop_column("past_stop_walk")
