"""Routes of the overview: read-only figures and session summaries for dashboards (viewer role)."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Query, Request

from app.api.auth import ViewerCaller
from app.services.overview.schemas import Overview, SessionSummary, SessionSummaryPage
from app.services.overview.service import OverviewService


def get_service(request: Request) -> OverviewService:
    """Stateless over the shared database: every API process answers the same."""
    return OverviewService(db=request.app.state.resources.db)


OverviewDep = Annotated[OverviewService, Depends(get_service)]
router = APIRouter(prefix="/v1/overview", tags=["overview"])


@router.get("")
async def get_overview(
    request: Request,
    service: OverviewDep,
    caller: ViewerCaller,
    window_s: Annotated[
        float, Query(ge=5, le=3600, description="The recent window of the step figures, in seconds.")
    ] = 60.0,
    evolution_window: Annotated[
        int, Query(ge=1, le=500, description="How many finished sessions each rolling mean spans.")
    ] = 20,
) -> Overview:
    """Active robots, steps/s, step latency, the reflection backlog, the store and the self-evolution curve,
    computed from SQL over a recent window; `caller` says which role the key has, `open_mode` whether the server
    has no keys at all (the dashboard shows a banner)."""
    overview = await service.overview(caller, window_s=window_s, evolution_window=evolution_window)
    return overview.model_copy(update={"open_mode": request.app.state.settings.open_mode})


@router.get("/sessions")
async def list_session_summaries(
    service: OverviewDep,
    caller: ViewerCaller,
    status_: Annotated[Literal["active", "stopped", "finished"] | None, Query(alias="status")] = None,
    outcome: Annotated[
        Literal["failed"] | None,
        Query(description="`failed`: finished with `sr` 0 or with feedback saying it failed."),
    ] = None,
    environment_id: str | None = None,
    session_id: Annotated[
        list[str] | None, Query(max_length=100, description="Only these sessions (repeat the parameter).")
    ] = None,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    cursor: str | None = None,
) -> SessionSummaryPage:
    """Sessions newest first, each with its latest step and reflection job."""
    return await service.sessions(
        caller,
        status=status_,
        outcome=outcome,
        environment_id=environment_id,
        session_ids=session_id,
        limit=limit,
        cursor=cursor,
    )


@router.get("/sessions/{session_id}")
async def get_session_summary(session_id: str, service: OverviewDep, caller: ViewerCaller) -> SessionSummary:
    """One session as the list shows it, with its reference path and feedback."""
    return await service.session(session_id, caller)
