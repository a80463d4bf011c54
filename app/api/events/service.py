"""Writing events: SQL first (inside the caller's transaction), the bus after commit."""

from __future__ import annotations

from typing import Any, Protocol

from sqlalchemy.ext.asyncio import AsyncSession

from app.api.events.bus import EventBus, Message
from app.api.ops.metrics import ServiceMetrics
from app.db.models import EventRow
from app.db.repositories import events as events_repo
from app.db.repositories.events import Sequenced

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

    def __init__(self, bus: EventBus, metrics: ServiceMetrics, fanout: EventFanout | None = None) -> None:
        self.bus = bus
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
