"""fleets and API keys; every row carries its fleet; environment graphs keep their versions

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15

Existing rows join the `default` fleet (the fleet of a bootstrap key written without `@fleet`). Environments and
experiences are keyed by (fleet, id), so two fleets may use the same ids (an export of one imports into another).
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

DEFAULT = "default"


def _fleet() -> sa.Column[str]:
    return sa.Column("fleet_id", sa.String(length=24), server_default=DEFAULT, nullable=False)


def upgrade() -> None:
    op.create_table(
        "fleets",
        sa.Column("id", sa.String(length=24), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("admission", sa.String(length=16), nullable=True),
        sa.Column("created_by", sa.String(length=100), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_fleets")),
    )
    op.execute(
        "INSERT INTO fleets (id, name, created_by, created_at) "
        "VALUES ('default', 'Default fleet', 'migration', CURRENT_TIMESTAMP)"
    )
    op.create_table(
        "api_keys",
        sa.Column("id", sa.String(length=40), nullable=False),
        sa.Column("fleet_id", sa.String(length=24), nullable=False),
        sa.Column("role", sa.String(length=16), nullable=False),
        sa.Column("label", sa.String(length=200), nullable=False),
        sa.Column("key_hash", sa.String(length=64), nullable=False),
        sa.Column("fingerprint", sa.String(length=10), nullable=False),
        sa.Column("created_by", sa.String(length=100), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("rotated_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("revoked_at", sa.DateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(
            ["fleet_id"], ["fleets.id"], name=op.f("fk_api_keys_fleet_id_fleets"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_api_keys")),
        sa.UniqueConstraint("key_hash", name=op.f("uq_api_keys_key_hash")),
    )
    with op.batch_alter_table("api_keys", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_api_keys_fleet_id"), ["fleet_id"], unique=False)

    with op.batch_alter_table("sessions", schema=None) as batch_op:
        batch_op.add_column(_fleet())
        batch_op.create_index(batch_op.f("ix_sessions_fleet_id"), ["fleet_id"], unique=False)
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.add_column(_fleet())
    with op.batch_alter_table("events", schema=None) as batch_op:
        batch_op.add_column(_fleet())
        batch_op.create_index("ix_events_fleet_id_id", ["fleet_id", "id"], unique=False)
    with op.batch_alter_table("experience_outbox", schema=None) as batch_op:
        batch_op.add_column(_fleet())
    with op.batch_alter_table("experience_history", schema=None) as batch_op:
        batch_op.add_column(_fleet())
        batch_op.drop_index(batch_op.f("ix_experience_history_experience_id"))
        batch_op.create_index(
            "ix_experience_history_fleet_experience", ["fleet_id", "experience_id"], unique=False
        )
    for table in ("environments", "experiences"):
        with op.batch_alter_table(table, schema=None, recreate="always") as batch_op:
            batch_op.add_column(_fleet())
            if table == "environments":
                batch_op.add_column(sa.Column("version", sa.Integer(), server_default="1", nullable=False))
            batch_op.drop_constraint(f"pk_{table}", type_="primary")
            batch_op.create_primary_key(f"pk_{table}", ["fleet_id", "id"])
    with op.batch_alter_table("sessions", schema=None) as batch_op:
        batch_op.add_column(sa.Column("environment_version", sa.Integer(), nullable=True))
    op.create_table(
        "environment_versions",
        sa.Column("fleet_id", sa.String(length=24), nullable=False),
        sa.Column("environment_id", sa.String(length=200), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("nodes", sa.JSON(), nullable=False),
        sa.Column("edges", sa.JSON(), nullable=False),
        sa.Column("created_by", sa.String(length=100), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint(
            "fleet_id", "environment_id", "version", name=op.f("pk_environment_versions")
        ),
    )
    op.execute(
        "INSERT INTO environment_versions (fleet_id, environment_id, version, nodes, edges, created_by, "
        "created_at) SELECT fleet_id, id, version, nodes, edges, 'migration', updated_at FROM environments"
    )


def downgrade() -> None:
    op.drop_table("environment_versions")
    with op.batch_alter_table("sessions", schema=None) as batch_op:
        batch_op.drop_column("environment_version")
    for table in ("experiences", "environments"):
        with op.batch_alter_table(table, schema=None, recreate="always") as batch_op:
            batch_op.drop_constraint(f"pk_{table}", type_="primary")
            batch_op.create_primary_key(f"pk_{table}", ["id"])
            batch_op.drop_column("fleet_id")
            if table == "environments":
                batch_op.drop_column("version")
    with op.batch_alter_table("experience_history", schema=None) as batch_op:
        batch_op.drop_index("ix_experience_history_fleet_experience")
        batch_op.create_index(
            batch_op.f("ix_experience_history_experience_id"), ["experience_id"], unique=False
        )
        batch_op.drop_column("fleet_id")
    with op.batch_alter_table("experience_outbox", schema=None) as batch_op:
        batch_op.drop_column("fleet_id")
    with op.batch_alter_table("events", schema=None) as batch_op:
        batch_op.drop_index("ix_events_fleet_id_id")
        batch_op.drop_column("fleet_id")
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_column("fleet_id")
    with op.batch_alter_table("sessions", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_sessions_fleet_id"))
        batch_op.drop_column("fleet_id")
    with op.batch_alter_table("api_keys", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_api_keys_fleet_id"))
    op.drop_table("api_keys")
    op.drop_table("fleets")
