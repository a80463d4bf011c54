"""Registering navigation graphs (used for server-side metrics and reflection)."""

from __future__ import annotations

from typing import Any

from sqlalchemy.exc import IntegrityError

from app.core.navgraph import NavigationGraph
from app.db.engine import Database
from app.db.models import EnvironmentRow, utcnow
from app.services.environments import repository as repo
from app.services.environments.schemas import EnvironmentIn, EnvironmentOut
from app.services.errors import Invalid, NotFound, sentence


def environment_out(row: EnvironmentRow) -> EnvironmentOut:
    return EnvironmentOut(
        id=row.id,
        nodes=row.nodes,
        edges=row.edges,
        node_count=len(row.nodes),
        edge_count=len(row.edges),
        created_at=row.created_at,
        updated_at=row.updated_at,
    )


class EnvironmentService:
    """PUT replaces the graph of an environment id; GET returns it."""

    def __init__(self, *, db: Database) -> None:
        self.db = db

    async def put(self, environment_id: str, body: EnvironmentIn) -> tuple[EnvironmentOut, bool]:
        ids = [n.id for n in body.nodes]
        if len(set(ids)) != len(ids):
            raise Invalid("Node ids must be unique within an environment.")
        nodes = [n.model_dump(mode="json") for n in body.nodes]
        edges = [[a, b] for a, b in body.edges]
        try:
            NavigationGraph.from_wire(nodes, edges)
        except ValueError as exc:
            raise Invalid(sentence(str(exc))) from exc
        try:
            return await self._store(environment_id, nodes, edges)
        except IntegrityError:
            # Another process created the same id between our read and our insert (PostgreSQL does not
            # serialise writers as SQLite's BEGIN IMMEDIATE does): it exists now, so this PUT replaces it.
            return await self._store(environment_id, nodes, edges)

    async def _store(
        self, environment_id: str, nodes: list[dict[str, Any]], edges: list[list[str]]
    ) -> tuple[EnvironmentOut, bool]:
        now = utcnow()
        async with self.db.begin() as db:
            row = await repo.get(db, environment_id, for_update=True)
            created = row is None
            if row is None:
                row = EnvironmentRow(
                    id=environment_id, nodes=nodes, edges=edges, created_at=now, updated_at=now
                )
                db.add(row)
            else:
                row.nodes, row.edges, row.updated_at = nodes, edges, now
        return environment_out(row), created

    async def get(self, environment_id: str) -> EnvironmentOut:
        async with self.db() as db:
            row = await repo.get(db, environment_id)
        if row is None:
            raise NotFound(f"There is no environment {environment_id}.")
        return environment_out(row)
