"""Bodies of PUT/GET /v1/tasks/{id}: the truth a session is scored against, held by the server."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from app.core.observation import MAX_TEXT

# The longest reference path a task or a finish may carry: R2R paths have at most 7 places and REVERIE's ~15;
# scoring costs one graph search per distinct place on it.
MAX_REFERENCE_PATH = 64
PlaceId = Field(min_length=1, max_length=200)


class TaskIn(BaseModel):
    """PUT /v1/tasks/{id} (a fleet's admin): an instruction on a registered environment, with the reference path
    an episode is scored against, or only its goal (then the shortest path from where the robot starts)."""

    model_config = ConfigDict(extra="forbid")

    instruction: str = Field(min_length=1, max_length=MAX_TEXT)
    environment_id: str = Field(min_length=1, max_length=200)
    reference_path: list[str] | None = Field(default=None, min_length=1, max_length=MAX_REFERENCE_PATH)
    goal: str | None = Field(default=None, min_length=1, max_length=200)

    @field_validator("instruction")
    @classmethod
    def _not_empty(cls, value: str) -> str:
        if not value.strip():
            raise ValueError("the instruction must not be empty")
        return value

    @model_validator(mode="after")
    def _truth(self) -> TaskIn:
        if self.reference_path is None and self.goal is None:
            raise ValueError("a task needs a reference_path or a goal")
        if self.reference_path is not None and self.goal is not None and self.goal != self.reference_path[-1]:
            raise ValueError("goal must be the reference path's last place when both are given")
        return self


class TaskOut(BaseModel):
    id: str
    instruction: str
    environment_id: str
    environment_version: int = Field(
        description="The version of the environment's graph the task is pinned to; its sessions are scored on it."
    )
    reference_path: list[str] | None
    goal: str
    created_by: str
    created_at: datetime
    updated_at: datetime
