"""Routes of tasks: the server-held truth sessions are scored against (registered by a fleet's admin)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Path, Query, Request, Response, status

from app.api.auth import AdminCaller, ReaderCaller
from app.services.paging import Page
from app.services.tasks.schemas import TaskIn, TaskOut
from app.services.tasks.service import TaskService


def get_service(request: Request) -> TaskService:
    return request.app.state.resources.tasks


TasksDep = Annotated[TaskService, Depends(get_service)]
TaskId = Annotated[str, Path(min_length=1, max_length=200)]
router = APIRouter(prefix="/v1/tasks", tags=["tasks"])


@router.put("/{task_id}", responses={201: {"model": TaskOut}})
async def put_task(
    task_id: TaskId, body: TaskIn, response: Response, service: TasksDep, caller: AdminCaller
) -> TaskOut:
    """Register (201) or replace (200) a task, pinned to the environment's current version; the environment's
    graph must have been registered by an admin (409 otherwise)."""
    out, created = await service.put(task_id, body, caller)
    response.status_code = status.HTTP_201_CREATED if created else status.HTTP_200_OK
    return out


@router.get("")
async def list_tasks(
    service: TasksDep,
    caller: ReaderCaller,
    environment_id: str | None = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    cursor: str | None = None,
) -> Page[TaskOut]:
    """The fleet's tasks, oldest first, with cursor paging."""
    return await service.page(caller, environment_id=environment_id, limit=limit, cursor=cursor)


@router.get("/{task_id}")
async def get_task(task_id: TaskId, service: TasksDep, caller: ReaderCaller) -> TaskOut:
    return await service.get(task_id, caller)


@router.delete("/{task_id}", status_code=status.HTTP_204_NO_CONTENT)
async def delete_task(task_id: TaskId, service: TasksDep, caller: AdminCaller) -> None:
    """Remove a task; sessions that ran it keep their scores and the path they were scored on."""
    await service.delete(task_id, caller)
