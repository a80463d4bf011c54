"""Reading jobs, optionally waiting (long poll) until a job reaches done or failed."""

from __future__ import annotations

import asyncio
import time

from app.db.engine import Database
from app.db.models import JobRow
from app.services.errors import NotFound
from app.services.events.bus import EventBus
from app.services.jobs import repository as repo
from app.services.jobs.schemas import JobOut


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


TERMINAL = ("done", "failed")
FINISH_EVENTS = ("reflection.done", "reflection.failed")
# While waiting, SQL is re-read at least this often, in case an event was lost (Redis pub/sub is fire-and-forget).
RECHECK_S = 0.5
MAX_WAIT_S = 30.0


class JobService:
    def __init__(self, *, db: Database, bus: EventBus | None = None) -> None:
        self.db = db
        self.bus = bus

    async def _read(self, job_id: str, fleet: str) -> JobOut:
        async with self.db() as db:
            row = await repo.get(db, job_id)
        if row is None or row.fleet_id != fleet:
            raise NotFound(f"There is no job {job_id}.")
        return job_out(row)

    async def get(self, job_id: str, fleet: str, wait_s: float = 0.0) -> JobOut:
        """The job now, or, with `wait_s` > 0, as soon as it is done or failed (at most `wait_s` later).

        Waiting listens on the event bus for the session's reflection.done/failed (the worker may be another
        process: the fan-out brings its events here), so a robot learns of the new experience at once instead
        of polling."""
        job = await self._read(job_id, fleet)
        if wait_s <= 0 or job.status in TERMINAL or self.bus is None:
            return job
        deadline = time.monotonic() + min(wait_s, MAX_WAIT_S)
        sub = self.bus.subscribe(job.session_id, fleet=fleet)
        try:
            job = await self._read(job_id, fleet)  # it may have finished before the subscription
            while job.status not in TERMINAL:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                try:
                    message = await asyncio.wait_for(sub.queue.get(), timeout=min(left, RECHECK_S))
                except TimeoutError:
                    message = {}
                if message is None:  # the bus dropped or closed this subscription
                    break
                if message and (
                    message.get("type") not in FINISH_EVENTS
                    or (message.get("data") or {}).get("job_id") != job_id
                ):
                    continue
                job = await self._read(job_id, fleet)
        finally:
            self.bus.unsubscribe(sub)
        return job
