"""Routes of environments."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Path, Query, Request, Response, status

from app.api.auth import ReaderCaller, RobotCaller
from app.services.environments.schemas import EnvironmentIn, EnvironmentOut
from app.services.environments.service import EnvironmentService


def get_service(request: Request) -> EnvironmentService:
    return request.app.state.resources.environments


EnvironmentsDep = Annotated[EnvironmentService, Depends(get_service)]
EnvId = Annotated[str, Path(min_length=1, max_length=200)]
router = APIRouter(prefix="/v1/environments", tags=["environments"])


@router.put("/{environment_id}", responses={201: {"model": EnvironmentOut}})
async def put_environment(
    environment_id: EnvId,
    body: EnvironmentIn,
    response: Response,
    service: EnvironmentsDep,
    caller: RobotCaller,
) -> EnvironmentOut:
    """Register (201) a navigation graph in the caller's fleet; replacing a different graph (200) needs the
    fleet's admin (re-sending the same graph is a 200 for anyone)."""
    out, created = await service.put(environment_id, body, caller)
    response.status_code = status.HTTP_201_CREATED if created else status.HTTP_200_OK
    return out


@router.get("/{environment_id}")
async def get_environment(
    environment_id: EnvId,
    service: EnvironmentsDep,
    caller: ReaderCaller,
    version: Annotated[int | None, Query(ge=1, description="An earlier version of the graph.")] = None,
) -> EnvironmentOut:
    """The graph now, or at an earlier `version` (every replacement keeps the one before)."""
    return await service.get(environment_id, caller, version)
