"""Sessions and their steps."""

from __future__ import annotations

from collections.abc import Sequence

from sqlalchemy import Select, bindparam, select
from sqlalchemy.ext.asyncio import AsyncSession
from sqlalchemy.orm import defer

from app.db.models import SessionRow, StepRow
from app.db.repositories.paging import after_cursor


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


async def page(
    db: AsyncSession, *, status: str | None, environment_id: str | None, limit: int, cursor: str | None
) -> Sequence[SessionRow]:
    stmt = select(SessionRow)
    if status:
        stmt = stmt.where(SessionRow.status == status)
    if environment_id:
        stmt = stmt.where(SessionRow.environment_id == environment_id)
    stmt = after_cursor(stmt, SessionRow.created_at, SessionRow.id, cursor).limit(limit)
    return (await db.execute(stmt)).scalars().all()


async def get_step(db: AsyncSession, session_id: str, step_index: int) -> StepRow | None:
    stmt = select(StepRow).where(StepRow.session_id == session_id, StepRow.step_index == step_index)
    return (await db.execute(stmt)).scalar_one_or_none()
