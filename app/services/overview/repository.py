"""The overview's SQL, always of one fleet: every read is bounded (newest rows by primary key, counts over
indexed columns), so the page costs the same on a store of a hundred sessions or of a million."""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime
from typing import Any

from sqlalchemy import Row, and_, false, func, or_, select
from sqlalchemy.ext.asyncio import AsyncSession
from sqlalchemy.orm import defer

from app.db.models import EventRow, ExperienceHistoryRow, JobRow, SessionRow, StepRow

# How store-size changes are read back in time: in chunks, newest first, at most HISTORY_MAX rows in all.
HISTORY_CHUNK = 1000
HISTORY_MAX = 20_000
SIZE_ACTIONS = ("created", "imported", "deleted")


async def latest_event_id(db: AsyncSession, fleet: str) -> int:
    stmt = select(func.max(EventRow.id)).where(EventRow.fleet_id == fleet)
    return int((await db.execute(stmt)).scalar_one_or_none() or 0)


async def count_by_status(db: AsyncSession, table: Any, fleet: str) -> dict[str, int]:
    """{status: rows} of one table's indexed `status` column, in one fleet."""
    stmt = select(table.status, func.count()).where(table.fleet_id == fleet).group_by(table.status)
    rows = await db.execute(stmt)
    return {str(status): int(n) for status, n in rows.all()}


async def oldest_queued_job(db: AsyncSession, fleet: str) -> datetime | None:
    stmt = select(func.min(JobRow.created_at)).where(JobRow.status == "queued", JobRow.fleet_id == fleet)
    return (await db.execute(stmt)).scalar_one_or_none()


async def active_since(db: AsyncSession, since: datetime, fleet: str) -> int:
    """Sessions of the fleet still active that changed (decided a step, or started) at or after `since`."""
    stmt = select(func.count()).where(
        SessionRow.status == "active", SessionRow.updated_at >= since, SessionRow.fleet_id == fleet
    )
    return int((await db.execute(stmt)).scalar_one())


_TOTAL_MS = StepRow.response[("server_timing", "total_ms")].as_float()
_POLICY_MS = StepRow.response[("server_timing", "policy_ms")].as_float()


async def newest_steps(db: AsyncSession, limit: int, fleet: str) -> Sequence[Row[Any]]:
    """(session_id, created_at, total_ms, policy_ms) of the fleet's newest `limit` steps, newest first (by id:
    the primary key grows with time, and a filter on created_at would have no index to stop on)."""
    stmt = (
        select(
            StepRow.session_id, StepRow.created_at, _TOTAL_MS.label("total_ms"), _POLICY_MS.label("policy_ms")
        )
        .join(SessionRow, SessionRow.id == StepRow.session_id)
        .where(SessionRow.fleet_id == fleet)
        .order_by(StepRow.id.desc())
        .limit(limit)
    )
    return (await db.execute(stmt)).all()


async def newest_finishes(db: AsyncSession, limit: int, fleet: str) -> Sequence[Row[Any]]:
    """(session_id, ts, data) of the fleet's newest `session.finished` events, newest first."""
    stmt = (
        select(EventRow.session_id, EventRow.ts, EventRow.data)
        .where(EventRow.type == "session.finished", EventRow.fleet_id == fleet)
        .order_by(EventRow.id.desc())
        .limit(limit)
    )
    return (await db.execute(stmt)).all()


async def size_changes_since(
    db: AsyncSession, since: datetime, fleet: str
) -> tuple[list[tuple[datetime, int]], bool]:
    """Changes of the store's size after `since`, newest first, as (at, +1 | -1); and whether they reach back
    to `since` (False when HISTORY_MAX rows ran out first)."""
    changes: list[tuple[datetime, int]] = []
    before: int | None = None
    while len(changes) < HISTORY_MAX:
        stmt = (
            select(ExperienceHistoryRow.id, ExperienceHistoryRow.at, ExperienceHistoryRow.action)
            .where(ExperienceHistoryRow.action.in_(SIZE_ACTIONS), ExperienceHistoryRow.fleet_id == fleet)
            .order_by(ExperienceHistoryRow.id.desc())
            .limit(HISTORY_CHUNK)
        )
        if before is not None:
            stmt = stmt.where(ExperienceHistoryRow.id < before)
        rows = (await db.execute(stmt)).all()
        for row_id, at, action in rows:
            before = row_id
            if at <= since:
                return changes, True
            changes.append((at, -1 if action == "deleted" else 1))
        if len(rows) < HISTORY_CHUNK:
            return changes, True
    return changes, False


def _failed() -> Any:
    """A finished session that did not succeed: metrics say sr 0, or a person's feedback says it failed."""
    return and_(
        SessionRow.status == "finished",
        or_(
            SessionRow.metrics["sr"].as_float() == 0.0,
            SessionRow.feedback["success"].as_boolean() == false(),
        ),
    )


async def sessions_newest_first(
    db: AsyncSession,
    *,
    fleet: str,
    status: str | None,
    outcome: str | None,
    environment_id: str | None,
    session_ids: list[str] | None,
    before: tuple[datetime, str] | None,
    limit: int,
) -> Sequence[SessionRow]:
    stmt = select(SessionRow).options(
        defer(SessionRow.state), defer(SessionRow.retrieved), defer(SessionRow.landmarks)
    )
    stmt = stmt.where(SessionRow.fleet_id == fleet)
    if status is not None:
        stmt = stmt.where(SessionRow.status == status)
    if outcome == "failed":
        stmt = stmt.where(_failed())
    if environment_id is not None:
        stmt = stmt.where(SessionRow.environment_id == environment_id)
    if session_ids is not None:
        stmt = stmt.where(SessionRow.id.in_(session_ids))
    if before is not None:
        stamp, row_id = before
        stmt = stmt.where(
            or_(SessionRow.created_at < stamp, and_(SessionRow.created_at == stamp, SessionRow.id < row_id))
        )
    stmt = stmt.order_by(SessionRow.created_at.desc(), SessionRow.id.desc()).limit(limit)
    return (await db.execute(stmt)).scalars().all()


async def latest_steps(db: AsyncSession, session_ids: list[str]) -> Sequence[Row[Any]]:
    """(session_id, step_index, viewpoint_id, response, done, created_at) of each session's latest step."""
    if not session_ids:
        return []
    stmt = (
        select(
            StepRow.session_id,
            StepRow.step_index,
            StepRow.viewpoint_id,
            StepRow.response,
            StepRow.done,
            StepRow.created_at,
        )
        .join(
            SessionRow,
            and_(SessionRow.id == StepRow.session_id, StepRow.step_index == SessionRow.step_count - 1),
        )
        .where(SessionRow.id.in_(session_ids))
    )
    return (await db.execute(stmt)).all()


async def jobs_of(db: AsyncSession, session_ids: list[str]) -> Sequence[JobRow]:
    """The jobs of these sessions, oldest first (a session has at most one reflection job)."""
    if not session_ids:
        return []
    stmt = select(JobRow).where(JobRow.session_id.in_(session_ids)).order_by(JobRow.created_at, JobRow.id)
    return (await db.execute(stmt)).scalars().all()
