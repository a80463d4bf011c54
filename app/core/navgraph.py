"""An environment's navigation graph: viewpoints with 3-D positions, edges weighted by Euclidean distance."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from functools import lru_cache

import networkx as nx

Position = tuple[float, float, float]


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
        self._distances = lru_cache(maxsize=4096)(self._single_source)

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

    def position(self, node: str) -> Position:
        return self.graph.nodes[node]["position"]

    def neighbours(self, node: str) -> list[str]:
        return list(self.graph.neighbors(node))

    def _single_source(self, source: str) -> dict[str, float]:
        return nx.single_source_dijkstra_path_length(self.graph, source, weight="weight")

    def distance(self, a: str, b: str) -> float:
        """Geodesic distance in metres; inf when unreachable."""
        if a == b:
            return 0.0
        return self._distances(a).get(b, math.inf)

    def shortest_path(self, a: str, b: str) -> list[str]:
        return nx.shortest_path(self.graph, a, b, weight="weight")

    def path_length(self, path: Sequence[str]) -> float:
        """Length of a walk, summing Euclidean edge lengths between consecutive distinct viewpoints."""
        total = 0.0
        for a, b in zip(path, path[1:], strict=False):
            if a != b:
                total += math.dist(self.position(a), self.position(b))
        return total
