"""Routes of jobs."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request

from app.api.auth import ReaderCaller
from app.services.jobs.schemas import JobOut
from app.services.jobs.service import JobService


def get_service(request: Request) -> JobService:
    return request.app.state.resources.jobs


JobsDep = Annotated[JobService, Depends(get_service)]
router = APIRouter(prefix="/v1/jobs", tags=["jobs"])


@router.get("/{job_id}")
async def get_job(
    job_id: str,
    service: JobsDep,
    caller: ReaderCaller,
    wait_s: Annotated[
        float,
        Query(
            ge=0,
            le=30,
            description="Long poll: answer as soon as the job is done or failed, or after this many seconds "
            "(0, the default, answers at once).",
        ),
    ] = 0.0,
) -> JobOut:
    """A background job: status, attempts, result (`experience_ids`) and the last error."""
    return await service.get(job_id, caller.fleet, wait_s)
