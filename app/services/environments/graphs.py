"""Navigation graphs of registered environments, built once per version of the environment and kept in memory.

Every finish (server-side metrics) and every reflection job needs the episode's graph; building it from the
stored wire form costs ~2 ms per R2R scan (JSON and networkx). The cache is keyed by (fleet, id, version); the
current version is read with a one-column query each time, so a PUT that replaces an environment (from any
process) is seen at once, and a past version (a session scored on it) stays readable."""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

from sqlalchemy.ext.asyncio import AsyncSession

from app.core.navgraph import NavigationGraph
from app.services.environments import repository as repo

GRAPH_CACHE_SIZE = 128


class EnvironmentGraphs:
    """An LRU of ((fleet, environment id, version) → graph)."""

    def __init__(self, size: int = GRAPH_CACHE_SIZE) -> None:
        self.size = size
        self._items: OrderedDict[tuple[str, str, int], NavigationGraph] = OrderedDict()

    async def current(
        self, db: AsyncSession, fleet: str, environment_id: str
    ) -> tuple[int, NavigationGraph] | None:
        """The fleet's environment's current version and graph, or None when it is not registered."""
        version = await repo.current_version(db, fleet, environment_id)
        if version is None:
            return None
        graph = await self.at(db, fleet, environment_id, version)
        return None if graph is None else (version, graph)

    async def get(self, db: AsyncSession, fleet: str, environment_id: str) -> NavigationGraph | None:
        """The current graph (None when the environment is not registered)."""
        found = await self.current(db, fleet, environment_id)
        return None if found is None else found[1]

    async def at(
        self, db: AsyncSession, fleet: str, environment_id: str, version: int
    ) -> NavigationGraph | None:
        """The graph of one version of the environment (None when there is no such version)."""
        key = (fleet, environment_id, version)
        graph = self._items.get(key)
        if graph is not None:
            self._items.move_to_end(key)
            return graph
        row: Any = await repo.get_version(db, fleet, environment_id, version)
        if row is None:
            return None
        graph = NavigationGraph.from_wire(row.nodes, row.edges)
        self._items[key] = graph
        while len(self._items) > self.size:
            self._items.popitem(last=False)
        return graph
