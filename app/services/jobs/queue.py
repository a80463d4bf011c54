"""The ports through which a committed reflection job reaches whoever runs it (the queues are in
app.services.jobs.queues; app/workers runs the jobs)."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Protocol

from app.core.episode import EpisodeState, Feedback, ReflectionInput
from app.core.navgraph import NavigationGraph
from app.db.models import JobRow


class JobQueue(Protocol):
    """Hands a committed job id to whoever runs jobs (the embedded worker's wake-up, or arq on Redis)."""

    async def submit(self, job_id: str) -> None: ...

    async def close(self) -> None: ...


class JobHandoff(Protocol):
    """An idle in-process worker that takes a new job straight from the transaction creating it: `reserve`,
    then `lease_new` inside the transaction, then `hand_over` after it (None when it failed)."""

    def reserve(self) -> bool: ...

    def lease_new(self, job: JobRow, now: datetime) -> None: ...

    def hand_over(self, job: JobRow | None, inputs: ReflectionInput | None = None) -> None: ...


def reflection_input(
    *,
    state: EpisodeState,
    session_id: str,
    environment_id: str | None,
    graph: NavigationGraph | None,
    reference_path: list[str] | None,
    metrics: dict[str, Any] | None,
    feedback: Feedback | None,
    tags: dict[str, Any] | None = None,
    server_truth: bool = False,
) -> ReflectionInput:
    """What reflection gets for a finished session (the graph only while it still holds the reference path)."""
    if graph is not None and reference_path and any(vp not in graph for vp in reference_path):
        graph = None  # the environment was replaced since finish; fall back to the stored metrics
    return ReflectionInput(
        state=state,
        session_id=session_id,
        environment_id=environment_id,
        graph=graph,
        reference_path=reference_path,
        metrics=metrics,
        feedback=feedback,
        path_id=path_tag(tags),
        server_truth=server_truth,
    )


def path_tag(tags: dict[str, Any] | None) -> str | None:
    """The reference path a robot named in its session metadata (`path_id`), as reflection records it."""
    value = (tags or {}).get("path_id")
    return None if value is None or isinstance(value, dict | list) else str(value)[:200]
