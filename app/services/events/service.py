"""Events: written to SQL inside the caller's transaction, published to the bus after commit, replayed from SQL."""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Any, Protocol

from sqlalchemy.ext.asyncio import AsyncSession

from app.db.engine import Database
from app.db.models import EventRow
from app.observability import ServiceMetrics
from app.services.events import repository as events_repo
from app.services.events.bus import EventBus, Message
from app.services.events.repository import Sequenced
from app.services.sessions import repository as sessions_repo

REPLAY_BATCH = 500
EVENT_TYPES = (
    "session.created",
    "step.decided",
    "session.stopped",
    "session.finished",
    "reflection.started",
    "reflection.done",
    "reflection.failed",
    "experience.created",
)


def to_message(row: EventRow) -> Message:
    """The contract's stream message (`id` is an extension: the global event id)."""
    return {
        "seq": row.seq,
        "type": row.type,
        "session_id": row.session_id,
        "ts": row.ts.isoformat(),
        "data": row.data,
        "id": row.id,
    }


class Outbox:
    """Events written in one transaction, published once it commits. Rows are turned into messages only
    then, when the commit's flush has given them their global ids (no flush per event)."""

    def __init__(self) -> None:
        self.rows: list[EventRow] = []

    @property
    def messages(self) -> list[Message]:
        return [to_message(row) for row in self.rows]


class EventFanout(Protocol):
    """Carries committed events to the buses of every process (the scaled deployment: Redis pub/sub)."""

    def publish(self, messages: list[Message]) -> None: ...


class EventService:
    """Appends events to SQL and publishes them after the transaction commits: on this process's bus, or
    through a fan-out that delivers them to every process's bus (this one's included)."""

    def __init__(
        self, bus: EventBus, metrics: ServiceMetrics, db: Database, fanout: EventFanout | None = None
    ) -> None:
        self.bus = bus
        self.db = db
        self.metrics = metrics
        self.fanout = fanout

    def count_dropped(self, dropped: int) -> None:
        if dropped > 0:
            self.metrics.ws_dropped.inc(dropped)

    async def emit(
        self, db: AsyncSession, outbox: Outbox, session: Sequenced, type_: str, data: dict[str, Any]
    ) -> None:
        if type_ not in EVENT_TYPES:
            raise ValueError(f"unknown event type {type_}")
        outbox.rows.append(events_repo.append(db, session, type_, data))

    def publish(self, outbox: Outbox) -> None:
        """Call after commit; never blocks (slow subscribers are dropped by the bus)."""
        messages = outbox.messages
        outbox.rows = []
        for message in messages:
            self.metrics.events.labels(message["type"]).inc()
        if self.fanout is not None:
            self.fanout.publish(messages)
            return
        before = self.bus.dropped
        self.bus.publish(messages)
        if self.bus.dropped > before:
            self.metrics.ws_dropped.inc(self.bus.dropped - before)

    # -- replay from SQL ------------------------------------------------------------------------------------
    async def session_exists(self, session_id: str) -> bool:
        async with self.db() as db:
            return await sessions_repo.get(db, session_id, with_state=False) is not None

    async def replay_session(self, session_id: str, after_seq: int) -> AsyncIterator[Message]:
        """The session's events with seq > after_seq, oldest first, read in batches."""
        last = after_seq
        while True:
            async with self.db() as db:
                rows = await events_repo.after_seq(db, session_id, last, REPLAY_BATCH)
            for row in rows:
                last = row.seq
                yield to_message(row)
            if len(rows) < REPLAY_BATCH:
                return

    async def replay_all(self, after_id: int) -> AsyncIterator[Message]:
        """Every session's events with a global id > after_id, oldest first, read in batches."""
        last = after_id
        while True:
            async with self.db() as db:
                rows = await events_repo.after_id(db, last, REPLAY_BATCH)
            for row in rows:
                last = row.id
                yield to_message(row)
            if len(rows) < REPLAY_BATCH:
                return

    async def latest_id(self) -> int:
        """The newest global event id (0 when there are none): where a live-only stream starts."""
        async with self.db() as db:
            return await events_repo.max_id(db)
