"""What the harness records per step and per episode (the rows of report.json)."""

from __future__ import annotations

from pydantic import BaseModel, Field, computed_field


class StepTiming(BaseModel):
    """One step's latency, split by where it went (milliseconds).

    wall: what the robot waited (HTTP round trip, or the in-process call); server: the service's handling
    (`server_timing.total_ms`; equal to agent in-process); agent: the agent's own step (scene text, map, policy,
    LLM); llm: time inside LLM calls. Derived: http = wall − server, service = server − agent,
    policy = agent − llm.
    """

    wall_ms: float
    server_ms: float
    agent_ms: float
    llm_ms: float = 0.0
    fallback: bool = False
    # The step's LLM usage (server_timing's token fields; in-process the decision's usage).
    llm_calls: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cached_tokens: int = 0
    cached_estimated: bool = False

    @computed_field  # type: ignore[prop-decorator]
    @property
    def http_ms(self) -> float:
        return max(self.wall_ms - self.server_ms, 0.0)

    @computed_field  # type: ignore[prop-decorator]
    @property
    def service_ms(self) -> float:
        return max(self.server_ms - self.agent_ms, 0.0)

    @computed_field  # type: ignore[prop-decorator]
    @property
    def policy_ms(self) -> float:
        return max(self.agent_ms - self.llm_ms, 0.0)


class RetrievedRef(BaseModel):
    """An experience the episode retrieved at its start."""

    id: str
    similarity: float


class EpisodeRecord(BaseModel):
    """One episode: the exact trajectory (so every metric can be recomputed), metrics and timings."""

    index: int
    id: str
    dataset: str
    scan: str
    path_id: str
    instruction: str
    trajectory: list[str]
    reference_path: list[str]
    target_viewpoints: list[str] = Field(default_factory=list)
    metrics: dict[str, float]
    server_metrics: dict[str, float] | None = None
    steps: int
    stopped: bool
    experiences_before: int
    retrieved: list[RetrievedRef] = Field(default_factory=list)
    leaked: int = 0
    experience_ids: list[str] = Field(default_factory=list)
    session_id: str | None = None
    job_status: str | None = None
    job_error: str | None = None
    retrieval_ms: float = 0.0
    start_ms: float = 0.0
    finish_ms: float = 0.0
    reflection_ms: float = 0.0
    # HTTP: the reflection job's own span on the server (created → finished), beside the robot's wait.
    job_ms: float | None = None
    wall_ms: float = 0.0
    step_timings: list[StepTiming] = Field(default_factory=list)
    # The reflection call's LLM usage (in-process only: over HTTP it is counted at the server's /metrics).
    reflection_usage: dict[str, int] | None = None
    started_at: float = 0.0
    ended_at: float = 0.0
