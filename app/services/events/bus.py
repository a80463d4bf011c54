"""In-process event bus: publish never blocks; each subscriber has a bounded queue and is dropped when full."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
from dataclasses import dataclass, field
from typing import Any

Message = dict[str, Any]


@dataclass(eq=False)
class Subscription:
    """One listener: all sessions of a fleet (`session_id` None) or one session. `fleet` None listens to every
    fleet (in-process consumers only; every stream a client opens names its fleet)."""

    session_id: str | None
    queue: asyncio.Queue[Message | None]
    fleet: str | None = None
    id: int = 0
    overflowed: bool = False
    closed: asyncio.Event = field(default_factory=asyncio.Event)

    def wants(self, message: Message) -> bool:
        if self.fleet is not None and message.get("fleet_id") != self.fleet:
            return False
        return self.session_id is None or message.get("session_id") == self.session_id


class EventBus:
    """Fan-out of event messages to subscribers on this process (the scaled deployment swaps in Redis)."""

    def __init__(self, queue_size: int = 256) -> None:
        self.queue_size = queue_size
        self._subs: dict[int, Subscription] = {}
        self._ids = itertools.count(1)
        self.dropped = 0

    def subscribe(self, session_id: str | None = None, fleet: str | None = None) -> Subscription:
        sub = Subscription(
            session_id=session_id, queue=asyncio.Queue(self.queue_size), fleet=fleet, id=next(self._ids)
        )
        self._subs[sub.id] = sub
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        if self._subs.pop(sub.id, None) is None:
            return
        sub.closed.set()
        with contextlib.suppress(asyncio.QueueFull):
            sub.queue.put_nowait(None)  # wake its sender; a full queue wakes it anyway

    @property
    def subscriber_count(self) -> int:
        return len(self._subs)

    def publish(self, messages: list[Message]) -> None:
        """Deliver without waiting: a subscriber whose queue is full is marked overflowed and removed."""
        for message in messages:
            for sub in list(self._subs.values()):
                if not sub.wants(message):
                    continue
                try:
                    sub.queue.put_nowait(message)
                except asyncio.QueueFull:
                    sub.overflowed = True
                    self.dropped += 1
                    self.unsubscribe(sub)

    def close(self) -> None:
        for sub in list(self._subs.values()):
            self.unsubscribe(sub)
