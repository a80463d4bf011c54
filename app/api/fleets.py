"""Routes of fleets and their API keys (an operator: every fleet; a fleet's admin: its own), and `GET /v1/me`."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Path, Request, status

from app.api.auth import KeyManagerCaller, require
from app.core.fleet import FLEET_ID_PATTERN
from app.services.fleets.schemas import (
    Caller,
    FleetCreate,
    FleetOut,
    FleetPatch,
    KeyCreate,
    KeyOut,
    KeySecret,
)
from app.services.fleets.service import FleetService
from app.services.principal import Principal


def get_service(request: Request) -> FleetService:
    return request.app.state.resources.fleets


FleetsDep = Annotated[FleetService, Depends(get_service)]
FleetId = Annotated[str, Path(pattern=FLEET_ID_PATTERN, max_length=24)]
KeyId = Annotated[str, Path(min_length=1, max_length=40)]
AnyCaller = Annotated[Principal, Depends(require("robot", "viewer", "admin", "operator"))]
OperatorCaller = Annotated[Principal, Depends(require("operator"))]
router = APIRouter(prefix="/v1", tags=["fleets"])


@router.get("/me")
async def who_am_i(caller: AnyCaller) -> Caller:
    """The calling key's role, fleet and fingerprint."""
    return Caller(
        role=caller.role, fleet_id=caller.fleet, fingerprint=caller.key_id, operator=caller.operator
    )


@router.post("/fleets", status_code=status.HTTP_201_CREATED)
async def create_fleet(body: FleetCreate, service: FleetsDep, caller: OperatorCaller) -> FleetOut:
    """A new, empty fleet (operator only)."""
    return await service.create_fleet(body, caller)


@router.get("/fleets")
async def list_fleets(service: FleetsDep, caller: KeyManagerCaller) -> list[FleetOut]:
    """Every fleet (operator), or the caller's own (a fleet's admin)."""
    return await service.list_fleets(caller)


@router.get("/fleets/{fleet_id}")
async def get_fleet(fleet_id: FleetId, service: FleetsDep, caller: KeyManagerCaller) -> FleetOut:
    return await service.get_fleet(fleet_id, caller)


@router.patch("/fleets/{fleet_id}")
async def patch_fleet(
    fleet_id: FleetId, body: FleetPatch, service: FleetsDep, caller: KeyManagerCaller
) -> FleetOut:
    """Rename the fleet or set its admission policy for new experience (`admission`; null: the server's)."""
    return await service.patch_fleet(fleet_id, body, caller)


@router.post("/fleets/{fleet_id}/keys", status_code=status.HTTP_201_CREATED)
async def create_key(
    fleet_id: FleetId, body: KeyCreate, service: FleetsDep, caller: KeyManagerCaller
) -> KeySecret:
    """A new key of the fleet; its secret is in this answer only (SQL keeps its SHA-256)."""
    return await service.create_key(fleet_id, body, caller)


@router.get("/fleets/{fleet_id}/keys")
async def list_keys(fleet_id: FleetId, service: FleetsDep, caller: KeyManagerCaller) -> list[KeyOut]:
    """The fleet's keys created through the API, revoked ones included (never a secret)."""
    return await service.list_keys(fleet_id, caller)


@router.post("/fleets/{fleet_id}/keys/{key_id}/rotate")
async def rotate_key(
    fleet_id: FleetId, key_id: KeyId, service: FleetsDep, caller: KeyManagerCaller
) -> KeySecret:
    """A new secret for the key (same id and role); the old secret stops working."""
    return await service.rotate_key(fleet_id, key_id, caller)


@router.delete("/fleets/{fleet_id}/keys/{key_id}")
async def revoke_key(
    fleet_id: FleetId, key_id: KeyId, service: FleetsDep, caller: KeyManagerCaller
) -> KeyOut:
    """Revoke the key: it stops working (in every API process within SEVLN_KEY_CACHE_S seconds)."""
    return await service.revoke_key(fleet_id, key_id, caller)
