"""Navigation graphs of registered environments, built once per version of the environment and kept in memory.

Every finish (server-side metrics) and every reflection job needs the episode's graph; building it from the
stored wire form costs ~2 ms per R2R scan (JSON and networkx). The cache is keyed by `updated_at`, read with a
one-column query each time, so a PUT that replaces an environment (from any process) is seen at once."""

from __future__ import annotations

from collections import OrderedDict
from datetime import datetime

from sqlalchemy.ext.asyncio import AsyncSession

from app.core.navgraph import NavigationGraph
from app.services.environments import repository as repo

GRAPH_CACHE_SIZE = 128


class EnvironmentGraphs:
    """An LRU of (environment id → graph at one `updated_at`)."""

    def __init__(self, size: int = GRAPH_CACHE_SIZE) -> None:
        self.size = size
        self._items: OrderedDict[str, tuple[datetime, NavigationGraph]] = OrderedDict()

    async def get(self, db: AsyncSession, environment_id: str) -> NavigationGraph | None:
        """The environment's current graph, or None when it is not registered."""
        version = await repo.updated_at(db, environment_id)
        if version is None:
            self._items.pop(environment_id, None)
            return None
        item = self._items.get(environment_id)
        if item is not None and item[0] == version:
            self._items.move_to_end(environment_id)
            return item[1]
        row = await repo.get(db, environment_id)
        if row is None:
            return None
        graph = NavigationGraph.from_wire(row.nodes, row.edges)
        self._items[environment_id] = (row.updated_at, graph)
        self._items.move_to_end(environment_id)
        while len(self._items) > self.size:
            self._items.popitem(last=False)
        return graph
