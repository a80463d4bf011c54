"""Server-held tasks: the instruction, environment version and reference path (or goal) an episode is scored
against. Only a fleet's admin registers them, on an environment version an admin registered, so the truth that
self-evolution learns from never comes from a robot (docs/service.md, "Threat model")."""

from __future__ import annotations

import math

from app.core.navgraph import NavigationGraph
from app.db.engine import Database
from app.db.models import TaskRow, utcnow
from app.services.environments import repository as environments_repo
from app.services.environments.graphs import EnvironmentGraphs
from app.services.errors import Conflict, Invalid, NotFound
from app.services.paging import BadCursor, Page, split_page
from app.services.principal import Principal, is_admin_actor
from app.services.tasks import repository as repo
from app.services.tasks.schemas import TaskIn, TaskOut


def task_out(row: TaskRow) -> TaskOut:
    return TaskOut(
        id=row.id,
        instruction=row.instruction,
        environment_id=row.environment_id,
        environment_version=row.environment_version,
        reference_path=list(row.reference_path) if row.reference_path else None,
        goal=row.goal,
        created_by=row.created_by,
        created_at=row.created_at,
        updated_at=row.updated_at,
    )


def _check_truth(graph: NavigationGraph, environment_id: str, body: TaskIn) -> None:
    """Every place of the task is on the graph, and its start reaches its goal (off the event loop)."""
    places = list(body.reference_path or []) + ([body.goal] if body.goal else [])
    unknown = sorted({p for p in places if p not in graph})
    if unknown:
        raise Invalid(f"The task names places not in environment {environment_id}: {', '.join(unknown[:5])}.")
    path = body.reference_path
    if path and not math.isfinite(graph.distance(path[0], path[-1])):
        raise Invalid(
            f"The reference path's start {path[0]} does not reach its goal {path[-1]} in environment "
            f"{environment_id}."
        )


class TaskService:
    def __init__(self, *, db: Database, graphs: EnvironmentGraphs) -> None:
        self.db = db
        self.graphs = graphs

    async def put(self, task_id: str, body: TaskIn, principal: Principal) -> tuple[TaskOut, bool]:
        """Register or replace a task, pinned to the environment's current version (which an admin must have
        registered: a robot-registered graph is the robot's word, not the server's truth)."""
        async with self.db() as db:
            env = await environments_repo.get(db, principal.fleet, body.environment_id)
            if env is None:
                raise NotFound(f"There is no environment {body.environment_id}.")
            version = await environments_repo.get_version(db, principal.fleet, env.id, env.version)
            graph = await self.graphs.at(db, principal.fleet, env.id, env.version)
        if version is None or graph is None:
            raise NotFound(f"There is no environment {body.environment_id}.")
        if not is_admin_actor(version.created_by):
            raise Conflict(
                f"Version {env.version} of environment {env.id} was registered by a robot; a task's truth must "
                "be the server's, so send the graph with an admin key first (PUT /v1/environments/{id}: the same "
                "graph again makes a new version the admin vouches for)."
            )
        await self.graphs.work.run(principal.fleet, _check_truth, graph, env.id, body)
        goal = body.goal or (body.reference_path or [""])[-1]
        now = utcnow()
        async with self.db.begin() as db:
            row = await repo.get(db, principal.fleet, task_id, for_update=True)
            created = row is None
            if row is None:
                row = TaskRow(fleet_id=principal.fleet, id=task_id, created_at=now)
                db.add(row)
            row.instruction = body.instruction
            row.environment_id = env.id
            row.environment_version = env.version
            row.reference_path = list(body.reference_path) if body.reference_path else None
            row.goal = goal
            row.created_by = principal.actor
            row.updated_at = now
        return task_out(row), created

    async def get(self, task_id: str, principal: Principal) -> TaskOut:
        async with self.db() as db:
            row = await repo.get(db, principal.fleet, task_id)
        if row is None:
            raise NotFound(f"There is no task {task_id}.")
        return task_out(row)

    async def page(
        self, principal: Principal, *, environment_id: str | None, limit: int, cursor: str | None
    ) -> Page[TaskOut]:
        try:
            async with self.db() as db:
                rows = await repo.page(
                    db, fleet=principal.fleet, environment_id=environment_id, limit=limit + 1, cursor=cursor
                )
        except BadCursor as exc:
            raise Invalid("The cursor is not one this server issued.") from exc
        rows, nxt = split_page(rows, limit)
        return Page[TaskOut](items=[task_out(r) for r in rows], next_cursor=nxt)

    async def delete(self, task_id: str, principal: Principal) -> None:
        """Remove a task; sessions that ran it keep their scores and the reference path they were scored on."""
        async with self.db.begin() as db:
            row = await repo.get(db, principal.fleet, task_id, for_update=True)
            if row is None:
                raise NotFound(f"There is no task {task_id}.")
            await db.delete(row)
