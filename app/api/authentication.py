"""Authentication before the body: every `/v1` request is checked from its headers (a WebSocket's also from
`?token=`) before anything reads or parses its body, so a keyless 30 MB upload costs one header look-up.
Failed attempts count per client address (SEVLN_AUTH_FAILURE_LIMIT); while an address is over that limit its
unknown keys get 429, but a valid key from it keeps working, so robots behind one NAT cannot lock each other
out (which is why bootstrap keys must be long and generated ones carry 128 bits)."""

from __future__ import annotations

import logging
from urllib.parse import parse_qsl

from starlette.types import ASGIApp, Receive, Scope, Send

from app.api.auth import PRINCIPAL, bearer_token
from app.api.errors import error_response
from app.api.rate_limits import RequestRateLimit, address_of, describe_limits

log = logging.getLogger(__name__)
PROTECTED_PREFIX = "/v1/"  # everything under /v1 needs a key; probes, the page and the schema do not
TOO_MANY_GUESSES = 4429
TRY_AGAIN_LATER = 1013  # the WebSocket close code for "the server cannot serve this now"


def token_of(scope: Scope) -> str | None:
    """The bearer token of the headers, or (WebSockets only, as the contract allows) the `token` parameter."""
    headers = dict(scope.get("headers") or [])
    token = bearer_token(headers.get(b"authorization", b"").decode("latin-1") or None)
    if token or scope["type"] != "websocket":
        return token
    query = scope.get("query_string", b"").decode("latin-1")
    return next((value for name, value in parse_qsl(query) if name == "token" and value), None)


class AuthenticationMiddleware:
    """Refuse a `/v1` HTTP request without a valid key with 401 (429 while its address is locked out) before
    its body is read; pass a valid one on with its principal. A WebSocket with a bad token is counted too and
    refused with 4429 while locked out (otherwise its route closes it with 4401 and the reason)."""

    def __init__(self, app: ASGIApp, *, failures: RequestRateLimit | None) -> None:
        self.app = app
        self.failures = failures

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket") or not scope.get("path", "").startswith(
            PROTECTED_PREFIX
        ):
            await self.app(scope, receive, send)
            return
        resources = scope["app"].state.resources
        if resources.settings.open_mode:
            await self.app(scope, receive, send)
            return
        token = token_of(scope)
        try:
            principal = await resources.fleets.authenticate(token) if token else None
        except Exception as exc:  # noqa: BLE001 - an unreachable key store is a 503 to retry, never a 500
            log.warning("could not check an API key: %s", exc)
            detail = "The API key could not be checked (the key store is unavailable); retry shortly."
            await self._refuse(scope, receive, send, 503, "Unavailable", detail, {"Retry-After": "2"})
            return
        if principal is not None:
            scope.setdefault("state", {})[PRINCIPAL] = principal
            await self.app(scope, receive, send)
            return
        bucket = f"authfail:{address_of(scope)}"
        wait = await self.failures.exhausted(bucket) if self.failures is not None else None
        if wait is not None:
            detail = (
                "Too many requests with an unknown key from this address (the limit is "
                f"{describe_limits(self.failures.items if self.failures else [])}); retry in {wait} s. "
                "Requests with a valid key are not affected."
            )
            await self._refuse(
                scope, receive, send, 429, "TooManyRequests", detail, {"Retry-After": str(wait)}
            )
            return
        if self.failures is not None:
            await self.failures.retry_after(bucket)
        if scope["type"] == "websocket":
            await self.app(scope, receive, send)  # the route closes it with 4401 and the sentence
            return
        detail = (
            "The API key is not valid."
            if token
            else "An API key is required: send 'Authorization: Bearer <key>'."
        )
        await self._refuse(scope, receive, send, 401, "Unauthorized", detail, {"WWW-Authenticate": "Bearer"})

    @staticmethod
    async def _refuse(
        scope: Scope,
        receive: Receive,
        send: Send,
        status: int,
        code: str,
        detail: str,
        headers: dict[str, str],
    ) -> None:
        if scope["type"] == "websocket":
            # accepted first, then closed with the code and reason: a close before accepting would reach a real
            # client as a bare HTTP 403
            await receive()  # websocket.connect
            await send({"type": "websocket.accept"})
            code_ws = TOO_MANY_GUESSES if status == 429 else TRY_AGAIN_LATER
            await send({"type": "websocket.close", "code": code_ws, "reason": detail[:120]})
            return
        if _has_body(scope):  # never read: close the connection rather than have the server drain it
            headers = {**headers, "Connection": "close"}
        await error_response(status, code, detail, headers)(scope, receive, send)


def _has_body(scope: Scope) -> bool:
    for name, value in scope.get("headers") or []:
        if name == b"transfer-encoding" or (name == b"content-length" and value.strip() not in (b"", b"0")):
            return True
    return False
