"""Per-key request rate limits (SEVLN_RATE_LIMIT) and the counter behind the limit on requests with unknown keys
per client address (SEVLN_AUTH_FAILURE_LIMIT, applied by app.api.authentication): 429 `TooManyRequests` with `Retry-After`, counted with the `limits` library in
fixed windows, in process memory, or in Redis when the deployment has one (so every API process counts
against the same limit)."""

from __future__ import annotations

import logging
import math
import time

from limits import RateLimitItem, parse_many
from limits.aio.storage import MemoryStorage, Storage
from limits.aio.strategies import FixedWindowRateLimiter
from limits.storage import storage_from_string
from starlette.types import ASGIApp, Receive, Scope, Send

from app.api.auth import bearer_token
from app.api.errors import error_response
from app.services.principal import fingerprint

log = logging.getLogger(__name__)
UNLIMITED = frozenset({"/healthz", "/readyz", "/metrics"})  # probes and scrapes are never refused
OFF = frozenset({"", "off", "none", "0"})
REDIS_RETRY_S = 5.0  # after a Redis error, count in this process's memory for this long before trying again
REDIS_TIMEOUT_S = (
    0.25  # a Redis that hangs delays a request by at most about this much, once per REDIS_RETRY_S
)


def parse_limits(value: str) -> list[RateLimitItem]:
    """`1200/minute`, `20/second;1000/hour`, ... (the `limits` notation, checked by Settings); [] for off."""
    return [] if value.strip().lower() in OFF else list(parse_many(value))


class RequestRateLimit:
    """Counts requests per bucket against every configured limit; a Redis storage that fails is replaced by
    this process's memory for REDIS_RETRY_S at a time (limits then hold per process instead of being lost)."""

    def __init__(self, items: list[RateLimitItem], *, redis_url: str | None = None) -> None:
        self.items = items
        self.local = FixedWindowRateLimiter(MemoryStorage())
        self.shared: FixedWindowRateLimiter | None = None
        if redis_url:
            storage = storage_from_string(
                f"async+{redis_url}",
                implementation="redispy",
                key_prefix="sevln:rate",
                socket_timeout=REDIS_TIMEOUT_S,
                socket_connect_timeout=REDIS_TIMEOUT_S,
                wrap_exceptions=True,
            )
            assert isinstance(storage, Storage)  # an async+ scheme gives an asyncio storage
            self.shared = FixedWindowRateLimiter(storage)
        self._local_until = 0.0

    async def retry_after(self, bucket: str) -> int | None:
        """Count one request of `bucket`: None when it may go ahead, else the seconds until it may."""
        return await self._ask(bucket, count=True)

    async def exhausted(self, bucket: str) -> int | None:
        """Without counting: None while `bucket` is under every limit, else the seconds until it is."""
        return await self._ask(bucket, count=False)

    async def _ask(self, bucket: str, *, count: bool) -> int | None:
        limiter = self._limiter()
        try:
            return await self._wait(limiter, bucket, count)
        except Exception as exc:  # noqa: BLE001 - a rate limit store outage must not fail requests
            if limiter is self.local:
                raise
            log.warning("rate limit store failed (%s); counting in memory for %.0f s", exc, REDIS_RETRY_S)
            self._local_until = time.monotonic() + REDIS_RETRY_S
            return await self._wait(self.local, bucket, count)

    def _limiter(self) -> FixedWindowRateLimiter:
        if self.shared is not None and time.monotonic() >= self._local_until:
            return self.shared
        return self.local

    async def _wait(self, limiter: FixedWindowRateLimiter, bucket: str, count: bool) -> int | None:
        wait = 0.0
        for item in self.items:
            allowed = await (limiter.hit(item, bucket) if count else limiter.test(item, bucket))
            if not allowed:
                stats = await limiter.get_window_stats(item, bucket)
                wait = max(wait, stats.reset_time - time.time())
        return max(1, math.ceil(wait)) if wait > 0 else None


def bucket_of(scope: Scope, *, open_mode: bool) -> str:
    """Whose requests these are: the key's fingerprint (the `key_id` history records), or the client address
    in open mode and for requests without a key."""
    if not open_mode:
        headers = dict(scope.get("headers") or [])
        token = bearer_token(headers.get(b"authorization", b"").decode("latin-1") or None)
        if token:
            return f"key:{fingerprint(token)}"
    return f"addr:{address_of(scope)}"


def address_of(scope: Scope) -> str:
    """The client address a request came from (uvicorn puts a trusted proxy's forwarded client there)."""
    client = scope.get("client")
    return str(client[0]) if client else "unknown"


class RateLimitMiddleware:
    """Answer 429 `TooManyRequests` with `Retry-After` once a caller passes SEVLN_RATE_LIMIT (HTTP only;
    WebSocket streams are capped by SEVLN_WS_MAX_PER_KEY instead)."""

    def __init__(self, app: ASGIApp, *, limit: RequestRateLimit, open_mode: bool) -> None:
        self.app = app
        self.limit = limit
        self.open_mode = open_mode

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("path") in UNLIMITED:
            await self.app(scope, receive, send)
            return
        wait = await self.limit.retry_after(bucket_of(scope, open_mode=self.open_mode))
        if wait is None:
            await self.app(scope, receive, send)
            return
        detail = f"Too many requests for this key (the limit is {describe_limits(self.limit.items)}); retry in {wait} s."
        response = error_response(429, "TooManyRequests", detail, {"Retry-After": str(wait)})
        await response(scope, receive, send)


def describe_limits(items: list[RateLimitItem]) -> str:
    return ", ".join(str(item) for item in items)  # "1200 per 1 minute"
