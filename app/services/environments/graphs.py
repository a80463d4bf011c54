"""Navigation graphs of registered environments, built once per version of the environment and kept in memory,
and the per-fleet bound on the graph work (building graphs, scoring episodes) that runs off the event loop.

Every finish (server-side metrics) and every reflection job needs the episode's graph; building it from the
stored wire form costs ~2 ms per R2R scan and far more at the contract's cap. The cache is keyed by (fleet, id,
version); the current version is read with a one-column query each time, so a PUT that replaces an environment
(from any process) is seen at once, and a past version (a session scored on it) stays readable.

Graph work runs in a worker thread, and at most `per_fleet` jobs of one fleet run at once: a fleet that
registers the largest graph the contract allows and finishes against it waits behind its own work, never
holding the event loop or another fleet's requests (docs/service.md, "Threat model").
"""

from __future__ import annotations

import asyncio
from collections import OrderedDict
from collections.abc import Callable
from typing import Any, TypeVar

from sqlalchemy.ext.asyncio import AsyncSession

from app.core.navgraph import NavigationGraph
from app.services.environments import repository as repo

GRAPH_CACHE_SIZE = 128
GRAPH_WORK_PER_FLEET = 1
T = TypeVar("T")


class GraphWork:
    """Runs CPU-bound graph work in a thread, at most `per_fleet` at once per fleet."""

    def __init__(self, per_fleet: int = GRAPH_WORK_PER_FLEET) -> None:
        self.per_fleet = per_fleet
        self._slots: dict[str, asyncio.Semaphore] = {}

    def _slot(self, fleet: str) -> asyncio.Semaphore:
        slot = self._slots.get(fleet)
        if slot is None:
            slot = self._slots[fleet] = asyncio.Semaphore(self.per_fleet)
        return slot

    async def run(self, fleet: str, fn: Callable[..., T], *args: Any) -> T:
        async with self._slot(fleet):
            return await asyncio.to_thread(fn, *args)


class EnvironmentGraphs:
    """An LRU of ((fleet, environment id, version) → graph), built under the fleet's graph-work bound."""

    def __init__(self, size: int = GRAPH_CACHE_SIZE, work: GraphWork | None = None) -> None:
        self.size = size
        self.work = work or GraphWork()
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
        graph = await self.work.run(fleet, NavigationGraph.from_wire, row.nodes, row.edges)
        self._items[key] = graph
        while len(self._items) > self.size:
            self._items.popitem(last=False)
        return graph
