"""ASGI middleware of the service: request count and latency per route, the request body size limit (counted as
the body arrives, chunked or not), and open mode's loopback-only guard."""

from __future__ import annotations

import asyncio
import ipaddress
import re
import time
from collections.abc import Iterable
from typing import Any
from urllib.parse import urlsplit

from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api.errors import error_response
from app.observability import ServiceMetrics

# What Starlette's TestClient calls its client. No network peer can be named so: uvicorn's client is the
# socket's address, or the one a trusted proxy forwarded.
IN_PROCESS_CLIENTS = frozenset({"testclient"})


class RequestMetricsMiddleware:
    """Pure ASGI middleware: request count/latency per route template (every answer, refusals included), and
    a 503 for a request cut off by the end of the shutdown grace."""

    def __init__(self, app: ASGIApp, *, metrics: ServiceMetrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status: dict[str, Any] = {"code": 500, "started": False}

        async def send_wrapper(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"], status["started"] = message["status"], True
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        except asyncio.CancelledError:
            # uvicorn cancels what is still running when SEVLN_SHUTDOWN_GRACE_S is over: say so (503, retry
            # elsewhere or later) rather than leave uvicorn's bare 500
            if not status["started"]:
                status["code"] = 503
                detail = "The server is shutting down; nothing more was done for this request, retry it."
                await error_response(503, "Unavailable", detail, {"Retry-After": "1"})(scope, receive, send)
            raise
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            method = scope.get("method", "GET")
            self.metrics.requests.labels(method, template, str(status["code"])).inc()
            self.metrics.latency.labels(method, template).observe(time.perf_counter() - start)


class BodyTooLarge(HTTPException):
    """Raised from `receive` once the body passes the limit; FastAPI re-raises HTTP errors met while reading a
    body, so the error handler answers it as 413 `PayloadTooLarge`."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, f"The request body is larger than {limit} bytes.")


class BodyLimitMiddleware:
    """Refuse bodies over the route's limit with 413 (`max_large_body_bytes` for the routes in `large`,
    `max_body_bytes` for the rest): a declared Content-Length at once, before reading, and any
    body (chunked included) as soon as the bytes received pass the limit; nothing is buffered here.

    Starlette's own RequestBodyLimitMiddleware (FastAPI's `max_body_size`) counts the same way but answers a
    declared over-long body in plain text from outside the app, which breaks the contract's error shape.
    Paths in `own_limit` (the streamed experience import) count their bytes themselves, against their own limit."""

    def __init__(
        self,
        app: ASGIApp,
        *,
        max_body_bytes: int,
        large: Iterable[tuple[str, str]] = (),
        max_large_body_bytes: int | None = None,
        own_limit: frozenset[str] = frozenset(),
    ) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.large = [(method, re.compile(pattern)) for method, pattern in large]
        self.max_large_body_bytes = max_large_body_bytes or max_body_bytes
        self.own_limit = own_limit

    def limit_for(self, scope: Scope) -> int:
        """The large limit for the (method, path) patterns in `large`, the default one for every other route."""
        method, path = scope.get("method", ""), scope.get("path", "")
        if any(method == m and pattern.fullmatch(path) for m, pattern in self.large):
            return self.max_large_body_bytes
        return self.max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("path") in self.own_limit:
            await self.app(scope, receive, send)
            return
        limit = self.limit_for(scope)
        length = _content_length(scope)
        if length is not None and length > limit:
            await self._refuse(scope, receive, send, limit)
            return
        received = 0
        exceeded = started = refused = False

        async def counting_receive() -> Message:
            nonlocal received, exceeded
            if exceeded:
                raise BodyTooLarge(limit)
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    exceeded = True
                    raise BodyTooLarge(limit)
            return message

        async def guarded_send(message: Message) -> None:
            nonlocal started, refused
            if exceeded and not started:
                # whatever the app made of the refused read (a 400 from a parser, a 422 from a handler that
                # caught it), the answer is the 413; what the app sends after it is dropped
                started = refused = True
                await self._refuse(scope, receive, send, limit)
                return
            if refused:
                return
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, counting_receive, guarded_send)
        except Exception:
            if not exceeded:
                raise
            if not started:
                await self._refuse(scope, receive, send, limit)

    async def _refuse(self, scope: Scope, receive: Receive, send: Send, limit: int) -> None:
        detail = f"The request body is larger than {limit} bytes."
        await error_response(413, "PayloadTooLarge", detail, {"Connection": "close"})(scope, receive, send)


class LoopbackOnlyMiddleware:
    """Open mode (no API keys) makes every caller admin, so only this machine may call: refuse clients that are
    not loopback whatever address the server was bound to (a same-host proxy forwards the real client, which
    uvicorn puts in the scope), and requests whose Host or Origin is not a loopback name, which is what a DNS
    rebinding page or a cross-site WebSocket sends. HTTP gets 403 `Forbidden`; a WebSocket is closed with 4403
    before it is accepted."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        why = refusal(scope)
        if why is None:
            await self.app(scope, receive, send)
            return
        if scope["type"] == "websocket":
            await receive()  # websocket.connect
            await send({"type": "websocket.close", "code": 4403, "reason": why[:120]})
            return
        await error_response(403, "Forbidden", why)(scope, receive, send)


def refusal(scope: Scope) -> str | None:
    """Why open mode refuses this connection, or None when it is loopback through and through."""
    client = scope.get("client")
    if client is not None and not (client[0] in IN_PROCESS_CLIENTS or is_loopback_address(client[0])):
        return (
            f"This server runs without API keys and answers only this machine; {client[0]} is not loopback "
            "(configure SEVLN_API_KEYS to serve other machines)."
        )
    headers = dict(scope.get("headers") or [])
    host = headers.get(b"host", b"").decode("latin-1")
    if host and not is_loopback_name(_hostname(host)):
        return (
            f"This server runs without API keys and answers only loopback names; the Host {host!r} is not one "
            "(browse it as 127.0.0.1 or localhost)."
        )
    origin = headers.get(b"origin", b"").decode("latin-1")
    # "null" too: a sandboxed frame of any site sends it
    if origin and not is_loopback_name(urlsplit(origin).hostname or ""):
        return (
            f"This server runs without API keys and answers only pages served from this machine; the Origin "
            f"{origin!r} is not one."
        )
    return None


def is_loopback_address(host: str) -> bool:
    """127.0.0.0/8 and ::1, also as an IPv4-mapped IPv6 address (::ffff:127.0.0.1, what a dual-stack socket
    reports)."""
    try:
        address = ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        return host == "localhost"
    mapped = getattr(address, "ipv4_mapped", None)
    return address.is_loopback or (mapped is not None and mapped.is_loopback)


def is_loopback_name(host: str) -> bool:
    """A Host or Origin name that no one else can point at this machine: loopback addresses, localhost and
    *.localhost, names under the reserved .test (RFC 6761) and single labels. DNS rebinding needs a name of
    the public DNS, which has a dot and no reserved top level; the in-process test clients use `testserver`,
    `test` and `bench.test`."""
    host = host.lower().rstrip(".")
    if not host:
        return False
    if is_loopback_address(host):
        return True
    try:
        ipaddress.ip_address(host.strip("[]"))
        return False  # an address that is not loopback
    except ValueError:
        pass
    return "." not in host or host.endswith((".localhost", ".test"))


def _hostname(host_header: str) -> str:
    return urlsplit(f"//{host_header}").hostname or ""


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", []):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None
