"""Experiences (system of record), their history and their outbox, always of one fleet (ids are per fleet)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import delete, func, insert, select
from sqlalchemy.ext.asyncio import AsyncSession

from app.db.models import ExperienceHistoryRow, ExperienceOutboxRow, ExperienceRow, utcnow
from app.services.paging import after_cursor


def landmark_tags(landmarks: Sequence[str]) -> str:
    """`|a|b|` so a landmark filter is a portable LIKE."""
    return "|" + "|".join(lm.strip().lower() for lm in landmarks) + "|" if landmarks else ""


async def get(
    db: AsyncSession, fleet: str, experience_id: str, *, for_update: bool = False
) -> ExperienceRow | None:
    stmt = select(ExperienceRow).where(ExperienceRow.fleet_id == fleet, ExperienceRow.id == experience_id)
    if for_update:
        stmt = stmt.with_for_update()
    return (await db.execute(stmt)).scalar_one_or_none()


async def get_many(
    db: AsyncSession, fleet: str, ids: Sequence[str], *, chunk: int = 500, lock: bool = True
) -> dict[str, ExperienceRow]:
    """Rows for these ids (locked for update where the database supports it, unless `lock` is False), by id."""
    found: dict[str, ExperienceRow] = {}
    for start in range(0, len(ids), chunk):
        stmt = select(ExperienceRow).where(
            ExperienceRow.fleet_id == fleet, ExperienceRow.id.in_(ids[start : start + chunk])
        )
        if lock:
            stmt = stmt.with_for_update()
        found.update({row.id: row for row in (await db.execute(stmt)).scalars()})
    return found


async def versions(db: AsyncSession, fleet: str, ids: Sequence[str], *, chunk: int = 500) -> dict[str, int]:
    """The stored version of each of these ids that exists (a plain read: no lock, no bodies)."""
    found: dict[str, int] = {}
    for start in range(0, len(ids), chunk):
        stmt = select(ExperienceRow.id, ExperienceRow.version).where(
            ExperienceRow.fleet_id == fleet, ExperienceRow.id.in_(ids[start : start + chunk])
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
    fleet: str,
    landmark: str | None = None,
    status: str | None = None,
    environment_id: str | None = None,
    source_session_id: str | None = None,
    limit: int,
    cursor: str | None,
) -> Sequence[ExperienceRow]:
    stmt = select(ExperienceRow).where(ExperienceRow.fleet_id == fleet)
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


async def history(db: AsyncSession, fleet: str, experience_id: str) -> Sequence[ExperienceHistoryRow]:
    stmt = (
        select(ExperienceHistoryRow)
        .where(ExperienceHistoryRow.fleet_id == fleet, ExperienceHistoryRow.experience_id == experience_id)
        .order_by(ExperienceHistoryRow.id)
    )
    return (await db.execute(stmt)).scalars().all()


async def mark(db: AsyncSession, fleet: str, ids: Sequence[str]) -> None:
    """Outbox marks for these experiences of `fleet`: their index entries must be brought in line with SQL."""
    if ids:
        now = utcnow()
        values = [{"fleet_id": fleet, "experience_id": i, "at": now} for i in ids]
        await db.execute(insert(ExperienceOutboxRow), values)


async def marks(
    db: AsyncSession, fleet: str | None, ids: Sequence[str] | None, *, limit: int
) -> list[tuple[int, str, str]]:
    """The oldest outbox marks (mark id, fleet, experience id), of these experiences of `fleet`, or of any."""
    stmt = select(
        ExperienceOutboxRow.id, ExperienceOutboxRow.fleet_id, ExperienceOutboxRow.experience_id
    ).order_by(ExperienceOutboxRow.id)
    if fleet is not None:
        stmt = stmt.where(ExperienceOutboxRow.fleet_id == fleet)
    if ids is not None:
        stmt = stmt.where(ExperienceOutboxRow.experience_id.in_(list(ids)))
    return [(int(m), str(f), str(e)) for m, f, e in (await db.execute(stmt.limit(limit))).all()]


async def unmark(db: AsyncSession, mark_ids: Sequence[int]) -> None:
    """Drop these marks (and only these: a change marked meanwhile keeps its own)."""
    if mark_ids:
        await db.execute(delete(ExperienceOutboxRow).where(ExperienceOutboxRow.id.in_(list(mark_ids))))


async def pending_marks(db: AsyncSession) -> int:
    return int((await db.execute(select(func.count()).select_from(ExperienceOutboxRow))).scalar_one())


async def fleets(db: AsyncSession) -> list[str]:
    """The fleets that have experiences."""
    return [str(f) for f in (await db.execute(select(ExperienceRow.fleet_id).distinct())).scalars()]


async def lesson_counts(db: AsyncSession, fleet: str, *, chunk: int = 1000) -> dict[str, int]:
    """How many lessons each active experience of the fleet holds, by id (what its lesson index should hold);
    reads the bodies in pages, for `sevln reindex --check`."""
    out: dict[str, int] = {}
    last = ""
    while True:
        stmt = (
            select(ExperienceRow.id, ExperienceRow.body)
            .where(ExperienceRow.fleet_id == fleet, ExperienceRow.status == "active", ExperienceRow.id > last)
            .order_by(ExperienceRow.id)
            .limit(chunk)
        )
        rows = (await db.execute(stmt)).all()
        out.update({str(i): len((body or {}).get("lessons") or []) for i, body in rows})
        if len(rows) < chunk:
            return out
        last = str(rows[-1][0])


async def index_state(db: AsyncSession, fleet: str, *, chunk: int = 5000) -> dict[str, tuple[str, int]]:
    """Every experience of the fleet's status and version, by id (what its index should mirror)."""
    out: dict[str, tuple[str, int]] = {}
    last = ""
    while True:
        stmt = (
            select(ExperienceRow.id, ExperienceRow.status, ExperienceRow.version)
            .where(ExperienceRow.fleet_id == fleet, ExperienceRow.id > last)
            .order_by(ExperienceRow.id)
            .limit(chunk)
        )
        rows = (await db.execute(stmt)).all()
        out.update({str(i): (str(s), int(v)) for i, s, v in rows})
        if len(rows) < chunk:
            return out
        last = str(rows[-1][0])
