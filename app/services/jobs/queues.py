"""The two JobQueue implementations (app.services.jobs.queue): where a finished session's reflection job id goes,
the embedded worker's wake-up or an arq queue on Redis. Here, below the composition root, so that bootstrap opens
a queue without importing the workers that import bootstrap.

The SQL job row is the system of record for a job's status; a queue only carries the job id. Why arq (over SAQ,
Dramatiq, Celery): it is asyncio-native like the service (the job function is the embedded worker's own
coroutine, no thread or sync bridge), needs only Redis (which the scaled deployment already runs for events), and
gives what we need and no more: deduplication by job id (`_job_id`), retries with a chosen delay
(`Retry(defer=…)`, so exponential backoff is one line), and at-least-once delivery — a job stays in the queue
until it finishes, so when a worker dies its in-progress lock expires and another worker runs it again. The SQL
lease (attempts as a fencing token) turns that at-least-once into exactly-once.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

log = logging.getLogger(__name__)
QUEUE_NAME = "sevln:reflection"
JOB_FUNCTION = "reflect"


class LocalJobQueue:
    """Embedded default: wake the in-process worker, which leases jobs straight from SQL."""

    def __init__(self, wakeup: asyncio.Event) -> None:
        self.wakeup = wakeup

    async def submit(self, job_id: str) -> None:
        self.wakeup.set()

    async def close(self) -> None:
        return None


class ArqJobQueue:
    """Enqueue job ids on arq (Redis); the same id twice is one queue entry while it is pending or running."""

    def __init__(self, pool: Any) -> None:
        self.pool = pool

    @classmethod
    async def connect(cls, url: str) -> ArqJobQueue:
        from arq import create_pool

        return cls(await create_pool(redis_settings(url), default_queue_name=QUEUE_NAME))

    async def submit(self, job_id: str) -> None:
        await self.pool.enqueue_job(JOB_FUNCTION, job_id, _job_id=job_id)

    async def close(self) -> None:
        await self.pool.aclose()


def redis_settings(url: str) -> Any:
    from arq.connections import RedisSettings

    settings = RedisSettings.from_dsn(url)
    settings.conn_timeout = 5
    settings.conn_retries = 3
    return settings
