"""Dashboard figures from SQL: live load, latency, the reflection backlog, the store, the self-evolution curve;
and sessions newest first with their latest step and reflection job.

Everything is read from the shared database, so every API process of the scaled topology answers the same (no
figure comes from one process's memory). Definitions (docs/dashboard.md):

- the window is the last `window_s` seconds; steps are the newest STEP_SAMPLE steps inside it (when more were
  decided, `sampled` is true and the figures cover the newest ones: `span_s` says how many seconds);
- `active_robots`: sessions still active that decided a step (or started) in the window: a robot drives one
  session at a time, and one that stopped or finished is no longer navigating;
- `steps.per_s`: steps in the window / `span_s`; latency and overhead are nearest-rank p50/p99 of the steps'
  stored `server_timing` (`total_ms`, and `total_ms − policy_ms`);
- `reflection.backlog`: jobs queued or running;
- `evolution`: the newest EVOLUTION_MAX `session.finished` events whose metrics have `sr`, oldest first; each
  point's rolling means are over the `window` finishes up to it, and `experiences` is the store's size (any
  status) at that moment, rebuilt from the current count and the history of creations, imports and deletions.
"""

from __future__ import annotations

import math
from datetime import datetime, timedelta
from typing import Any

import numpy as np

from app.db.engine import Database
from app.db.models import ExperienceRow, JobRow, SessionRow, utcnow
from app.services.errors import Invalid, NotFound
from app.services.overview import repository as repo
from app.services.overview.schemas import (
    Caller,
    CurrentStep,
    Evolution,
    EvolutionPoint,
    ExperienceCounts,
    JobBrief,
    Overview,
    Percentiles,
    ReflectionCounts,
    Series,
    SeriesBucket,
    SessionCounts,
    SessionSummary,
    SessionSummaryPage,
    StepStats,
)
from app.services.paging import BadCursor, decode_cursor, split_page
from app.services.principal import Principal

STEP_SAMPLE = 4000
EVOLUTION_MAX = 500
SERIES_BUCKETS = 12


def percentile(values: list[float], p: float) -> float | None:
    """numpy's (linear) percentile of `values`, the benchmark's definition too (None when empty)."""
    if not values:
        return None
    return round(float(np.percentile(values, p)), 3)


def _percentiles(values: list[float]) -> Percentiles:
    return Percentiles(p50=percentile(values, 50), p99=percentile(values, 99))


def _mean(values: list[float]) -> float | None:
    return round(sum(values) / len(values), 6) if values else None


def _number(value: Any) -> float | None:
    return float(value) if isinstance(value, int | float) and math.isfinite(value) else None


class OverviewService:
    def __init__(self, *, db: Database) -> None:
        self.db = db

    # -- GET /v1/overview -----------------------------------------------------------------------------------
    async def overview(
        self, caller: Principal, *, window_s: float, evolution_window: int, now: datetime | None = None
    ) -> Overview:
        now = now or utcnow()
        since = now - timedelta(seconds=window_s)
        async with self.db() as db:
            fleet = caller.fleet
            latest_event = await repo.latest_event_id(db, fleet)
            sessions = await repo.count_by_status(db, SessionRow, fleet)
            active_robots = await repo.active_since(db, since, fleet)
            jobs = await repo.count_by_status(db, JobRow, fleet)
            oldest_queued = await repo.oldest_queued_job(db, fleet)
            experiences = await repo.count_by_status(db, ExperienceRow, fleet)
            total_experiences = sum(experiences.values())
            steps = await repo.newest_steps(db, STEP_SAMPLE, fleet)
            finishes = await repo.newest_finishes(db, EVOLUTION_MAX, fleet)
            scored = [(r.session_id, r.ts, r.data) for r in finishes if _sr_of(r.data) is not None]
            changes: list[tuple[datetime, int]] = []
            complete = True
            if scored:
                changes, complete = await repo.size_changes_since(db, min(ts for _, ts, _ in scored), fleet)
        in_window = [s for s in steps if s.created_at >= since]
        sampled = len(steps) == STEP_SAMPLE and len(in_window) == len(steps)
        span_s = window_s
        if sampled and in_window:
            span_s = max((now - min(s.created_at for s in in_window)).total_seconds(), 1e-3)
        totals = [float(s.total_ms) for s in in_window if s.total_ms is not None]
        overheads = [
            float(s.total_ms) - float(s.policy_ms or 0.0) for s in in_window if s.total_ms is not None
        ]
        return Overview(
            generated_at=now,
            window_s=window_s,
            caller=Caller(role=caller.role, actor=caller.actor, fleet_id=caller.fleet),
            active_robots=active_robots,
            sessions=SessionCounts(
                active=sessions.get("active", 0),
                stopped=sessions.get("stopped", 0),
                finished=sessions.get("finished", 0),
                total=sum(sessions.values()),
            ),
            steps=StepStats(
                count=len(in_window),
                per_s=round(len(in_window) / span_s, 3),
                span_s=round(span_s, 3),
                sampled=sampled,
                latency_ms=_percentiles(totals),
                overhead_ms=_percentiles(overheads),
            ),
            series=_series(in_window, now=now, window_s=window_s),
            reflection=ReflectionCounts(
                queued=jobs.get("queued", 0),
                running=jobs.get("running", 0),
                done=jobs.get("done", 0),
                failed=jobs.get("failed", 0),
                backlog=jobs.get("queued", 0) + jobs.get("running", 0),
                oldest_queued_at=oldest_queued,
            ),
            experiences=ExperienceCounts(
                active=experiences.get("active", 0),
                quarantined=experiences.get("quarantined", 0),
                archived=experiences.get("archived", 0),
                total=total_experiences,
            ),
            evolution=_evolution(scored, changes, complete, total_experiences, evolution_window),
            latest_event_id=latest_event,
        )

    # -- GET /v1/overview/sessions ---------------------------------------------------------------------------
    async def sessions(
        self,
        caller: Principal,
        *,
        status: str | None = None,
        outcome: str | None = None,
        environment_id: str | None = None,
        session_ids: list[str] | None = None,
        limit: int = 50,
        cursor: str | None = None,
    ) -> SessionSummaryPage:
        try:
            before = decode_cursor(cursor) if cursor else None
        except BadCursor as exc:
            raise Invalid("The cursor is not one this server issued.") from exc
        async with self.db() as db:
            # first: the rows below are at least this new
            latest_event = await repo.latest_event_id(db, caller.fleet)
            rows = await repo.sessions_newest_first(
                db,
                fleet=caller.fleet,
                status=status,
                outcome=outcome,
                environment_id=environment_id,
                session_ids=session_ids,
                before=before,
                limit=limit + 1,
            )
            rows, nxt = split_page(rows, limit)
            ids = [r.id for r in rows]
            steps = {s.session_id: s for s in await repo.latest_steps(db, ids)}
            jobs = {j.session_id: j for j in await repo.jobs_of(db, ids)}  # the newest wins
        items = [_summary(r, steps.get(r.id), jobs.get(r.id)) for r in rows]
        return SessionSummaryPage(items=items, next_cursor=nxt, latest_event_id=latest_event)

    async def session(self, session_id: str, caller: Principal) -> SessionSummary:
        page = await self.sessions(caller, session_ids=[session_id], limit=1)
        if not page.items:
            raise NotFound(f"There is no session {session_id}.")
        return page.items[0]


def _sr_of(data: Any) -> float | None:
    metrics = (data or {}).get("metrics") if isinstance(data, dict) else None
    return _number(metrics.get("sr")) if isinstance(metrics, dict) else None


def _series(steps: list[Any], *, now: datetime, window_s: float) -> Series:
    bucket_s = window_s / SERIES_BUCKETS
    start = now - timedelta(seconds=window_s)
    grouped: list[list[float]] = [[] for _ in range(SERIES_BUCKETS)]
    counts = [0] * SERIES_BUCKETS
    for step in steps:
        i = min(int((step.created_at - start).total_seconds() // bucket_s), SERIES_BUCKETS - 1)
        if i < 0:
            continue
        counts[i] += 1
        if step.total_ms is not None:
            grouped[i].append(float(step.total_ms))
    buckets = [
        SeriesBucket(
            start=start + timedelta(seconds=i * bucket_s),
            steps=counts[i],
            p50_ms=percentile(grouped[i], 50),
            p99_ms=percentile(grouped[i], 99),
        )
        for i in range(SERIES_BUCKETS)
    ]
    return Series(bucket_s=round(bucket_s, 3), buckets=buckets)


def _evolution(
    scored: list[tuple[str, datetime, Any]],
    changes: list[tuple[datetime, int]],
    complete: bool,
    total: int,
    window: int,
) -> Evolution:
    """Points oldest first. The store's size at time t is today's count minus the creations and imports after
    t plus the deletions after t; points older than the history read (when it was cut short) are left out."""
    oldest_change = changes[-1][0] if changes else None
    points: list[EvolutionPoint] = []
    recent: list[tuple[float, float | None, float | None]] = []
    # `changes` is newest first; walking the finishes newest first too, undo the changes that came after each.
    size, undone = total, 0
    newest_first: list[tuple[str, datetime, Any, int]] = []
    for sid, ts, data in scored:
        while undone < len(changes) and changes[undone][0] > ts:
            size -= changes[undone][1]
            undone += 1
        if not complete and oldest_change is not None and ts < oldest_change:
            break
        newest_first.append((sid, ts, data, size))
    for sid, ts, data, size in reversed(newest_first):
        metrics = data["metrics"]
        recent.append((float(metrics["sr"]), _number(metrics.get("spl")), _number(metrics.get("osr"))))
        recent = recent[-window:]
        spl = [v for _, v, _ in recent if v is not None]
        osr = [v for _, _, v in recent if v is not None]
        points.append(
            EvolutionPoint(
                session_id=sid,
                finished_at=ts,
                experiences=max(size, 0),
                sr=float(metrics["sr"]),
                n=len(recent),
                rolling_sr=_mean([v for v, _, _ in recent]) or 0.0,
                rolling_spl=_mean(spl),
                rolling_osr=_mean(osr),
            )
        )
    return Evolution(window=window, points=points)


def _summary(row: SessionRow, step: Any, job: JobRow | None) -> SessionSummary:
    current = None
    if step is not None:
        response = step.response or {}
        current = CurrentStep.model_validate(
            {
                "step_index": step.step_index,
                "viewpoint_id": step.viewpoint_id,
                "action": response.get("action") or {"type": "stop"},
                "done": bool(step.done),
                "at": step.created_at,
            }
        )
    brief = None
    if job is not None:
        brief = JobBrief(
            id=job.id,
            status=job.status,  # type: ignore[arg-type]
            attempts=job.attempts,
            error=job.error,
            experience_ids=list((job.result or {}).get("experience_ids") or []),
        )
    return SessionSummary(
        id=row.id,
        status=row.status,  # type: ignore[arg-type]
        instruction=row.instruction,
        environment_id=row.environment_id,
        external_id=row.external_id,
        metadata=row.meta or {},
        created_by=row.created_by,
        step_count=row.step_count,
        last_seq=row.last_seq,
        current=current,
        metrics=row.metrics,
        reference_path=row.reference_path,
        feedback=row.feedback,
        reflection_job=brief,
        created_at=row.created_at,
        updated_at=row.updated_at,
        finished_at=row.finished_at,
    )
