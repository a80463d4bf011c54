"""Event fan-out across API (and worker) processes over Redis pub/sub (SEVLN_EVENTS_URL).

Every process publishes its committed events to one channel and hands what the channel carries to its own
`deliver` callback (the in-process event bus), so a dashboard connected to any API process sees every session.
Pub/sub is fire-and-forget: a message lost while Redis is away is not replayed by Redis — session streams fill any
gap in `seq` from SQL (the system of record) as soon as the next message arrives, and a reconnect with
`after_seq` replays everything. `publish` never blocks a request: messages wait in a bounded local queue for the
sender task.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections.abc import Callable
from typing import Any

Message = dict[str, Any]


log = logging.getLogger(__name__)
CHANNEL = "sevln:events"
RECONNECT_S = 1.0


class RedisEventFanout:
    """Publishes to and listens on one Redis channel; hands received messages to `deliver`."""

    def __init__(
        self,
        url: str,
        deliver: Callable[[list[Message]], None],
        *,
        channel: str = CHANNEL,
        max_pending: int = 10_000,
    ) -> None:
        self.url = url
        self.deliver = deliver
        self.channel = channel
        self.lost = 0
        self._pending: asyncio.Queue[str] = asyncio.Queue(max_pending)
        self._redis: Any = None
        self._tasks: list[asyncio.Task[None]] = []
        self._subscribed = asyncio.Event()

    async def start(self, timeout: float = 10.0) -> None:
        """Connect, subscribe, and start the sender and listener; waits until the subscription is live."""
        import redis.asyncio as aioredis

        self._redis = aioredis.Redis.from_url(self.url, socket_connect_timeout=5, health_check_interval=15)
        await self._redis.ping()
        self._tasks = [
            asyncio.create_task(self._listen(), name="events-listen"),
            asyncio.create_task(self._send(), name="events-send"),
        ]
        await asyncio.wait_for(self._subscribed.wait(), timeout=timeout)

    def publish(self, messages: list[Message]) -> None:
        """Queue messages for Redis without waiting (a full queue loses them; SQL still has them)."""
        for message in messages:
            try:
                self._pending.put_nowait(json.dumps(message, separators=(",", ":")))
            except asyncio.QueueFull:
                self.lost += 1

    async def _send(self) -> None:
        while True:
            payload = await self._pending.get()
            try:
                await self._redis.publish(self.channel, payload)
            except Exception:  # noqa: BLE001 - Redis away: this message is lost live; SQL keeps it
                self.lost += 1
                log.warning("could not publish an event to Redis", exc_info=True)
                await asyncio.sleep(RECONNECT_S)

    async def _listen(self) -> None:
        while True:
            pubsub = self._redis.pubsub(ignore_subscribe_messages=True)
            try:
                await pubsub.subscribe(self.channel)
                self._subscribed.set()
                while True:
                    message = await pubsub.get_message(timeout=1.0)
                    if message is not None and message.get("type") == "message":
                        self._receive(message["data"])
            except asyncio.CancelledError:
                raise
            except Exception:  # noqa: BLE001 - reconnect and resubscribe
                log.warning("the Redis event subscription failed; reconnecting", exc_info=True)
                await asyncio.sleep(RECONNECT_S)
            finally:
                with contextlib.suppress(Exception):
                    await pubsub.aclose()

    def _receive(self, data: bytes | str) -> None:
        try:
            message = json.loads(data)
        except ValueError:
            log.warning("ignored a malformed event message on %s", self.channel)
            return
        self.deliver([message])

    async def close(self) -> None:
        deadline = asyncio.get_running_loop().time() + 2.0
        while not self._pending.empty() and asyncio.get_running_loop().time() < deadline:
            await asyncio.sleep(0.01)  # let the sender flush what was committed
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        if self._redis is not None:
            await self._redis.aclose()
