"""Jobs leased from SQL: a lease that expires lets another worker take the job over."""

from __future__ import annotations

from datetime import datetime, timedelta

from sqlalchemy import and_, or_, select
from sqlalchemy.ext.asyncio import AsyncSession

from app.db.models import JobRow, utcnow


async def get(db: AsyncSession, job_id: str) -> JobRow | None:
    return await db.get(JobRow, job_id)


async def lease_next(
    db: AsyncSession, *, worker_id: str, lease_s: float, now: datetime | None = None
) -> JobRow | None:
    """Take the oldest queued job, or a running one whose lease expired; bump attempts (the fencing token)."""
    now = now or utcnow()
    stmt = (
        select(JobRow)
        .where(
            or_(
                JobRow.status == "queued",
                and_(JobRow.status == "running", JobRow.lease_until < now),
            ),
            JobRow.attempts < JobRow.max_attempts,
        )
        .order_by(JobRow.created_at, JobRow.id)
        .limit(1)
        .with_for_update(skip_locked=True)
    )
    job = (await db.execute(stmt)).scalar_one_or_none()
    if job is None:
        return None
    job.status = "running"
    job.attempts += 1
    job.leased_by = worker_id
    job.lease_until = now + timedelta(seconds=lease_s)
    job.updated_at = now
    await db.flush()
    return job


async def expired_exhausted(db: AsyncSession, *, now: datetime | None = None) -> list[JobRow]:
    """Running jobs whose lease expired with no attempts left (their workers died every time)."""
    now = now or utcnow()
    stmt = (
        select(JobRow)
        .where(JobRow.status == "running", JobRow.lease_until < now, JobRow.attempts >= JobRow.max_attempts)
        .with_for_update(skip_locked=True)
    )
    return list((await db.execute(stmt)).scalars().all())


async def get_fenced(db: AsyncSession, job_id: str, *, worker_id: str, attempt: int) -> JobRow | None:
    """The job only while this worker's lease (this attempt) still holds it."""
    stmt = (
        select(JobRow)
        .where(
            JobRow.id == job_id,
            JobRow.status == "running",
            JobRow.leased_by == worker_id,
            JobRow.attempts == attempt,
        )
        .with_for_update()
    )
    return (await db.execute(stmt)).scalar_one_or_none()
