"""Jobs leased from SQL: a lease that expires lets another worker take the job over."""

from __future__ import annotations

from datetime import datetime, timedelta

from sqlalchemy import ColumnElement, and_, or_, select
from sqlalchemy.ext.asyncio import AsyncSession

from app.db.models import JobRow, utcnow


async def get(db: AsyncSession, job_id: str) -> JobRow | None:
    return await db.get(JobRow, job_id)


def _due(now: datetime) -> ColumnElement[bool]:
    """A queued job whose retry delay has passed (a queued job's `lease_until` is its not-before), or a
    running one whose lease expired."""
    return or_(
        and_(JobRow.status == "queued", or_(JobRow.lease_until.is_(None), JobRow.lease_until <= now)),
        and_(JobRow.status == "running", JobRow.lease_until < now),
    )


async def lease_next(
    db: AsyncSession, *, worker_id: str, lease_s: float, now: datetime | None = None
) -> JobRow | None:
    """Take the oldest queued job (whose retry delay has passed), or a running one whose lease expired; bump
    attempts (the fencing token). A queued job's `lease_until` is the earliest time it may run again."""
    now = now or utcnow()
    stmt = (
        select(JobRow)
        .where(
            _due(now),
            JobRow.attempts < JobRow.max_attempts,
        )
        .order_by(JobRow.created_at, JobRow.id)
        .limit(1)
        .with_for_update(skip_locked=True)
    )
    job = (await db.execute(stmt)).scalar_one_or_none()
    if job is None:
        return None
    await _take(db, job, worker_id=worker_id, lease_s=lease_s, now=now)
    return job


async def any_due(db: AsyncSession, *, now: datetime | None = None) -> bool:
    """Whether a worker has anything to do: a queued job whose retry delay has passed, or a running one whose
    lease expired (to take over, or to fail when it is out of attempts). A read, so idle polls never take the
    write lock."""
    now = now or utcnow()
    stmt = select(JobRow.id).where(_due(now)).limit(1)
    return (await db.execute(stmt)).first() is not None


def assign_lease(job: JobRow, *, worker_id: str, lease_s: float, now: datetime) -> None:
    """Lease `job` to `worker_id`: running, the next attempt (the fencing token), a fresh lease. Also for a job
    leased in the transaction that creates it (its `attempts` starts at 0)."""
    job.status = "running"
    job.attempts += 1
    job.leased_by = worker_id
    job.lease_until = now + timedelta(seconds=lease_s)
    job.updated_at = now


async def _take(db: AsyncSession, job: JobRow, *, worker_id: str, lease_s: float, now: datetime) -> None:
    assign_lease(job, worker_id=worker_id, lease_s=lease_s, now=now)
    await db.flush()


async def expired_exhausted(db: AsyncSession, *, now: datetime | None = None) -> list[JobRow]:
    """Jobs with no attempts left that nobody will finish: running under an expired lease (their workers died
    every time), or queued (handed back on the last attempt by a version that left them so)."""
    now = now or utcnow()
    stmt = (
        select(JobRow)
        .where(
            or_(
                and_(JobRow.status == "running", JobRow.lease_until < now),
                JobRow.status == "queued",
            ),
            JobRow.attempts >= JobRow.max_attempts,
        )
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


async def lease_by_id(
    db: AsyncSession, job_id: str, *, worker_id: str, lease_s: float, now: datetime | None = None
) -> tuple[JobRow | None, float]:
    """Lease one named job (a queue delivered its id): (job, 0) when leased, (None, seconds) while another
    worker's lease still holds it, (None, 0) when there is nothing to do (unknown, finished or exhausted)."""
    now = now or utcnow()
    job = (await db.execute(select(JobRow).where(JobRow.id == job_id).with_for_update())).scalar_one_or_none()
    if job is None or job.status not in ("queued", "running") or job.attempts >= job.max_attempts:
        return None, 0.0
    if job.lease_until is not None and job.lease_until >= now:
        # running: another worker's lease holds it; queued: its retry delay has not passed yet
        return None, max((job.lease_until - now).total_seconds(), 0.001)
    await _take(db, job, worker_id=worker_id, lease_s=lease_s, now=now)
    return job, 0.0


async def pending_ids(db: AsyncSession, *, now: datetime | None = None, limit: int = 500) -> list[str]:
    """Jobs a worker should run: queued, or running under an expired lease, with attempts left."""
    now = now or utcnow()
    stmt = (
        select(JobRow.id)
        .where(
            or_(
                JobRow.status == "queued",
                and_(JobRow.status == "running", JobRow.lease_until < now),
            ),
            JobRow.attempts < JobRow.max_attempts,
        )
        .order_by(JobRow.created_at, JobRow.id)
        .limit(limit)
    )
    return list((await db.execute(stmt)).scalars().all())
