"""Events: written to SQL inside the caller's transaction; after commit handed to the tail that feeds the bus (in
global id order, once each, SQL being the log), and the other processes' doorbell rung; replayed from SQL."""

from __future__ import annotations

from collections.abc import AsyncIterator, Collection
from typing import Any, Protocol

from sqlalchemy.ext.asyncio import AsyncSession

from app.db.engine import Database
from app.db.models import EventRow
from app.observability import ServiceMetrics
from app.services.events import repository as events_repo
from app.services.events.bus import EventBus, Message
from app.services.events.repository import Sequenced
from app.services.events.tail import TICK_S, EventTail, Position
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
        "fleet_id": row.fleet_id,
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
    """Rings the doorbell of every other process (the scaled deployment: Redis pub/sub) when this one has
    committed events; what they deliver they read from SQL (the tail)."""

    def ring(self, last_id: int) -> None: ...

    async def close(self) -> None: ...


class EventService:
    """Appends events to SQL and, once the transaction commits, hands them to the tail that feeds this
    process's bus (in global id order, once each), and rings the other processes' doorbell (the fan-out)."""

    def __init__(
        self, bus: EventBus, metrics: ServiceMetrics, db: Database, fanout: EventFanout | None = None
    ) -> None:
        self.bus = bus
        self.db = db
        self.metrics = metrics
        self.fanout = fanout
        self.tail: EventTail | None = None

    def count_dropped(self, dropped: int) -> None:
        if dropped > 0:
            self.metrics.ws_dropped.inc(dropped)

    # -- following the log ----------------------------------------------------------------------------------
    async def follow(self, *, tick_s: float | None = TICK_S) -> EventTail:
        """Start the tail: from now on this process's bus gets every committed event of every process. With
        `tick_s=None` (no other process writes events) it reads the log only when a local commit leaves a gap."""
        if self.tail is None:
            tail = EventTail(
                self.db,
                self._deliver,
                to_message,
                tick_s=tick_s,
                on_read=lambda outcome: self.metrics.event_reads.labels(outcome).inc(),
                on_gap=lambda resolution: self.metrics.event_gaps.labels(resolution).inc(),
            )
            await tail.start()
            self.tail = tail
        return self.tail

    def wake(self, last_id: int | None = None) -> None:
        """A doorbell: another process committed events up to `last_id` (None: unknown)."""
        if self.tail is not None:
            self.tail.wake(last_id)

    async def close(self) -> None:
        tail, self.tail = self.tail, None
        if tail is not None:
            await tail.close()

    def _deliver(self, messages: list[Message]) -> None:
        before = self.bus.dropped
        self.bus.publish(messages)
        self.count_dropped(self.bus.dropped - before)

    async def emit(
        self, db: AsyncSession, outbox: Outbox, session: Sequenced, type_: str, data: dict[str, Any]
    ) -> None:
        if type_ not in EVENT_TYPES:
            raise ValueError(f"unknown event type {type_}")
        outbox.rows.append(events_repo.append(db, session, type_, data))

    def publish(self, outbox: Outbox) -> None:
        """Call after commit; never blocks (slow subscribers are dropped by the bus). The events go to this
        process's bus at once when nothing is missing before them (no SQL read), else once the tail has read
        what is missing; other processes learn of them through the doorbell (or their tail's tick)."""
        messages = outbox.messages
        outbox.rows = []
        if not messages:
            return
        for message in messages:
            self.metrics.events.labels(message["type"]).inc()
        if self.tail is not None:
            self.tail.offer(messages)
        else:
            self._deliver(messages)
        if self.fanout is not None:
            self.fanout.ring(max(int(m["id"]) for m in messages))

    # -- replay from SQL ------------------------------------------------------------------------------------
    async def session_exists(self, session_id: str, fleet: str) -> bool:
        async with self.db() as db:
            row = await sessions_repo.get(db, session_id, with_state=False)
        return row is not None and row.fleet_id == fleet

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

    async def replay_all(
        self, after_id: int, *, upto: int | None = None, skip: Collection[int] = (), fleet: str | None = None
    ) -> AsyncIterator[Message]:
        """Every session's events with after_id < id <= upto, oldest first, one page of REPLAY_BATCH rows
        in memory at a time (a short read transaction per page), leaving out the ids of `skip`. Without
        `upto`, each page goes as far as the tail has delivered (`replay_bound`): a replay never runs ahead of
        ids that may still be committing."""
        last = after_id
        while True:
            bound = upto if upto is not None else self.replay_bound()
            if bound is not None and last >= bound:
                return
            async with self.db() as db:
                rows = await events_repo.after_id(db, last, REPLAY_BATCH, upto=bound, fleet=fleet)
            for row in rows:
                last = row.id
                if row.id not in skip:
                    yield to_message(row)
            if len(rows) < REPLAY_BATCH:
                return

    def replay_bound(self) -> int | None:
        """How far a replay may read before its stream subscribes (None: no tail, as far as SQL goes)."""
        return self.tail.replay_bound() if self.tail is not None else None

    async def position(self) -> Position:
        """Where a live stream of every session starts; call right after subscribing to the bus (with the
        tail, nothing is awaited before the position is taken, so no event falls between the two)."""
        if self.tail is not None:
            return self.tail.position()
        return Position(await self.latest_id(), frozenset())

    async def latest_id(self) -> int:
        """The newest global event id (0 when there are none)."""
        async with self.db() as db:
            return await events_repo.max_id(db)
