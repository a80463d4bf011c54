"""API keys with roles: `Authorization: Bearer <key>` (WebSockets may use `?token=`)."""

from __future__ import annotations

import hmac
from collections.abc import Awaitable, Callable
from typing import Annotated

from fastapi import Depends, Request

from app.services.errors import Forbidden, Unauthorized
from app.services.principal import OPEN, Principal, fingerprint
from app.settings import Role, Settings


def authenticate(settings: Settings, token: str | None) -> Principal:
    """The principal for a bearer token; open mode (no keys configured) makes everyone admin."""
    if settings.open_mode:
        return OPEN
    if not token:
        raise Unauthorized("An API key is required: send 'Authorization: Bearer <key>'.")
    for key, role in settings.keys.items():
        if hmac.compare_digest(key.encode(), token.encode()):
            return Principal(role=role, key_id=fingerprint(key))
    raise Unauthorized("The API key is not valid.")


def authorize(principal: Principal, roles: frozenset[Role]) -> Principal:
    if principal.role == "admin" or principal.role in roles:
        return principal
    allowed = " or ".join(sorted(roles | {"admin"}))
    raise Forbidden(f"This needs the {allowed} role; the key has the {principal.role} role.")


def bearer_token(header: str | None) -> str | None:
    if not header:
        return None
    scheme, _, value = header.partition(" ")
    return value.strip() or None if scheme.lower() == "bearer" else None


def require(*roles: Role) -> Callable[[Request], Awaitable[Principal]]:
    """A dependency that authenticates the request and checks its role (admin may do everything)."""
    wanted = frozenset(roles)

    async def dependency(request: Request) -> Principal:
        settings: Settings = request.app.state.resources.settings
        principal = authenticate(settings, bearer_token(request.headers.get("authorization")))
        return authorize(principal, wanted)

    return dependency


RobotCaller = Annotated[Principal, Depends(require("robot"))]
ReaderCaller = Annotated[Principal, Depends(require("robot", "viewer"))]
ViewerCaller = Annotated[Principal, Depends(require("viewer"))]
AdminCaller = Annotated[Principal, Depends(require("admin"))]
