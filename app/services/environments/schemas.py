"""Bodies of PUT/GET /v1/environments/{id}."""

from __future__ import annotations

import math
from datetime import datetime

from pydantic import BaseModel, Field, field_validator


class EnvNode(BaseModel):
    id: str = Field(min_length=1, max_length=200)
    position: tuple[float, float, float]

    @field_validator("position")
    @classmethod
    def _finite(cls, value: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(c) for c in value):
            raise ValueError("positions must be finite numbers")
        return value


# The largest graph one PUT may register (docs/contract.md): 14x the largest Matterport3D scan (348 places,
# ~600 edges), small enough that building and searching it stays a few milliseconds per search.
MAX_NODES = 5_000
MAX_EDGES = 50_000


class EnvironmentIn(BaseModel):
    nodes: list[EnvNode] = Field(min_length=1, max_length=MAX_NODES)
    edges: list[tuple[str, str]] = Field(default_factory=list, max_length=MAX_EDGES)


class EnvironmentOut(BaseModel):
    id: str
    nodes: list[EnvNode]
    edges: list[tuple[str, str]]
    node_count: int
    edge_count: int
    version: int = Field(
        default=1,
        description="1 when registered, +1 on every replacement; a session's metrics name the version they were "
        "scored on (`environment_version`), and GET ?version=N returns that graph.",
    )
    created_at: datetime
    updated_at: datetime
