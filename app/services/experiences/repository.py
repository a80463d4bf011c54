"""Experiences (system of record) and their history."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import insert, select
from sqlalchemy.ext.asyncio import AsyncSession

from app.db.models import ExperienceHistoryRow, ExperienceRow
from app.services.paging import after_cursor


def landmark_tags(landmarks: Sequence[str]) -> str:
    """`|a|b|` so a landmark filter is a portable LIKE."""
    return "|" + "|".join(lm.strip().lower() for lm in landmarks) + "|" if landmarks else ""


async def get(db: AsyncSession, experience_id: str, *, for_update: bool = False) -> ExperienceRow | None:
    stmt = select(ExperienceRow).where(ExperienceRow.id == experience_id)
    if for_update:
        stmt = stmt.with_for_update()
    return (await db.execute(stmt)).scalar_one_or_none()


async def get_many(db: AsyncSession, ids: Sequence[str], *, chunk: int = 500) -> dict[str, ExperienceRow]:
    """Rows for these ids (locked for update where the database supports it), by id."""
    found: dict[str, ExperienceRow] = {}
    for start in range(0, len(ids), chunk):
        stmt = select(ExperienceRow).where(ExperienceRow.id.in_(ids[start : start + chunk])).with_for_update()
        found.update({row.id: row for row in (await db.execute(stmt)).scalars()})
    return found


async def versions(db: AsyncSession, ids: Sequence[str], *, chunk: int = 500) -> dict[str, int]:
    """The stored version of each of these ids that exists (a plain read: no lock, no bodies)."""
    found: dict[str, int] = {}
    for start in range(0, len(ids), chunk):
        stmt = select(ExperienceRow.id, ExperienceRow.version).where(
            ExperienceRow.id.in_(ids[start : start + chunk])
        )
        found.update({row_id: version for row_id, version in (await db.execute(stmt)).all()})
    return found


async def insert_many(
    db: AsyncSession, rows: Sequence[dict[str, Any]], history: Sequence[dict[str, Any]]
) -> None:
    """New experience rows and their history rows in two multi-row INSERTs (no ORM objects: an import batch
    costs the event loop a few milliseconds, not a flush of a thousand objects)."""
    if rows:
        await db.execute(insert(ExperienceRow), list(rows))
    if history:
        await db.execute(insert(ExperienceHistoryRow), list(history))


async def page(
    db: AsyncSession,
    *,
    landmark: str | None = None,
    status: str | None = None,
    environment_id: str | None = None,
    source_session_id: str | None = None,
    limit: int,
    cursor: str | None,
) -> Sequence[ExperienceRow]:
    stmt = select(ExperienceRow)
    if landmark:
        needle = landmark.strip().lower().replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")
        stmt = stmt.where(ExperienceRow.landmark_tags.like(f"%|{needle}|%", escape="\\"))
    if status:
        stmt = stmt.where(ExperienceRow.status == status)
    if environment_id:
        stmt = stmt.where(ExperienceRow.environment_id == environment_id)
    if source_session_id:
        stmt = stmt.where(ExperienceRow.source_session_id == source_session_id)
    stmt = after_cursor(stmt, ExperienceRow.created_at, ExperienceRow.id, cursor).limit(limit)
    return (await db.execute(stmt)).scalars().all()


async def history(db: AsyncSession, experience_id: str) -> Sequence[ExperienceHistoryRow]:
    stmt = (
        select(ExperienceHistoryRow)
        .where(ExperienceHistoryRow.experience_id == experience_id)
        .order_by(ExperienceHistoryRow.id)
    )
    return (await db.execute(stmt)).scalars().all()
