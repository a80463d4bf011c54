"""Routes of experience curation (admin writes; viewers read and search)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request, Response, status
from fastapi.responses import StreamingResponse

from app.api.auth import AdminCaller, ViewerCaller
from app.core.experience import Experience, ExperienceStatus
from app.services.errors import Invalid, PayloadTooLarge
from app.services.experiences.imports import ImportLimits
from app.services.experiences.schemas import (
    ExperienceCreate,
    ExperiencePatch,
    HistoryEntry,
    ImportResult,
    SearchHit,
    SearchIn,
)
from app.services.experiences.service import ExperienceService
from app.services.paging import Page


def get_service(request: Request) -> ExperienceService:
    return request.app.state.resources.experiences


ExperiencesDep = Annotated[ExperienceService, Depends(get_service)]
router = APIRouter(prefix="/v1/experiences", tags=["experiences"])
JSONL = "application/x-ndjson"


@router.get("")
async def list_experiences(
    service: ExperiencesDep,
    caller: ViewerCaller,
    landmark: str | None = None,
    status_: Annotated[ExperienceStatus | None, Query(alias="status")] = None,
    environment_id: str | None = None,
    source_session_id: str | None = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    cursor: str | None = None,
) -> Page[Experience]:
    """Experiences, oldest first, filtered and paged by cursor."""
    return await service.page(
        caller,
        limit=limit,
        cursor=cursor,
        landmark=landmark,
        status=status_,
        environment_id=environment_id,
        source_session_id=source_session_id,
    )


@router.post("", status_code=status.HTTP_201_CREATED)
async def create_experience(
    body: ExperienceCreate, service: ExperiencesDep, caller: AdminCaller
) -> Experience:
    return await service.create(body, caller)


@router.post("/search")
async def search_experiences(
    body: SearchIn, service: ExperiencesDep, caller: ViewerCaller
) -> list[SearchHit]:
    """Active experiences most similar to the landmarks (extracted from `query` when not given)."""
    return await service.search(body, caller)


@router.get("/export", response_class=StreamingResponse, responses={200: {"content": {JSONL: {}}}})
async def export_experiences(
    service: ExperiencesDep,
    caller: AdminCaller,
    landmark: str | None = None,
    status_: Annotated[ExperienceStatus | None, Query(alias="status")] = None,
    environment_id: str | None = None,
) -> StreamingResponse:
    """Every matching experience as JSON Lines (one contract experience object per line)."""
    for name, value in (("landmark", landmark), ("environment_id", environment_id)):
        if value is not None and "\x00" in value:  # PostgreSQL stores no NUL; refuse before the stream starts
            raise Invalid(f"{name} holds a NUL character (\\u0000), which no stored value can.")
    stream = service.export(caller, landmark=landmark, status=status_, environment_id=environment_id)
    return StreamingResponse(stream, media_type=JSONL)


@router.post(
    "/import",
    openapi_extra={"requestBody": {"required": True, "content": {JSONL: {"schema": {"type": "string"}}}}},
)
async def import_experiences(
    request: Request,
    service: ExperiencesDep,
    caller: AdminCaller,
    keep_status: Annotated[
        bool,
        Query(
            description="Keep each line's `status` and `provenance` as the file gives them (a restore of this "
            "fleet's own export). Otherwise the fleet's admission decides: `verified` quarantines every "
            "imported experience until an admin approves it."
        ),
    ] = False,
) -> ImportResult:
    """JSON Lines of experiences, read as they arrive and applied in batches: new ids are created, newer
    versions update, the rest are skipped; re-sending a file finishes what an interrupted import left."""
    resources = request.app.state.resources
    settings = resources.settings
    limits = ImportLimits(
        max_bytes=settings.max_import_bytes,
        max_line_bytes=settings.max_body_bytes,
        batch=settings.import_batch,
        pause_s=settings.import_pause_s,
        keep_status=keep_status,
        admission=await resources.fleets.admission(caller.fleet) or settings.experience_admission,
    )
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and int(declared) > limits.max_bytes:
        raise PayloadTooLarge(
            f"The import body is larger than {limits.max_bytes} bytes (SEVLN_MAX_IMPORT_BYTES); nothing was "
            "applied. Split the file."
        )
    return await service.import_stream(request.stream(), caller, limits)


@router.get("/{experience_id}")
async def get_experience(experience_id: str, service: ExperiencesDep, caller: ViewerCaller) -> Experience:
    return await service.get(experience_id, caller)


@router.patch("/{experience_id}")
async def patch_experience(
    experience_id: str, body: ExperiencePatch, service: ExperiencesDep, caller: AdminCaller
) -> Experience:
    """Edit fields or change status (re-embeds); send `version` to guard against concurrent edits."""
    return await service.patch(experience_id, body, caller)


@router.delete("/{experience_id}", status_code=status.HTTP_204_NO_CONTENT)
async def delete_experience(experience_id: str, service: ExperiencesDep, caller: AdminCaller) -> Response:
    await service.delete(experience_id, caller)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get("/{experience_id}/history")
async def experience_history(
    experience_id: str, service: ExperiencesDep, caller: ViewerCaller
) -> list[HistoryEntry]:
    """Every create, edit, status change and delete, oldest first (kept after a delete)."""
    return await service.history(experience_id, caller)
