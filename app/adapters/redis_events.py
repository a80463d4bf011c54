"""The doorbell between processes over Redis pub/sub (SEVLN_EVENTS_URL).

SQL is the event log; Redis carries no events, only the news that there are new ones. A process that commits
events rings (publishes the newest event id it committed on one channel); every process that follows the log
hears it and reads SQL (app/services/events/tail.py). Nothing is lost when Redis is: a ring that cannot be sent
is sent again once Redis answers (rings coalesce: only the newest id is kept), every (re)subscription is
reported to `on_ring(None)` so the follower reads whatever it missed, and followers read the log on a timer of
their own anyway. `ring` never blocks a request.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)
CHANNEL = "sevln:events"
RETRY_MIN_S = 0.1
RETRY_CAP_S = 2.0


def parse_ring(data: bytes | str) -> int | None:
    """The event id a doorbell message carries (None when it carries none: just read the log)."""
    text = data.decode() if isinstance(data, bytes) else data
    with contextlib.suppress(ValueError):
        return int(text)
    with contextlib.suppress(ValueError, TypeError, AttributeError):
        value = json.loads(text)
        if isinstance(value, dict) and isinstance(value.get("id"), int):
            return int(value["id"])  # an event message as older versions published them
    return None


class RedisEventFanout:
    """Rings (publishes) on one Redis channel and, with `on_ring`, listens to it."""

    def __init__(
        self,
        url: str,
        on_ring: Callable[[int | None], None] | None = None,
        *,
        channel: str = CHANNEL,
    ) -> None:
        self.url = url
        self.on_ring = on_ring
        self.channel = channel
        self.rung = 0  # rings published
        self.failed = 0  # publish attempts that failed (each retried)
        self.subscriptions = 0  # successful (re)subscriptions
        self._pending: int | None = None
        self._ringing = asyncio.Event()
        self._redis: Any = None
        self._tasks: list[asyncio.Task[None]] = []
        self._subscribed = asyncio.Event()

    async def start(self, timeout: float = 10.0) -> None:
        """Connect and start the sender (and the listener); waits until the subscription is live."""
        import redis.asyncio as aioredis

        self._redis = aioredis.Redis.from_url(self.url, socket_connect_timeout=5, health_check_interval=15)
        await self._redis.ping()
        self._tasks = [asyncio.create_task(self._send(), name="events-ring")]
        if self.on_ring is None:
            return
        self._tasks.append(asyncio.create_task(self._listen(), name="events-listen"))
        await asyncio.wait_for(self._subscribed.wait(), timeout=timeout)

    def ring(self, last_id: int) -> None:
        """Tell the other processes that events up to `last_id` are committed (without waiting)."""
        self._pending = last_id if self._pending is None else max(self._pending, last_id)
        self._ringing.set()

    async def _send(self) -> None:
        pause = RETRY_MIN_S
        while True:
            await self._ringing.wait()
            self._ringing.clear()
            last = self._pending
            if last is None:
                continue
            try:
                await self._redis.publish(self.channel, str(last))
            except asyncio.CancelledError:
                raise
            except Exception:  # noqa: BLE001 - Redis away: ring again once it answers
                self.failed += 1
                if self.failed == 1 or pause >= RETRY_CAP_S:
                    log.warning("could not ring the event doorbell on Redis; retrying", exc_info=True)
                self._ringing.set()
                await asyncio.sleep(pause)
                pause = min(pause * 2, RETRY_CAP_S)
                continue
            pause = RETRY_MIN_S
            self.rung += 1
            if self._pending == last:
                self._pending = None

    async def _listen(self) -> None:
        assert self.on_ring is not None
        pause = RETRY_MIN_S
        while True:
            pubsub = self._redis.pubsub(ignore_subscribe_messages=True)
            try:
                await pubsub.subscribe(self.channel)
                self.subscriptions += 1
                self._subscribed.set()
                pause = RETRY_MIN_S
                self.on_ring(None)  # rings sent while we were away are lost: read the log now
                while True:
                    message = await pubsub.get_message(timeout=1.0)
                    if message is not None and message.get("type") == "message":
                        self.on_ring(parse_ring(message["data"]))
            except asyncio.CancelledError:
                raise
            except Exception:  # noqa: BLE001 - reconnect and resubscribe
                log.warning("the Redis event doorbell failed; resubscribing in %.1f s", pause, exc_info=True)
                await asyncio.sleep(pause)
                pause = min(pause * 2, RETRY_CAP_S)
            finally:
                with contextlib.suppress(Exception):
                    await pubsub.aclose()

    async def close(self) -> None:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + 1.0
        while self._pending is not None and loop.time() < deadline:
            await asyncio.sleep(0.01)  # let the sender ring for what was committed last
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        if self._redis is not None:
            await self._redis.aclose()
