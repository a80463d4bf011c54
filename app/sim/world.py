"""The text world a benchmark or test drives the agent through: episodes, observations, graphs."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from app.core.navgraph import NavigationGraph
from app.core.observation import Observation


@dataclass(frozen=True)
class Episode:
    """One instruction to follow in one scan, with its ground truth.

    `dataset` is the split name it was loaded with (e.g. "r2r:val_unseen", "mapgpt72", "reverie:val_seen",
    "synthetic:test"); `path` is the reference path (start first, goal last); `heading` the start heading in
    radians; `distance` the dataset's start-goal geodesic (None where the split has no goal, e.g. R2R test);
    `target_viewpoints` the viewpoints with the REVERIE target object within 3 m (empty for R2R-style tasks).
    """

    id: str
    dataset: str
    scan: str
    instruction: str
    path: list[str]
    heading: float
    distance: float | None
    target_viewpoints: frozenset[str] = field(default_factory=frozenset)
    path_id: int | str = 0

    @property
    def start(self) -> str:
        """The start viewpoint."""
        return self.path[0]

    @property
    def goal(self) -> str:
        """The goal viewpoint (the last of the reference path)."""
        return self.path[-1]


@runtime_checkable
class NavigationWorld(Protocol):
    """What an episode runner needs from a world: episodes, what the robot sees, and the graph to score on."""

    def episodes(self, split: str, limit: int | None = None) -> list[Episode]:
        """Episodes of a split in dataset order, the first `limit` of them when given."""
        ...

    def observe(self, scan: str, viewpoint_id: str, heading: float) -> Observation:
        """What the robot perceives standing at `viewpoint_id`, facing absolute `heading` (radians)."""
        ...

    def graph(self, scan: str) -> NavigationGraph:
        """The scan's navigation graph (for metrics and map positions)."""
        ...

    def environment_wire(self, scan: str) -> dict[str, Any]:
        """The contract's PUT /v1/environments body: {"nodes": [{"id", "position"}], "edges": [[a, b]]}."""
        ...

    def heading_after_move(self, scan: str, src: str, dst: str) -> float:
        """The absolute heading the agent faces after moving src -> dst (the direction it moved)."""
        ...
