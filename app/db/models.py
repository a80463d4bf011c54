"""SQL schema: fleets and their keys; sessions, steps, environments, jobs, events, experiences and their history,
each carrying the fleet it belongs to."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy import false as sa_false
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

from app.core.fleet import DEFAULT_FLEET

NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """Timestamps stored as UTC and always returned timezone-aware (SQLite keeps no zone)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            value = value.replace(tzinfo=UTC)
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)
    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON, datetime: UTCDateTime}


def fleet_column(*, primary_key: bool = False, index: bool = True) -> Mapped[str]:
    """The fleet a row belongs to; rows from before fleets existed belong to the default fleet."""
    return mapped_column(
        String(24),
        primary_key=primary_key,
        index=index and not primary_key,
        default=DEFAULT_FLEET,
        server_default=DEFAULT_FLEET,
    )


class FleetRow(Base):
    """A tenant: its keys, sessions, environments, events and experiences are invisible to every other fleet."""

    __tablename__ = "fleets"

    id: Mapped[str] = mapped_column(String(24), primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    # Which new experiences land active in this fleet ("verified" / "open"); None: SEVLN_EXPERIENCE_ADMISSION.
    admission: Mapped[str | None] = mapped_column(String(16))
    # The operator's overrides of the server's per-fleet quotas ({"sessions": n, ...}); None: the defaults.
    quotas: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    created_by: Mapped[str] = mapped_column(String(100))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class ApiKeyRow(Base):
    """An API key created through the API: only its SHA-256 is stored; `revoked_at` ends it."""

    __tablename__ = "api_keys"

    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    fleet_id: Mapped[str] = mapped_column(ForeignKey("fleets.id", ondelete="CASCADE"), index=True)
    role: Mapped[str] = mapped_column(String(16))
    label: Mapped[str] = mapped_column(String(200))
    key_hash: Mapped[str] = mapped_column(String(64), unique=True)
    fingerprint: Mapped[str] = mapped_column(String(10))
    created_by: Mapped[str] = mapped_column(String(100))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    rotated_at: Mapped[datetime | None]
    revoked_at: Mapped[datetime | None]


class SessionRow(Base):
    """One navigation episode; `state` is the agent's EpisodeState (map included) after the latest step."""

    __tablename__ = "sessions"

    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    fleet_id: Mapped[str] = fleet_column()
    status: Mapped[str] = mapped_column(String(16), index=True)
    instruction: Mapped[str] = mapped_column(Text)
    environment_id: Mapped[str | None] = mapped_column(String(200), index=True)
    # The version of the environment's graph the session was scored on at finish.
    environment_version: Mapped[int | None] = mapped_column(Integer)
    external_id: Mapped[str | None] = mapped_column(String(200))
    config: Mapped[dict[str, Any]]
    meta: Mapped[dict[str, Any]] = mapped_column("metadata", JSON)
    landmarks: Mapped[list[Any]]
    retrieved: Mapped[list[Any]]
    retrieval_note: Mapped[str | None] = mapped_column(Text)
    state: Mapped[dict[str, Any]]
    step_count: Mapped[int] = mapped_column(Integer, default=0)
    last_seq: Mapped[int] = mapped_column(Integer, default=0)
    metrics: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    feedback: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    reference_path: Mapped[list[Any] | None] = mapped_column(JSON)
    # The server-held task the session runs (scored against it at finish; its environment version is pinned).
    task_id: Mapped[str | None] = mapped_column(String(200))
    # Bytes the session stores (its metadata, each step's observation and response), against SEVLN_QUOTA_BYTES.
    stored_bytes: Mapped[int] = mapped_column(BigInteger, default=0, server_default="0")
    created_by: Mapped[str | None] = mapped_column(String(100))
    # The walk past the stop the robot was asked for (app/core/walking_on.PastStopWalk; config.look_past_stop).
    past_stop_walk: Mapped[dict[str, Any] | None] = mapped_column(JSON, deferred=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow, index=True)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow)
    stopped_at: Mapped[datetime | None]
    finished_at: Mapped[datetime | None]


class StepRow(Base):
    """One decided step; `response` is the exact body returned, replayed on an idempotent retry."""

    __tablename__ = "steps"
    __table_args__ = (
        UniqueConstraint("session_id", "step_index"),
        Index("ix_steps_observation_expired_id", "observation_expired", "id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.id", ondelete="CASCADE"))
    step_index: Mapped[int]
    viewpoint_id: Mapped[str] = mapped_column(String(200))
    observation: Mapped[dict[str, Any]]
    # True once SEVLN_STEP_OBSERVATION_RETENTION_DAYS replaced the observation by {"expired": true}
    observation_expired: Mapped[bool] = mapped_column(Boolean, default=False, server_default=sa_false())
    decision: Mapped[dict[str, Any]]
    response: Mapped[dict[str, Any]]
    done: Mapped[bool] = mapped_column(Boolean)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class EnvironmentRow(Base):
    """A registered navigation graph (contract wire form), at its current version."""

    __tablename__ = "environments"

    fleet_id: Mapped[str] = fleet_column(primary_key=True)
    id: Mapped[str] = mapped_column(String(200), primary_key=True)
    version: Mapped[int] = mapped_column(Integer, default=1, server_default="1")
    nodes: Mapped[list[Any]]
    edges: Mapped[list[Any]]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow)


class EnvironmentVersionRow(Base):
    """Every graph an environment ever had, so a past session's metrics can be recomputed on its version."""

    __tablename__ = "environment_versions"

    fleet_id: Mapped[str] = mapped_column(String(24), primary_key=True)
    environment_id: Mapped[str] = mapped_column(String(200), primary_key=True)
    version: Mapped[int] = mapped_column(Integer, primary_key=True)
    nodes: Mapped[list[Any]]
    edges: Mapped[list[Any]]
    created_by: Mapped[str] = mapped_column(String(100))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class TaskRow(Base):
    """The truth an episode is scored against, held by the server: registered by a fleet's admin on a version of
    an environment an admin registered. `goal` is the reference path's last place when there is a path."""

    __tablename__ = "tasks"

    fleet_id: Mapped[str] = fleet_column(primary_key=True)
    id: Mapped[str] = mapped_column(String(200), primary_key=True)
    instruction: Mapped[str] = mapped_column(Text)
    environment_id: Mapped[str] = mapped_column(String(200))
    environment_version: Mapped[int] = mapped_column(Integer)
    reference_path: Mapped[list[Any] | None] = mapped_column(JSON)
    goal: Mapped[str] = mapped_column(String(200))
    created_by: Mapped[str] = mapped_column(String(100))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow)


class JobRow(Base):
    """A background job leased from SQL: `lease_until` expiry lets another worker take it over."""

    __tablename__ = "jobs"
    __table_args__ = (Index("ix_jobs_status_lease", "status", "lease_until"),)

    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    kind: Mapped[str] = mapped_column(String(32))
    fleet_id: Mapped[str] = fleet_column(index=False)
    status: Mapped[str] = mapped_column(String(16))
    session_id: Mapped[str | None] = mapped_column(ForeignKey("sessions.id", ondelete="CASCADE"), index=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=3)
    lease_until: Mapped[datetime | None]
    leased_by: Mapped[str | None] = mapped_column(String(100))
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(default=utcnow, index=True)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow)
    finished_at: Mapped[datetime | None]


class EventRow(Base):
    """A state change of a session; `seq` is monotonic per session, `id` global (for replay of all streams)."""

    __tablename__ = "events"
    __table_args__ = (UniqueConstraint("session_id", "seq"), Index("ix_events_fleet_id_id", "fleet_id", "id"))

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    fleet_id: Mapped[str] = fleet_column(index=False)
    session_id: Mapped[str] = mapped_column(String(40))
    seq: Mapped[int]
    type: Mapped[str] = mapped_column(String(40))
    ts: Mapped[datetime] = mapped_column(default=utcnow)
    data: Mapped[dict[str, Any]]


class ExperienceRow(Base):
    """The system of record for an experience; `body` is the full Experience, columns serve filters."""

    __tablename__ = "experiences"

    fleet_id: Mapped[str] = fleet_column(primary_key=True)
    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    status: Mapped[str] = mapped_column(String(16), index=True)
    version: Mapped[int] = mapped_column(Integer)
    instruction: Mapped[str] = mapped_column(Text)
    landmark_tags: Mapped[str] = mapped_column(Text)
    environment_id: Mapped[str | None] = mapped_column(String(200), index=True)
    source_session_id: Mapped[str | None] = mapped_column(String(40), index=True)
    body: Mapped[dict[str, Any]]
    created_at: Mapped[datetime] = mapped_column(index=True)
    updated_at: Mapped[datetime]


class ExperienceHistoryRow(Base):
    """Who did what to an experience, and when; kept after the experience itself is deleted."""

    __tablename__ = "experience_history"

    __table_args__ = (Index("ix_experience_history_fleet_experience", "fleet_id", "experience_id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    fleet_id: Mapped[str] = fleet_column(index=False)
    experience_id: Mapped[str] = mapped_column(String(64))
    version: Mapped[int] = mapped_column(Integer)
    action: Mapped[str] = mapped_column(String(16))
    actor: Mapped[str] = mapped_column(String(100))
    at: Mapped[datetime] = mapped_column(default=utcnow)
    changes: Mapped[dict[str, Any]]
    snapshot: Mapped[dict[str, Any] | None] = mapped_column(JSON)


class ExperienceOutboxRow(Base):
    """An experience whose index entry may lag its SQL row: added in the transaction of the change, removed
    once the index holds what SQL holds (docs/service.md, "Record first, index second")."""

    __tablename__ = "experience_outbox"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    fleet_id: Mapped[str] = fleet_column(index=False)
    experience_id: Mapped[str] = mapped_column(String(64), index=True)
    at: Mapped[datetime] = mapped_column(default=utcnow)
