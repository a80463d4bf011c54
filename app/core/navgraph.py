"""An environment's navigation graph: viewpoints with 3-D positions, edges weighted by Euclidean distance.

Geodesic distances come from SciPy's compiled Dijkstra over a sparse adjacency matrix, one search per source
place, kept in a byte-bounded cache per graph. Callers put the place they measure *to* second
(`distance(here, goal)`): the graph is undirected, so the search runs from the second argument and one search
from a goal answers every distance to it (scoring, judging and correcting an episode all measure to its goal).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Iterable, Sequence

import networkx as nx
import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

Position = tuple[float, float, float]
# Distance rows kept per graph (8 bytes per place per row): 16 MB holds every row of a 1,400-place graph and
# 400 rows of a 5,000-place one (the contract's cap).
DISTANCE_CACHE_BYTES = 16 * 1024 * 1024


class NavigationGraph:
    """Undirected graph with geodesic (Dijkstra) distances, cached per source node."""

    def __init__(self, positions: dict[str, Position], edges: Iterable[tuple[str, str]]) -> None:
        self.graph = nx.Graph()
        for node, pos in positions.items():
            self.graph.add_node(node, position=tuple(float(c) for c in pos))
        for a, b in edges:
            if a not in positions or b not in positions:
                raise ValueError(f"edge ({a}, {b}) names a node without a position")
            self.graph.add_edge(a, b, weight=math.dist(positions[a], positions[b]))
        self._index = {node: i for i, node in enumerate(self.graph.nodes)}
        self._matrix: csr_matrix | None = None
        self._rows: OrderedDict[str, np.ndarray] = OrderedDict()
        self._row_budget = max(1, DISTANCE_CACHE_BYTES // max(1, 8 * len(self._index)))
        self.searches = 0  # Dijkstra runs so far (what the scoring benchmark and its tests count)

    @classmethod
    def from_wire(cls, nodes: Sequence[dict], edges: Sequence[Sequence[str]]) -> NavigationGraph:
        """Build from the contract's `{"nodes": [{"id", "position"}], "edges": [[a, b]]}` form."""
        positions = {str(n["id"]): tuple(n["position"]) for n in nodes}
        return cls(positions, ((str(a), str(b)) for a, b in edges))  # type: ignore[arg-type]

    def to_wire(self) -> dict:
        return {
            "nodes": [{"id": n, "position": list(d["position"])} for n, d in self.graph.nodes(data=True)],
            "edges": [[a, b] for a, b in self.graph.edges()],
        }

    def __contains__(self, node: object) -> bool:
        return node in self.graph

    def __len__(self) -> int:
        return len(self._index)

    def position(self, node: str) -> Position:
        return self.graph.nodes[node]["position"]

    def neighbours(self, node: str) -> list[str]:
        return list(self.graph.neighbors(node))

    def edge_length(self, a: str, b: str) -> float | None:
        """The length of the edge a–b, or None when they are not neighbours."""
        data = self.graph.get_edge_data(a, b)
        return None if data is None else float(data["weight"])

    def _adjacency(self) -> csr_matrix:
        if self._matrix is None:
            n = len(self._index)
            rows, cols, weights = [], [], []
            for a, b, w in self.graph.edges(data="weight"):
                if a != b:  # a self-loop shortens nothing
                    rows.append(self._index[a])
                    cols.append(self._index[b])
                    weights.append(w)
            self._matrix = csr_matrix((weights, (rows, cols)), shape=(n, n), dtype=np.float64)
        return self._matrix

    def distances_from(self, source: str) -> np.ndarray:
        """Geodesic distance from `source` to every place (inf where unreachable), in node order."""
        row = self._rows.get(source)
        if row is not None:
            self._rows.move_to_end(source)
            return row
        row = dijkstra(self._adjacency(), directed=False, indices=self._index[source])
        self.searches += 1
        self._rows[source] = row
        while len(self._rows) > self._row_budget:
            self._rows.popitem(last=False)
        return row

    def distance(self, a: str, b: str) -> float:
        """Geodesic distance in metres from a to b (searched from b); inf when unreachable."""
        if a == b:
            return 0.0
        return float(self.distances_from(b)[self._index[a]])

    def shortest_path(self, a: str, b: str) -> list[str]:
        return nx.shortest_path(self.graph, a, b, weight="weight")

    def path_length(self, path: Sequence[str]) -> float:
        """Length of a walk, summing Euclidean edge lengths between consecutive distinct viewpoints."""
        total = 0.0
        for a, b in zip(path, path[1:], strict=False):
            if a != b:
                total += math.dist(self.position(a), self.position(b))
        return total
