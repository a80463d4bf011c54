"""Registering navigation graphs (used for server-side metrics and reflection)."""

from __future__ import annotations

from typing import Any

from sqlalchemy.exc import IntegrityError

from app.core.navgraph import NavigationGraph
from app.db.engine import Database
from app.db.models import EnvironmentRow, EnvironmentVersionRow, utcnow
from app.services.environments import repository as repo
from app.services.environments.graphs import EnvironmentGraphs
from app.services.environments.schemas import EnvironmentIn, EnvironmentOut
from app.services.errors import Forbidden, Invalid, NotFound, sentence
from app.services.fleets.quotas import FleetQuotaCheck
from app.services.principal import Principal, is_admin_actor


def environment_out(row: EnvironmentRow, at: EnvironmentVersionRow | None = None) -> EnvironmentOut:
    """The environment now, or (with `at`) as it was at one of its versions."""
    nodes, edges = (at.nodes, at.edges) if at is not None else (row.nodes, row.edges)
    return EnvironmentOut(
        id=row.id,
        nodes=nodes,
        edges=edges,
        node_count=len(nodes),
        edge_count=len(edges),
        version=at.version if at is not None else row.version,
        created_at=row.created_at,
        updated_at=at.created_at if at is not None else row.updated_at,
    )


class EnvironmentService:
    """PUT registers the graph of an environment id in the caller's fleet (replacing one needs the fleet's
    admin: every session's metrics and reference geometry rest on it); GET returns it."""

    def __init__(
        self, *, db: Database, graphs: EnvironmentGraphs | None = None, quotas: FleetQuotaCheck | None = None
    ) -> None:
        self.db = db
        self.graphs = graphs or EnvironmentGraphs()
        self.quotas = quotas  # SEVLN_QUOTA_ENVIRONMENTS for a new id (None: no quota)

    async def put(
        self, environment_id: str, body: EnvironmentIn, principal: Principal
    ) -> tuple[EnvironmentOut, bool]:
        ids = [n.id for n in body.nodes]
        if len(set(ids)) != len(ids):
            raise Invalid("Node ids must be unique within an environment.")
        nodes = [n.model_dump(mode="json") for n in body.nodes]
        edges = [[a, b] for a, b in body.edges]
        if self.quotas is not None:
            async with self.db() as db:
                known = await repo.get(db, principal.fleet, environment_id) is not None
            if not known:
                await self.quotas.require(principal.fleet, "environments")
        try:  # built off the event loop, under the fleet's graph-work bound
            await self.graphs.work.run(principal.fleet, NavigationGraph.from_wire, nodes, edges)
        except ValueError as exc:
            raise Invalid(sentence(str(exc))) from exc
        try:
            return await self._store(principal, environment_id, nodes, edges)
        except IntegrityError:
            # Another process created the same id between our read and our insert (PostgreSQL does not
            # serialise writers as SQLite's BEGIN IMMEDIATE does): it exists now, so this PUT replaces it.
            return await self._store(principal, environment_id, nodes, edges)

    async def _store(
        self, principal: Principal, environment_id: str, nodes: list[dict[str, Any]], edges: list[list[str]]
    ) -> tuple[EnvironmentOut, bool]:
        now = utcnow()
        async with self.db.begin() as db:
            row = await repo.get(db, principal.fleet, environment_id, for_update=True)
            created = row is None
            if row is None:
                row = EnvironmentRow(
                    fleet_id=principal.fleet,
                    id=environment_id,
                    version=1,
                    nodes=nodes,
                    edges=edges,
                    created_at=now,
                    updated_at=now,
                )
                db.add(row)
            elif row.nodes == nodes and row.edges == edges:
                current = await repo.get_version(db, principal.fleet, environment_id, row.version)
                robots_word = current is not None and not is_admin_actor(current.created_by)
                if not (principal.is_admin and robots_word):
                    return environment_out(row), False  # the same graph again: nothing is replaced
                # a robot's graph sent again by the fleet's admin: a new version the admin vouches for, on
                # which tasks (the server's truth) may rest
                row.updated_at = now
                row.version += 1
            elif not principal.is_admin:
                raise Forbidden(
                    f"Environment {environment_id} is registered already; only the fleet's admin may replace "
                    "its graph (every session's metrics rest on it)."
                )
            else:
                row.nodes, row.edges, row.updated_at = nodes, edges, now
                row.version += 1
            db.add(
                EnvironmentVersionRow(
                    fleet_id=principal.fleet,
                    environment_id=environment_id,
                    version=row.version,
                    nodes=nodes,
                    edges=edges,
                    created_by=principal.actor,
                    created_at=now,
                )
            )
        return environment_out(row), created

    async def get(
        self, environment_id: str, principal: Principal, version: int | None = None
    ) -> EnvironmentOut:
        """The environment now, or at `version` (kept for every replacement)."""
        async with self.db() as db:
            row = await repo.get(db, principal.fleet, environment_id)
            if row is None:
                raise NotFound(f"There is no environment {environment_id}.")
            if version is None or version == row.version:
                return environment_out(row)
            at = await repo.get_version(db, principal.fleet, environment_id, version)
        if at is None:
            raise NotFound(f"Environment {environment_id} has no version {version} (it is at {row.version}).")
        return environment_out(row, at)
