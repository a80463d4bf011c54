"""Sessions and their steps."""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime
from typing import Any, cast

from sqlalchemy import Select, Table, bindparam, select, update
from sqlalchemy.ext.asyncio import AsyncSession
from sqlalchemy.orm import defer

from app.db.models import SessionRow, StepRow
from app.services.paging import after_cursor


def _by_id(*, for_update: bool, with_state: bool) -> Select[SessionRow]:
    stmt = select(SessionRow).where(SessionRow.id == bindparam("session_id"))
    if not with_state:
        stmt = stmt.options(defer(SessionRow.state))
    return stmt.with_for_update() if for_update else stmt


# Built once: constructing the statement cost more than running it (every step reads its session row).
_GET = {(u, w): _by_id(for_update=u, with_state=w) for u in (False, True) for w in (False, True)}


async def get(
    db: AsyncSession, session_id: str, *, for_update: bool = False, with_state: bool = True
) -> SessionRow | None:
    """The session row; `with_state=False` leaves the episode state (tens of kB of JSON) unread, for
    transactions that only bump counters or replace the state."""
    stmt = _GET[(for_update, with_state)]
    return (await db.execute(stmt, {"session_id": session_id})).scalar_one_or_none()


def _advance(*, stop: bool) -> Any:
    table = cast(Table, SessionRow.__table__)
    values: dict[str, Any] = {
        "state": bindparam("new_state", type_=table.c.state.type),
        "step_count": bindparam("next_count"),
        "updated_at": bindparam("now", type_=table.c.updated_at.type),
        "last_seq": table.c.last_seq + bindparam("event_count"),
    }
    if stop:
        values["status"] = "stopped"
        values["stopped_at"] = bindparam("now", type_=table.c.stopped_at.type)
    return (
        update(table)
        .where(
            table.c.id == bindparam("session_id"),
            table.c.step_count == bindparam("step_index"),
            table.c.status == "active",
        )
        .values(**values)
        .returning(table.c.last_seq)
    )


_ADVANCE = {stop: _advance(stop=stop) for stop in (False, True)}


async def set_past_stop_walk(db: AsyncSession, session_id: str, walk: dict[str, Any]) -> None:
    """Keep the session's walk past its stop (app/core/walking_on.PastStopWalk as JSON)."""
    await db.execute(update(SessionRow).where(SessionRow.id == session_id).values(past_stop_walk=walk))


async def walked_beyond(db: AsyncSession, row: SessionRow) -> dict[str, Any] | None:
    """The places the session's robot walked to past its stop, as reflection judges them (None: no walk). The
    walk (a deferred column) is read only for a session whose config asked for one."""
    if not (row.config or {}).get("look_past_stop"):
        return None
    await db.refresh(row, ["past_stop_walk"])
    walk = row.past_stop_walk
    return walk.get("beyond") if walk else None


async def add_stored_bytes(db: AsyncSession, session_id: str, size: int) -> None:
    """Count `size` more bytes against the session (and so its fleet's SEVLN_QUOTA_BYTES)."""
    await db.execute(
        update(SessionRow)
        .where(SessionRow.id == session_id)
        .values(stored_bytes=SessionRow.stored_bytes + size)
    )


async def expirable_steps(db: AsyncSession, before: datetime, *, limit: int) -> list[int]:
    """Up to `limit` ids of steps stored before `before` whose observation is still kept."""
    stmt = (
        select(StepRow.id)
        .where(StepRow.observation_expired.is_(False), StepRow.created_at < before)
        .order_by(StepRow.id)
        .limit(limit)
    )
    return list((await db.execute(stmt)).scalars().all())


async def expire_observations(db: AsyncSession, ids: Sequence[int]) -> None:
    """Replace these steps' observations by `{"expired": true}`."""
    await db.execute(
        update(StepRow)
        .where(StepRow.id.in_(ids))
        .values(observation={"expired": True}, observation_expired=True)
    )


async def advance(
    db: AsyncSession,
    session_id: str,
    *,
    step_index: int,
    state: dict[str, Any],
    now: datetime,
    events: int,
    stop: bool,
) -> int | None:
    """Store the state after step `step_index` in one statement, only if the session is active and has
    exactly `step_index` steps decided (else None: another request got there first, or it is not active).
    Reserves `events` event numbers and returns the last one reserved."""
    params = {
        "session_id": session_id,
        "step_index": step_index,
        "new_state": state,
        "next_count": step_index + 1,
        "now": now,
        "event_count": events,
    }
    return (await db.execute(_ADVANCE[stop], params)).scalar_one_or_none()


async def page(
    db: AsyncSession,
    *,
    fleet: str,
    status: str | None,
    environment_id: str | None,
    limit: int,
    cursor: str | None,
) -> Sequence[SessionRow]:
    stmt = select(SessionRow).where(SessionRow.fleet_id == fleet)
    if status:
        stmt = stmt.where(SessionRow.status == status)
    if environment_id:
        stmt = stmt.where(SessionRow.environment_id == environment_id)
    stmt = after_cursor(stmt, SessionRow.created_at, SessionRow.id, cursor).limit(limit)
    return (await db.execute(stmt)).scalars().all()


async def get_step(db: AsyncSession, session_id: str, step_index: int) -> StepRow | None:
    stmt = select(StepRow).where(StepRow.session_id == session_id, StepRow.step_index == step_index)
    return (await db.execute(stmt)).scalar_one_or_none()
