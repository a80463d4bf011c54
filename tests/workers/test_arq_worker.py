"""Reflection jobs on arq (SEVLN_QUEUE_URL): the API enqueues the job id, an arq worker runs the embedded worker's
code path; exactly once, retried with backoff, and picked up again after its worker died. Needs the local Redis."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import func, select

from app.core.agent import NavigationAgent
from app.core.episode import ReflectionInput
from app.db.models import EventRow, ExperienceHistoryRow, ExperienceRow
from app.services.jobs import repository as jobs_repo
from app.services.jobs.queues import JOB_FUNCTION
from app.settings import Settings
from app.sim.synthetic import SyntheticWorld
from app.workers.arq_worker import backoff_s, build_worker
from tests.robot import drive
from tests.scaled.redis_server import RedisServer, require_redis_server
from tests.servers import unavailable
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
        unavailable(f"Redis at 127.0.0.1:6379 is unreachable ({exc}); start redis-server")
    client.flushdb()
    try:
        yield _redis_url()
    finally:
        client.flushdb()
        client.close()


@contextlib.asynccontextmanager
async def arq_worker(
    settings: Settings, embedder: Any, deliveries: asyncio.Queue[tuple[str, str]] | None = None
) -> AsyncIterator[Any]:
    """An arq worker with the app's settings, in this event loop (as `sevln worker` runs it in its own).
    With `deliveries`, each reflection job the worker ran and finished puts (job id, what it returned) there."""
    worker = build_worker(settings, embedder=embedder, handle_signals=False)
    if deliveries is not None:
        function = worker.functions[JOB_FUNCTION]
        run = function.coroutine

        async def recorded(ctx: dict[str, Any], job_id: str) -> Any:
            outcome = await run(ctx, job_id)
            deliveries.put_nowait((job_id, outcome))
            return outcome

        worker.functions[JOB_FUNCTION] = dataclasses.replace(function, coroutine=recorded)
    task = asyncio.create_task(worker.async_run())
    try:
        yield worker
    finally:
        worker.allow_pick_jobs = False  # let running jobs end, then stop (close() cancels what still runs)
        await asyncio.gather(*list(worker.tasks.values()), return_exceptions=True)
        await worker.close()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def _outcome_of(deliveries: asyncio.Queue[tuple[str, str]], job_id: str, timeout: float = 30.0) -> str:
    """What the worker returned the next time it ran `job_id` (another run's jobs on the same Redis database,
    unknown to this test's SQL, are passed over)."""

    async def next_run() -> str:
        while True:
            delivered, outcome = await deliveries.get()
            if delivered == job_id:
                return outcome

    return await asyncio.wait_for(next_run(), timeout)


async def _finish(client: httpx.AsyncClient) -> tuple[str, str]:
    episode = WORLD.episodes("synthetic:test")[0]
    session, _, _ = await drive(client, WORLD, episode, task=True)  # server-scored: active and indexed
    resp = await client.post(f"/v1/sessions/{session['id']}/finish", json={})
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
        deliveries: asyncio.Queue[tuple[str, str]] = asyncio.Queue()
        async with arq_worker(settings, embedder, deliveries):
            job = await wait_job(client, job_id)
            assert job["status"] == "done" and job["attempts"] == 1
            (exp_id,) = job["result"]["experience_ids"]
            assert await _outcome_of(deliveries, job_id) == "done"
            # A second delivery of the same id: the worker picks it up, finds the job done and changes nothing.
            await resources_of(client).queue.submit(job_id)
            assert await _outcome_of(deliveries, job_id) == "nothing to do"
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


# -- jobs always end on the queue worker too ----------------------------------------------------------------
async def test_a_reflection_longer_than_its_lease_is_not_cancelled_by_the_queue(
    app_factory: AppFactory, embedder: Any, redis_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A slow LLM: 2.5 s of reflection on a 1 s lease. arq's timeout is the job timeout plus a margin (it used to
    be the lease, so arq cancelled such a job on every attempt), the heartbeat renews the SQL lease and arq's
    in-progress key together: done at attempt 1, and arq's hold stays one lease (+10 s) long."""
    from arq.constants import in_progress_key_prefix

    real = NavigationAgent.reflect
    entered = asyncio.Event()

    async def slow(self: NavigationAgent, inputs: ReflectionInput) -> Any:
        entered.set()
        await asyncio.sleep(2.5)
        return await real(self, inputs)

    monkeypatch.setattr(NavigationAgent, "reflect", slow)
    app = app_factory(embedded_worker=False, queue_url=redis_url, job_lease_s=1.0, job_timeout_s=30.0)
    async with running(app) as client:
        _, job_id = await _finish(client)
        async with arq_worker(resources_of(client).settings, embedder) as worker:
            assert worker.functions["reflect"].timeout_s == 90.0  # job timeout + margin, not the lease
            await asyncio.wait_for(entered.wait(), 30)
            await asyncio.sleep(0.5)
            ttl_ms = await worker.pool.pttl(in_progress_key_prefix + job_id)
            assert 0 < ttl_ms <= 11_000  # one lease + 10 s, renewed by the heartbeat (arq set 100 s)
            job = await wait_job(client, job_id, timeout=30.0)
        assert job["status"] == "done" and job["attempts"] == 1 and job["error"] is None
        assert await _count(client, ExperienceRow) == 1


async def test_a_reflection_that_hangs_on_the_queue_fails_with_the_timeout(
    app_factory: AppFactory, embedder: Any, redis_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[float] = []

    async def hang(self: NavigationAgent, inputs: ReflectionInput) -> Any:
        calls.append(asyncio.get_running_loop().time())
        await asyncio.sleep(3600)

    monkeypatch.setattr(NavigationAgent, "reflect", hang)
    app = app_factory(
        embedded_worker=False,
        queue_url=redis_url,
        job_lease_s=1.0,
        job_timeout_s=0.8,
        job_max_attempts=2,
        job_retry_backoff_s=0.2,
    )
    async with running(app) as client:
        sid, job_id = await _finish(client)
        async with arq_worker(resources_of(client).settings, embedder):
            job = await wait_job(client, job_id, timeout=40.0)
        assert job["status"] == "failed" and job["attempts"] == 2 and len(calls) == 2, job
        assert job["error"] == (
            "ReflectionTimeout: the reflection did not finish within 0.8 s (SEVLN_JOB_TIMEOUT_S) on attempt 2 "
            "of 2; it was abandoned"
        )
        assert (await _event_types(client, sid))[-1] == "reflection.failed"


async def test_a_queue_job_cancelled_on_its_last_attempt_is_failed(
    app_factory: AppFactory, embedder: Any, redis_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The worker shuts down (arq cancels the job) during the job's only attempt: failed with the reason, not
    handed back as queued with no attempts left (where nothing would ever run it)."""
    entered = asyncio.Event()

    async def hang(self: NavigationAgent, inputs: ReflectionInput) -> Any:
        entered.set()
        await asyncio.sleep(3600)

    monkeypatch.setattr(NavigationAgent, "reflect", hang)
    app = app_factory(embedded_worker=False, queue_url=redis_url, job_max_attempts=1)
    async with running(app) as client:
        sid, job_id = await _finish(client)
        worker = build_worker(resources_of(client).settings, embedder=embedder, handle_signals=False)
        task = asyncio.create_task(worker.async_run())
        try:
            await asyncio.wait_for(entered.wait(), 30)
        finally:
            await worker.close()  # cancels what runs
            with contextlib.suppress(asyncio.CancelledError):
                await task
        job = (await client.get(f"/v1/jobs/{job_id}")).json()
        assert job["status"] == "failed" and job["attempts"] == 1
        assert job["error"] == (
            "Interrupted: the job was cancelled (its queue worker stopped) during the last attempt (1 of 1); "
            "it is not retried"
        )
        assert (await _event_types(client, sid))[-1] == "reflection.failed"


async def test_a_redis_outage_does_not_interrupt_a_running_reflection(
    app_factory: AppFactory, embedder: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Redis dies while a (slow) reflection runs: `sevln worker` rebuilds its arq worker, but lets the running
    job, which needs only SQL, finish first instead of cancelling it — done at attempt 1, no attempt lost."""
    from app.workers.arq_worker import supervise

    require_redis_server()
    redis = RedisServer(tmp_path / "redis").start()
    real = NavigationAgent.reflect
    entered = asyncio.Event()

    async def slow(self: NavigationAgent, inputs: ReflectionInput) -> Any:
        entered.set()
        await asyncio.sleep(2.5)
        return await real(self, inputs)

    monkeypatch.setattr(NavigationAgent, "reflect", slow)
    try:
        async with running(
            app_factory(embedded_worker=False, queue_url=redis.url, job_lease_s=2.0)
        ) as client:
            _, job_id = await _finish(client)
            worker = asyncio.create_task(supervise(resources_of(client).settings, embedder=embedder))
            try:
                await asyncio.wait_for(entered.wait(), 60)
                redis.stop()
                await asyncio.sleep(1.0)
                redis.start()
                job = await wait_job(client, job_id, timeout=30.0)
            finally:
                worker.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await worker
        assert job["status"] == "done" and job["attempts"] == 1, job
    finally:
        redis.stop()


async def test_the_queue_workers_events_reach_the_api_through_the_log_without_an_events_url(
    app_factory: AppFactory, embedder: Any, redis_url: str
) -> None:
    """SEVLN_QUEUE_URL without SEVLN_EVENTS_URL: no doorbell, but the worker writes its events to the shared log
    and the API's tail reads it every second, so a dashboard there still sees reflection.* live, once each."""
    async with running(app_factory(embedded_worker=False, queue_url=redis_url)) as client:
        live = resources_of(client).bus.subscribe(None)
        sid, job_id = await _finish(client)
        async with arq_worker(resources_of(client).settings, embedder):
            job = await wait_job(client, job_id)
            got: list[dict[str, Any]] = []
            async with asyncio.timeout(10):
                while not got or got[-1]["type"] != "experience.created":
                    message = await live.queue.get()
                    assert message is not None
                    got.append(message)
        assert job["status"] == "done"
        ours = [(m["seq"], m["type"]) for m in got if m["session_id"] == sid]
        stored = await _event_types(client, sid)
        assert [t for _, t in ours] == stored and [s for s, _ in ours] == list(range(1, len(stored) + 1))


class _FailingWorker:
    """Stands in for arq's worker: its main loop fails with `error`, or runs until cancelled when None."""

    def __init__(self, error: BaseException | None) -> None:
        self.error = error
        self.tasks: dict[str, asyncio.Task[Any]] = {}
        self.allow_pick_jobs = True
        self.ctx: dict[str, Any] = {}
        self.on_shutdown = None

    async def main(self) -> None:
        if self.error is not None:
            raise self.error
        await asyncio.Event().wait()

    async def close(self) -> None:
        return None


async def test_a_worker_that_fails_for_another_reason_than_redis_is_rebuilt(
    monkeypatch: pytest.MonkeyPatch, embedder: Any
) -> None:
    """A rebuilt worker whose start fails (here a store timing out) is rebuilt again; the process lives on."""
    from app.workers import arq_worker

    errors: list[BaseException | None] = [RuntimeError("the store timed out"), ValueError("again"), None]
    built: list[_FailingWorker] = []

    def build(*args: Any, **kwargs: Any) -> _FailingWorker:
        built.append(_FailingWorker(errors[len(built)] if len(built) < len(errors) else None))
        return built[-1]

    monkeypatch.setattr(arq_worker, "build_worker", build)
    monkeypatch.setattr(arq_worker, "FIRST_PAUSE_S", 0.01)
    task = asyncio.create_task(arq_worker.supervise(Settings(_env_file=None), embedder=embedder))  # type: ignore[call-arg]
    for _ in range(200):
        if len(built) == 3 or task.done():
            break
        await asyncio.sleep(0.01)
    assert not task.done(), task.exception()
    assert len(built) == 3  # two failures, then a worker that runs
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task


async def test_a_worker_that_keeps_failing_at_once_ends_the_process(
    monkeypatch: pytest.MonkeyPatch, embedder: Any
) -> None:
    from app.workers import arq_worker

    built: list[_FailingWorker] = []

    def build(*args: Any, **kwargs: Any) -> _FailingWorker:
        built.append(_FailingWorker(RuntimeError(f"a bug, failure {len(built) + 1}")))
        return built[-1]

    monkeypatch.setattr(arq_worker, "build_worker", build)
    monkeypatch.setattr(arq_worker, "FIRST_PAUSE_S", 0.001)
    monkeypatch.setattr(arq_worker, "REDIS_RETRY_CAP_S", 0.01)
    with pytest.raises(RuntimeError, match=f"failure {arq_worker.MAX_QUICK_FAILURES}"):
        await asyncio.wait_for(arq_worker.supervise(Settings(_env_file=None), embedder=embedder), 10)  # type: ignore[call-arg]
    assert len(built) == arq_worker.MAX_QUICK_FAILURES
