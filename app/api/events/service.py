"""Writing events: SQL first (inside the caller's transaction), the bus after commit."""

from __future__ import annotations

from typing import Any

from sqlalchemy.ext.asyncio import AsyncSession

from app.api.events.bus import EventBus, Message
from app.api.ops.metrics import ServiceMetrics
from app.db.models import EventRow, SessionRow
from app.db.repositories import events as events_repo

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
    """Events written in one transaction, published once it commits."""

    def __init__(self) -> None:
        self.messages: list[Message] = []


class EventService:
    """Appends events to SQL and publishes them on the bus after the transaction commits."""

    def __init__(self, bus: EventBus, metrics: ServiceMetrics) -> None:
        self.bus = bus
        self.metrics = metrics

    async def emit(
        self, db: AsyncSession, outbox: Outbox, session: SessionRow, type_: str, data: dict[str, Any]
    ) -> None:
        if type_ not in EVENT_TYPES:
            raise ValueError(f"unknown event type {type_}")
        row = await events_repo.append(db, session, type_, data)
        outbox.messages.append(to_message(row))

    def publish(self, outbox: Outbox) -> None:
        """Call after commit; never blocks (slow subscribers are dropped by the bus)."""
        for message in outbox.messages:
            self.metrics.events.labels(message["type"]).inc()
        before = self.bus.dropped
        self.bus.publish(outbox.messages)
        if self.bus.dropped > before:
            self.metrics.ws_dropped.inc(self.bus.dropped - before)
        outbox.messages = []
