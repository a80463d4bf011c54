"""The event log: per-session monotonic `seq`, global `id`."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from sqlalchemy import func, select
from sqlalchemy.ext.asyncio import AsyncSession

from app.db.models import EventRow, utcnow


class Sequenced(Protocol):
    """What numbers a session's events: its id and the last `seq` used (a SessionRow, or a reservation)."""

    id: str
    last_seq: int


@dataclass
class Reserved:
    """Event numbers reserved by an UPDATE of the session row: the next event gets `last_seq + 1`."""

    id: str
    last_seq: int


def append(db: AsyncSession, session: Sequenced, type_: str, data: dict[str, Any]) -> EventRow:
    """Add the next event of `session` (the caller holds its row lock / the SQLite write lock). The row is
    written by the transaction's next flush (at the latest its commit), which also assigns its global id."""
    session.last_seq += 1
    row = EventRow(session_id=session.id, seq=session.last_seq, type=type_, ts=utcnow(), data=data)
    db.add(row)
    return row


async def after_seq(db: AsyncSession, session_id: str, seq: int, limit: int = 1000) -> Sequence[EventRow]:
    stmt = (
        select(EventRow)
        .where(EventRow.session_id == session_id, EventRow.seq > seq)
        .order_by(EventRow.seq)
        .limit(limit)
    )
    return (await db.execute(stmt)).scalars().all()


async def after_id(db: AsyncSession, event_id: int, limit: int = 1000) -> Sequence[EventRow]:
    stmt = select(EventRow).where(EventRow.id > event_id).order_by(EventRow.id).limit(limit)
    return (await db.execute(stmt)).scalars().all()


async def max_id(db: AsyncSession) -> int:
    """The newest global event id (0 when there are none)."""
    return int((await db.execute(select(func.max(EventRow.id)))).scalar_one_or_none() or 0)
