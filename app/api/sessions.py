"""Routes of sessions, steps, finish and the map (thin: parse, authorise, call the service)."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Query, Request, status

from app.api.auth import ReaderCaller, RobotCaller
from app.services.paging import Page
from app.services.sessions.schemas import (
    FinishIn,
    FinishOut,
    MapOut,
    SessionCreate,
    SessionOut,
    StepIn,
    StepOut,
    WalkOnIn,
    WalkOnOut,
)
from app.services.sessions.service import SessionService


def get_service(request: Request) -> SessionService:
    return request.app.state.resources.sessions


SessionsDep = Annotated[SessionService, Depends(get_service)]
router = APIRouter(prefix="/v1/sessions", tags=["sessions"])


@router.post("", status_code=status.HTTP_201_CREATED)
async def create_session(body: SessionCreate, service: SessionsDep, caller: RobotCaller) -> SessionOut:
    """Start an episode: landmarks are extracted and N experiences retrieved."""
    return await service.create(body, caller)


@router.get("")
async def list_sessions(
    service: SessionsDep,
    caller: ReaderCaller,
    status_: Annotated[Literal["active", "stopped", "finished"] | None, Query(alias="status")] = None,
    environment_id: str | None = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    cursor: str | None = None,
) -> Page[SessionOut]:
    """Sessions, oldest first, with cursor paging."""
    return await service.page(
        caller, status=status_, environment_id=environment_id, limit=limit, cursor=cursor
    )


@router.get("/{session_id}")
async def get_session(session_id: str, service: SessionsDep, caller: ReaderCaller) -> SessionOut:
    return await service.get(session_id, caller)


@router.post("/{session_id}/steps")
async def post_step(session_id: str, body: StepIn, service: SessionsDep, caller: RobotCaller) -> StepOut:
    """Decide one step; re-sending the last step_index returns the stored decision. Only the key that started
    the session (or an admin) may."""
    return await service.step(session_id, body, caller)


@router.post("/{session_id}/walk-on")
async def post_walk_on(
    session_id: str, body: WalkOnIn, service: SessionsDep, caller: RobotCaller
) -> WalkOnOut:
    """One place of the walk past the stop that the stopping step asked for (`walk_on`); a robot may decline
    it and finish instead. Re-sending a place returns the stored answer. Only the key that started the session
    (or an admin) may."""
    return await service.walk_on(session_id, body, caller)


@router.post("/{session_id}/finish", status_code=status.HTTP_202_ACCEPTED)
async def finish_session(
    session_id: str, service: SessionsDep, caller: RobotCaller, body: FinishIn | None = None
) -> FinishOut:
    """Close the episode and queue its reflection job. Only the key that started the session (or an admin)
    may."""
    return await service.finish(session_id, body or FinishIn(), caller)


@router.get("/{session_id}/map")
async def get_map(session_id: str, service: SessionsDep, caller: ReaderCaller) -> MapOut:
    """The verbal topological map after the latest step."""
    return await service.map(session_id, caller)
