"""Tasks of a fleet, keyed by (fleet, id)."""

from __future__ import annotations

from collections.abc import Sequence

from sqlalchemy import select
from sqlalchemy.ext.asyncio import AsyncSession

from app.db.models import TaskRow
from app.services.paging import after_cursor


async def get(db: AsyncSession, fleet: str, task_id: str, *, for_update: bool = False) -> TaskRow | None:
    return await db.get(TaskRow, (fleet, task_id), with_for_update=for_update)


async def page(
    db: AsyncSession, *, fleet: str, environment_id: str | None, limit: int, cursor: str | None
) -> Sequence[TaskRow]:
    stmt = select(TaskRow).where(TaskRow.fleet_id == fleet)
    if environment_id:
        stmt = stmt.where(TaskRow.environment_id == environment_id)
    stmt = after_cursor(stmt, TaskRow.created_at, TaskRow.id, cursor).limit(limit)
    return (await db.execute(stmt)).scalars().all()
