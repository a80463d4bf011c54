"""API keys with roles in fleets: `Authorization: Bearer <key>` (WebSockets may use `?token=`)."""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Iterable
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.routing import APIRoute

from app.services.errors import Forbidden, Unauthorized
from app.services.fleets.service import FleetService
from app.services.principal import OPEN, Principal
from app.settings import Role, Settings

PRINCIPAL = "principal"  # the key in scope["state"] where the authentication middleware leaves the principal


async def authenticate(settings: Settings, fleets: FleetService, token: str | None) -> Principal:
    """The principal for a bearer token; open mode (no bootstrap keys) makes everyone admin and operator."""
    if settings.open_mode:
        return OPEN
    if not token:
        raise Unauthorized("An API key is required: send 'Authorization: Bearer <key>'.")
    principal = await fleets.authenticate(token)
    if principal is None:
        raise Unauthorized("The API key is not valid.")
    return principal


def admitted(roles: frozenset[Role]) -> frozenset[Role]:
    """The roles `require(*roles)` lets through: a fleet's admin wherever any fleet role is (never on what only
    an operator may do)."""
    return roles | {"admin"} if roles - {"operator"} else roles


def authorize(principal: Principal, roles: frozenset[Role]) -> Principal:
    """A fleet's admin may do what any role of its fleet may; an operator only what names the operator role."""
    allowed = admitted(roles)
    if principal.role in allowed or (principal.operator and "operator" in allowed):
        return principal
    raise Forbidden(
        f"This needs the {' or '.join(sorted(allowed))} role; the key has the {principal.role} role."
    )


def authenticated(scope: Any) -> Principal | None:
    """The principal app.api.authentication's middleware left for this request, if it ran and the key was valid."""
    state = scope.get("state")
    found = state.get(PRINCIPAL) if isinstance(state, dict) else None
    return found if isinstance(found, Principal) else None


def bearer_token(header: str | None) -> str | None:
    if not header:
        return None
    scheme, _, value = header.partition(" ")
    return value.strip() or None if scheme.lower() == "bearer" else None


def require(*roles: Role) -> Callable[[Request], Awaitable[Principal]]:
    """A dependency that authenticates the request and checks its role (admin may do everything in its fleet)."""
    wanted = frozenset(roles)

    async def dependency(request: Request) -> Principal:
        resources = request.app.state.resources
        principal = authenticated(request.scope)  # checked before the body by AuthenticationMiddleware
        if principal is None:
            token = bearer_token(request.headers.get("authorization"))
            principal = await authenticate(resources.settings, resources.fleets, token)
        return authorize(principal, wanted)

    dependency.roles = admitted(wanted)  # type: ignore[attr-defined]  # read by document_roles
    return dependency


def route_roles(route: APIRoute) -> list[str] | None:
    """The roles a route's `require(...)` admits (`admitted`), or None if it is public."""
    for dep in route.dependant.dependencies:
        roles: frozenset[str] | None = getattr(dep.call, "roles", None)
        if roles is not None:
            return sorted(roles)
    return None


def document_roles(app: FastAPI, routers: Iterable[APIRouter]) -> None:
    """Write each operation's admitted roles into the OpenAPI document as `x-roles` (the contract says who may
    call what; the role × fleet matrix test reads it back)."""
    routers = list(routers)
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = build()
        for route in (r for router in routers for r in router.routes):
            if not isinstance(route, APIRoute) or not route.include_in_schema:
                continue
            roles = route_roles(route)
            for method in route.methods or ():
                operation = schema["paths"].get(route.path_format, {}).get(method.lower())
                if operation is not None:
                    operation["x-roles"] = roles or []
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


RobotCaller = Annotated[Principal, Depends(require("robot"))]
ReaderCaller = Annotated[Principal, Depends(require("robot", "viewer"))]
ViewerCaller = Annotated[Principal, Depends(require("viewer"))]
AdminCaller = Annotated[Principal, Depends(require("admin"))]
# Fleet and key management: an operator, or a fleet's admin for its own fleet (the service checks which).
KeyManagerCaller = Annotated[Principal, Depends(require("admin", "operator"))]
