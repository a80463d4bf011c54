"""Reflection jobs on arq (SEVLN_QUEUE_URL): the API enqueues the job id, an arq worker runs the embedded worker's
code path; exactly once, retried with backoff, and picked up again after its worker died. Needs the local Redis."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Iterator
from typing import Any

import httpx
import pytest
from sqlalchemy import func, select

from app.core.agent import NavigationAgent
from app.core.episode import ReflectionInput
from app.db.models import EventRow, ExperienceHistoryRow, ExperienceRow
from app.services.jobs import repository as jobs_repo
from app.settings import Settings
from app.sim.synthetic import SyntheticWorld
from app.workers.arq_worker import backoff_s, build_worker
from tests.robot import drive, register
from tests.service import AppFactory, resources_of, running, wait_job

WORLD = SyntheticWorld(seed=5, houses=2)
REDIS_DB = 11  # a database of the local Redis of its own, flushed around each test


def _redis_url() -> str:
    return f"redis://127.0.0.1:6379/{REDIS_DB}"


@pytest.fixture
def redis_url() -> Iterator[str]:
    import redis

    client = redis.Redis.from_url(_redis_url(), socket_connect_timeout=2)
    try:
        client.ping()
    except redis.exceptions.ConnectionError as exc:
        pytest.skip(f"Redis at 127.0.0.1:6379 is unreachable ({exc}); start redis-server")
    client.flushdb()
    try:
        yield _redis_url()
    finally:
        client.flushdb()
        client.close()


@contextlib.asynccontextmanager
async def arq_worker(settings: Settings, embedder: Any) -> AsyncIterator[Any]:
    """An arq worker with the app's settings, in this event loop (as `sevln worker` runs it in its own)."""
    worker = build_worker(settings, embedder=embedder, handle_signals=False)
    task = asyncio.create_task(worker.async_run())
    try:
        yield worker
    finally:
        worker.allow_pick_jobs = False  # let running jobs end, then stop (close() cancels what still runs)
        await asyncio.gather(*list(worker.tasks.values()), return_exceptions=True)
        await worker.close()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def _finish(client: httpx.AsyncClient) -> tuple[str, str]:
    episode = WORLD.episodes("synthetic:test")[0]
    await register(client, WORLD, episode.scan)
    session, _, _ = await drive(client, WORLD, episode)
    resp = await client.post(f"/v1/sessions/{session['id']}/finish", json={"reference_path": episode.path})
    assert resp.status_code == 202, resp.text
    return session["id"], resp.json()["reflection_job"]["id"]


async def _count(client: httpx.AsyncClient, model: Any, *where: Any) -> int:
    async with resources_of(client).db() as db:
        return int((await db.execute(select(func.count()).select_from(model).where(*where))).scalar_one())


async def _event_types(client: httpx.AsyncClient, sid: str) -> list[str]:
    async with resources_of(client).db() as db:
        rows = (await db.execute(select(EventRow).where(EventRow.session_id == sid))).scalars().all()
    return [r.type for r in sorted(rows, key=lambda r: r.seq)]


def test_backoff_doubles_up_to_a_minute() -> None:
    assert [backoff_s(0.5, n) for n in (1, 2, 3, 4)] == [0.5, 1.0, 2.0, 4.0]
    assert backoff_s(1.0, 30) == 60.0


async def test_queue_worker_reflects_exactly_once(
    app_factory: AppFactory, embedder: Any, redis_url: str
) -> None:
    async with running(app_factory(embedded_worker=False, queue_url=redis_url)) as client:
        settings = resources_of(client).settings
        sid, job_id = await _finish(client)
        assert (await client.get(f"/v1/jobs/{job_id}")).json()["status"] == "queued"  # no embedded worker
        async with arq_worker(settings, embedder):
            job = await wait_job(client, job_id)
            assert job["status"] == "done" and job["attempts"] == 1
            (exp_id,) = job["result"]["experience_ids"]
            # A second delivery of the same id finds the job done and changes nothing.
            await resources_of(client).queue.submit(job_id)
            await asyncio.sleep(1.0)
        assert (await client.get(f"/v1/jobs/{job_id}")).json()["attempts"] == 1
        assert await _count(client, ExperienceRow) == 1
        assert await _count(client, ExperienceHistoryRow, ExperienceHistoryRow.experience_id == exp_id) == 1
        history = (await client.get(f"/v1/experiences/{exp_id}/history")).json()
        assert history[0]["actor"].startswith("worker:")
        types = await _event_types(client, sid)
        assert types.count("reflection.done") == 1 and types.count("experience.created") == 1
        landmarks = (await client.get(f"/v1/experiences/{exp_id}")).json()["landmarks"]
        hits = (
            await client.post("/v1/experiences/search", json={"query": "x", "landmarks": landmarks})
        ).json()
        assert [h["experience"]["id"] for h in hits].count(exp_id) == 1


async def test_failed_attempt_is_retried_after_backoff(
    app_factory: AppFactory, embedder: Any, redis_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = NavigationAgent.reflect
    calls: list[float] = []

    async def flaky(self: NavigationAgent, inputs: ReflectionInput) -> Any:
        calls.append(asyncio.get_running_loop().time())
        if len(calls) == 1:
            raise RuntimeError("the LLM timed out")
        return await real(self, inputs)

    monkeypatch.setattr(NavigationAgent, "reflect", flaky)
    app = app_factory(embedded_worker=False, queue_url=redis_url, job_retry_backoff_s=0.8, job_max_attempts=3)
    async with running(app) as client:
        _, job_id = await _finish(client)
        async with arq_worker(resources_of(client).settings, embedder):
            job = await wait_job(client, job_id)
        assert job["status"] == "done" and job["attempts"] == 2 and len(calls) == 2
        assert calls[1] - calls[0] >= 0.8  # the retry waited out the backoff
        assert await _count(client, ExperienceRow) == 1


async def test_job_of_a_dead_worker_is_picked_up_again(
    app_factory: AppFactory, embedder: Any, redis_url: str
) -> None:
    """A worker leased the job and died (no heartbeat, no release): the queue redelivers it, and it completes
    once the dead worker's lease has expired, with that worker's fencing token stale."""
    async with running(app_factory(embedded_worker=False, queue_url=redis_url)) as client:
        sid, job_id = await _finish(client)
        async with resources_of(client).db.begin() as db:
            dead = await jobs_repo.lease_next(db, worker_id="dead-worker", lease_s=1.5)
            assert dead is not None and dead.id == job_id
        async with arq_worker(resources_of(client).settings, embedder):
            await asyncio.sleep(0.5)
            assert (await client.get(f"/v1/jobs/{job_id}")).json()["status"] == "running"  # still leased
            job = await wait_job(client, job_id)
        assert job["status"] == "done" and job["attempts"] == 2
        async with resources_of(client).db() as db:
            assert await jobs_repo.get_fenced(db, job_id, worker_id="dead-worker", attempt=1) is None
        assert await _count(client, ExperienceRow) == 1
        types = await _event_types(client, sid)
        assert types.count("reflection.done") == 1 and types.count("experience.created") == 1


async def test_a_lost_enqueue_is_swept_from_sql(
    app_factory: AppFactory, embedder: Any, redis_url: str
) -> None:
    """Redis lost the entry (or was down at finish): the worker's sweep finds the queued job in SQL."""
    import redis.asyncio as aioredis

    async with running(app_factory(embedded_worker=False, queue_url=redis_url)) as client:
        _, job_id = await _finish(client)
        flush = aioredis.Redis.from_url(redis_url)
        await flush.flushdb()
        await flush.aclose()
        async with arq_worker(resources_of(client).settings, embedder):
            job = await wait_job(client, job_id, timeout=30.0)
        assert job["status"] == "done" and job["attempts"] == 1
