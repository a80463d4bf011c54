"""Request and response bodies of sessions, steps, finish and the map (contract v1)."""

from __future__ import annotations

import json
import math
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from app.core.decision import Action
from app.core.episode import AgentConfig, Feedback
from app.core.observation import MAX_TEXT, Observation
from app.services.tasks.schemas import MAX_REFERENCE_PATH

# The most a session's `metadata` may hold, as compact JSON (it comes back in every list page).
MAX_METADATA_BYTES = 16 * 1024

IdStr = Field(default=None, min_length=1, max_length=200)


def json_bytes(value: Any) -> int:
    """The size of a value as compact JSON: what MAX_METADATA_BYTES and SEVLN_QUOTA_BYTES count."""
    return len(json.dumps(value, separators=(",", ":"), ensure_ascii=False).encode())


class MoveAction(BaseModel):
    type: Literal["move"]
    viewpoint_id: str


class StopAction(BaseModel):
    type: Literal["stop"]


WireAction = Annotated[MoveAction | StopAction, Field(discriminator="type")]


def wire_action(action: Action) -> MoveAction | StopAction:
    """The contract's action object for a core action."""
    if action.type == "stop":
        return StopAction(type="stop")
    return MoveAction(type="move", viewpoint_id=str(action.viewpoint_id))


class SessionCreate(BaseModel):
    """POST /v1/sessions."""

    model_config = ConfigDict(extra="ignore")

    instruction: str | None = Field(
        default=None,
        max_length=MAX_TEXT,
        description="Required unless `task_id` is given (then it is the task's; if sent, it must be the same).",
    )
    environment_id: str | None = IdStr
    external_id: str | None = IdStr
    task_id: str | None = Field(
        default=None,
        min_length=1,
        max_length=200,
        description="A server-held task (PUT /v1/tasks/{id}): the session runs its instruction on its "
        "environment and is scored against its reference path at finish (v1.x, additive).",
    )
    config: AgentConfig = Field(default_factory=AgentConfig)
    metadata: dict[str, Any] = Field(
        default_factory=dict, description=f"Free JSON, at most {MAX_METADATA_BYTES} bytes as compact JSON."
    )

    @field_validator("instruction")
    @classmethod
    def _not_empty(cls, value: str | None) -> str | None:
        if value is not None and not value.strip():
            raise ValueError("the instruction must not be empty")
        return value

    @field_validator("metadata")
    @classmethod
    def _bounded(cls, value: dict[str, Any]) -> dict[str, Any]:
        size = json_bytes(value)
        if size > MAX_METADATA_BYTES:
            raise ValueError(f"metadata is {size} bytes as JSON; the limit is {MAX_METADATA_BYTES}")
        return value

    @model_validator(mode="after")
    def _instruction_or_task(self) -> SessionCreate:
        if self.instruction is None and self.task_id is None:
            raise ValueError("an instruction is required unless a task_id is given")
        return self


class RetrievedRef(BaseModel):
    id: str
    landmarks: list[str]
    similarity: float


class SessionOut(BaseModel):
    """A session as the contract shows it, plus a few extension fields."""

    id: str
    status: Literal["active", "stopped", "finished"]
    instruction: str
    landmarks: list[str]
    experiences: list[RetrievedRef]
    config: AgentConfig
    created_at: datetime
    environment_id: str | None = None
    # The version of the environment's graph the metrics were computed on (set at finish; v1.x, additive).
    environment_version: int | None = None
    external_id: str | None = None
    # The server-held task the session runs, if any (v1.x, additive): then its metrics are the server's.
    task_id: str | None = None
    metadata: dict[str, Any] = Field(default_factory=dict)
    step_count: int = 0
    retrieval_note: str | None = None
    metrics: dict[str, float] | None = None
    updated_at: datetime | None = None
    finished_at: datetime | None = None


class StepIn(BaseModel):
    """POST /v1/sessions/{id}/steps."""

    model_config = ConfigDict(extra="ignore")

    step_index: int = Field(ge=0, le=10_000)
    observation: Observation


class ServerTiming(BaseModel):
    total_ms: float
    llm_ms: float
    retrieval_ms: float
    policy_ms: float = 0.0
    # What this step's LLM calls cost (v1.x, additive): calls answered, prompt tokens (of which cached: served
    # from the LLM server's prefix cache; estimated by the client when the server reports none) and completion.
    llm_calls: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cached_tokens: int = 0
    cached_tokens_estimated: bool = False


class WalkOnRequest(BaseModel):
    """The service asks the robot to walk on past its stop, for learning (v1.x, additive; docs/contract.md)."""

    place: int = Field(description="The number, past the stop, of the place asked for (1 for the first).")
    viewpoint_id: str = Field(description="Where to go: a candidate of the observation just sent.")
    places_left: int = Field(description="Places still asked for, this one included.")


class StepOut(BaseModel):
    step_index: int
    thinking: str
    planning: str
    action: WireAction
    done: bool
    server_timing: ServerTiming
    fallback: bool = False
    # Set only on the stopping step of a session with config.look_past_stop (a robot may decline it).
    walk_on: WalkOnRequest | None = None


class WalkOnIn(BaseModel):
    """POST /v1/sessions/{id}/walk-on: the observation at the place a walk past the stop asked for."""

    model_config = ConfigDict(extra="ignore")

    place: int = Field(ge=1, le=8, description="The `place` of the walk_on request this answers.")
    observation: Observation


class WalkOnOut(BaseModel):
    place: int
    walk_on: WalkOnRequest | None = Field(description="The next place asked for; null once the walk is over.")
    server_timing: ServerTiming


class FinishIn(BaseModel):
    """POST /v1/sessions/{id}/finish: any of the three may be given."""

    model_config = ConfigDict(extra="ignore")

    reference_path: list[str] | None = Field(
        default=None,
        min_length=1,
        max_length=MAX_REFERENCE_PATH,
        description="Scores the episode on its registered environment; such experience is `self_reported` "
        "(a session on a task is scored against the task's path instead, and this is ignored).",
    )
    metrics: dict[str, float] | None = None
    feedback: Feedback | None = None

    @field_validator("metrics")
    @classmethod
    def _finite(cls, value: dict[str, float] | None) -> dict[str, float] | None:
        if value is not None and not all(math.isfinite(v) for v in value.values()):
            raise ValueError("metric values must be finite numbers")
        return value


class JobRef(BaseModel):
    id: str
    status: str


class TokenUsageOut(BaseModel):
    """LLM token usage summed over a session's steps (finish's `usage`, v1.x, additive)."""

    llm_calls: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cached_tokens: int = 0
    cached_tokens_estimated: bool = False


class FinishOut(BaseModel):
    session_id: str
    status: Literal["finished"]
    metrics: dict[str, float] | None
    reflection_job: JobRef | None
    usage: TokenUsageOut = Field(default_factory=TokenUsageOut)


class MapNode(BaseModel):
    id: str
    visited: bool
    description: str | None
    position: list[float] | None


class MapDecision(BaseModel):
    step_index: int
    viewpoint_id: str
    thinking: str
    planning: str
    action: WireAction


class MapOut(BaseModel):
    nodes: list[MapNode]
    edges: list[tuple[str, str]]
    trajectory: list[str]
    decisions: list[MapDecision]
