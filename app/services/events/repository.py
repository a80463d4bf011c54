"""The event log: per-session monotonic `seq`, global `id`."""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from sqlalchemy import func, or_, select, text
from sqlalchemy.ext.asyncio import AsyncSession

from app.db.models import EventRow, utcnow


class Sequenced(Protocol):
    """What numbers a session's events: its id, its fleet and the last `seq` used (a SessionRow, or a
    reservation)."""

    id: str
    last_seq: int
    fleet_id: str


@dataclass
class Reserved:
    """Event numbers reserved by an UPDATE of the session row: the next event gets `last_seq + 1`."""

    id: str
    last_seq: int
    fleet_id: str


def append(db: AsyncSession, session: Sequenced, type_: str, data: dict[str, Any]) -> EventRow:
    """Add the next event of `session` (the caller holds its row lock / the SQLite write lock). The row is
    written by the transaction's next flush (at the latest its commit), which also assigns its global id."""
    session.last_seq += 1
    row = EventRow(
        fleet_id=session.fleet_id,
        session_id=session.id,
        seq=session.last_seq,
        type=type_,
        ts=utcnow(),
        data=data,
    )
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


async def after_id(
    db: AsyncSession, event_id: int, limit: int = 1000, *, upto: int | None = None, fleet: str | None = None
) -> Sequence[EventRow]:
    """Events with `event_id < id` (and `id <= upto`, and of `fleet`), oldest first."""
    stmt = select(EventRow).where(EventRow.id > event_id)
    if fleet is not None:
        stmt = stmt.where(EventRow.fleet_id == fleet)
    if upto is not None:
        stmt = stmt.where(EventRow.id <= upto)
    return (await db.execute(stmt.order_by(EventRow.id).limit(limit))).scalars().all()


async def tail(db: AsyncSession, after: int, also: Collection[int], limit: int) -> Sequence[EventRow]:
    """What a follower of the log reads: events with id > `after` (at most `limit`), plus those of `also`
    (ids it is still waiting for below `after`), oldest first."""
    cond = EventRow.id > after
    if also:
        cond = or_(cond, EventRow.id.in_(sorted(also)))
    stmt = select(EventRow).where(cond).order_by(EventRow.id).limit(limit + len(also))
    return (await db.execute(stmt)).scalars().all()


async def ids_between(db: AsyncSession, low: int, high: int) -> set[int]:
    """The ids present in (low, high]."""
    stmt = select(EventRow.id).where(EventRow.id > low, EventRow.id <= high)
    return set((await db.execute(stmt)).scalars().all())


async def max_id(db: AsyncSession) -> int:
    """The newest global event id (0 when there are none)."""
    return int((await db.execute(select(func.max(EventRow.id)))).scalar_one_or_none() or 0)


async def oldest_running_xid(db: AsyncSession) -> int:
    """PostgreSQL only: the snapshot xmin, i.e. the oldest transaction id still running (every older one
    has committed or rolled back)."""
    return int(
        (await db.execute(text("SELECT pg_snapshot_xmin(pg_current_snapshot())::text::bigint"))).scalar_one()
    )


async def xid_marker(db: AsyncSession) -> int:
    """PostgreSQL only: a transaction id assigned now, to this (read-only) transaction. Every transaction that
    had an id before this call has a smaller one, so once `oldest_running_xid` has passed the marker, they
    have all ended. (A snapshot's xmax would not do: it is one past the newest *completed* id, and a running
    transaction may hold a larger one.)"""
    return int((await db.execute(text("SELECT pg_current_xact_id()::text::bigint"))).scalar_one())
