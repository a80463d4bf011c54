"""Bodies of GET /v1/overview and GET /v1/overview/sessions (read-only figures for dashboards)."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, Field

from app.services.sessions.schemas import WireAction


class Caller(BaseModel):
    """Who asked: the key's role, its actor name (role and key fingerprint, never the key) and its fleet."""

    role: Literal["robot", "viewer", "admin", "operator"]
    actor: str
    fleet_id: str = "default"


class Percentiles(BaseModel):
    """Percentiles (numpy's linear definition) in milliseconds; null when there was no step in the window."""

    p50: float | None
    p99: float | None


class StepStats(BaseModel):
    """Steps decided in the window: how many, per second, and their server time (`server_timing`)."""

    count: int
    per_s: float
    span_s: float = Field(description="The seconds the figures cover: the window, or less when `sampled`.")
    sampled: bool = Field(description="True when more steps were decided in the window than are read.")
    latency_ms: Percentiles = Field(description="`server_timing.total_ms`: the whole step inside the server.")
    overhead_ms: Percentiles = Field(description="`total_ms − policy_ms`: the service's own share.")


class SeriesBucket(BaseModel):
    """Steps decided in [start, start + bucket_s)."""

    start: datetime
    steps: int
    p50_ms: float | None
    p99_ms: float | None


class Series(BaseModel):
    bucket_s: float
    buckets: list[SeriesBucket]


class SessionCounts(BaseModel):
    active: int
    stopped: int
    finished: int
    total: int


class ReflectionCounts(BaseModel):
    """Reflection jobs by status; `backlog` is queued + running."""

    queued: int
    running: int
    done: int
    failed: int
    backlog: int
    oldest_queued_at: datetime | None


class ExperienceCounts(BaseModel):
    active: int
    quarantined: int
    archived: int
    total: int


class EvolutionPoint(BaseModel):
    """One finished, scored session: its own metrics and the rolling means over the `n` finishes up to it."""

    session_id: str
    finished_at: datetime
    experiences: int = Field(description="Experiences in the store (any status) when the session finished.")
    sr: float
    n: int
    rolling_sr: float
    rolling_spl: float | None
    rolling_osr: float | None


class Evolution(BaseModel):
    """The self-evolution curve: rolling success over the latest finished sessions that have metrics."""

    window: int
    points: list[EvolutionPoint]


class Overview(BaseModel):
    generated_at: datetime
    window_s: float
    caller: Caller
    active_robots: int = Field(
        description="Sessions still active that decided a step or started in the window (a robot drives one)."
    )
    sessions: SessionCounts
    steps: StepStats
    series: Series
    reflection: ReflectionCounts
    experiences: ExperienceCounts
    evolution: Evolution
    latest_event_id: int
    open_mode: bool = Field(
        default=False,
        description="The server runs without API keys (SEVLN_API_KEYS unset): every caller is admin and operator.",
    )


class CurrentStep(BaseModel):
    """The latest decided step of a session."""

    step_index: int
    viewpoint_id: str
    action: WireAction
    done: bool
    at: datetime


class JobBrief(BaseModel):
    id: str
    status: Literal["queued", "running", "done", "failed"]
    attempts: int
    error: str | None
    experience_ids: list[str]


class SessionSummary(BaseModel):
    """A session as a dashboard lists it: the v1 session's headline fields plus who created it, its latest
    step, the reference path and feedback sent at finish, and its reflection job."""

    id: str
    status: Literal["active", "stopped", "finished"]
    instruction: str
    environment_id: str | None
    external_id: str | None
    metadata: dict[str, Any]
    created_by: str | None
    step_count: int
    last_seq: int
    current: CurrentStep | None
    metrics: dict[str, float] | None
    reference_path: list[str] | None
    feedback: dict[str, Any] | None
    reflection_job: JobBrief | None
    created_at: datetime
    updated_at: datetime | None
    finished_at: datetime | None


class SessionSummaryPage(BaseModel):
    """Newest first; pass `next_cursor` back as `cursor` for older ones. `latest_event_id` was read before the
    sessions, so a client that then streams `WS /v1/events?after_id=<it>` misses nothing."""

    items: list[SessionSummary]
    next_cursor: str | None = None
    latest_event_id: int
