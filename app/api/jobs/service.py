"""Reading jobs."""

from __future__ import annotations

from app.api.errors import NotFound
from app.api.jobs.schemas import JobOut
from app.db.engine import Database
from app.db.models import JobRow
from app.db.repositories import jobs as repo


def job_out(row: JobRow) -> JobOut:
    return JobOut(
        id=row.id,
        kind=row.kind,  # type: ignore[arg-type]
        status=row.status,  # type: ignore[arg-type]
        attempts=row.attempts,
        result=row.result or {"experience_ids": []},
        error=row.error,
        session_id=row.session_id,
        max_attempts=row.max_attempts,
        created_at=row.created_at,
        updated_at=row.updated_at,
        finished_at=row.finished_at,
    )


class JobService:
    def __init__(self, *, db: Database) -> None:
        self.db = db

    async def get(self, job_id: str) -> JobOut:
        async with self.db() as db:
            row = await repo.get(db, job_id)
        if row is None:
            raise NotFound(f"There is no job {job_id}.")
        return job_out(row)
