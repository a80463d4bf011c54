"""Reflection jobs: completion, retrieval by the next session, failures, and a restart in the middle of a job."""

from __future__ import annotations

import asyncio
from datetime import timedelta
from typing import Any

import httpx
import pytest
from sqlalchemy import func, select

from app.core.episode import ReflectionInput
from app.db.models import EventRow, ExperienceHistoryRow, ExperienceRow, JobRow, utcnow
from app.services.jobs import repository as jobs_repo
from app.sim.synthetic import SyntheticWorld
from app.workers.reflection import job_runner
from bench.http_robot import HttpRobot
from tests.robot import drive, register
from tests.service import AppFactory, resources_of, running, wait_job

WORLD = SyntheticWorld(seed=5, houses=2)


async def _finished_episode(client: httpx.AsyncClient, index: int = 0) -> tuple[str, dict[str, Any]]:
    episode = WORLD.episodes("synthetic:test")[index]
    session, _, _ = await drive(client, WORLD, episode, task=True)  # scored by the server: active
    resp = await client.post(f"/v1/sessions/{session['id']}/finish", json={})
    assert resp.status_code == 202, resp.text
    return session["id"], resp.json()


async def _count(client: httpx.AsyncClient, model: Any, *where: Any) -> int:
    async with resources_of(client).db() as db:
        return int((await db.execute(select(func.count()).select_from(model).where(*where))).scalar_one())


async def test_reflection_job_stores_experience_and_next_session_retrieves_it(
    client: httpx.AsyncClient,
) -> None:
    sid, fin = await _finished_episode(client)
    job = await wait_job(client, fin["reflection_job"]["id"])
    assert job["status"] == "done" and job["attempts"] == 1 and job["error"] is None
    (exp_id,) = job["result"]["experience_ids"]

    exp = (await client.get(f"/v1/experiences/{exp_id}")).json()
    assert exp["source_session_id"] == sid and exp["version"] == 1 and exp["status"] == "active"
    session = (await client.get(f"/v1/sessions/{sid}")).json()
    assert exp["landmarks"] == session["landmarks"]
    assert exp["outcome"] == fin["metrics"]

    history = (await client.get(f"/v1/experiences/{exp_id}/history")).json()
    assert [h["action"] for h in history] == ["created"] and history[0]["actor"].startswith("worker:")

    again = await client.post("/v1/sessions", json={"instruction": session["instruction"]})
    retrieved = again.json()["experiences"]
    assert retrieved and retrieved[0]["id"] == exp_id and retrieved[0]["similarity"] > 0.99

    types = [e.type for e in await _events(client, sid)]
    assert types[-3:] == ["reflection.started", "reflection.done", "experience.created"]


async def test_reflection_writes_lessons_that_are_indexed_curated_and_rebuilt(
    client: httpx.AsyncClient,
) -> None:
    """Every step is judged against the reference path: the experience carries its lessons (session metadata
    names the path), they are indexed, a quarantine removes them from the index, a reindex rebuilds them."""
    episode = WORLD.episodes("synthetic:test")[0]
    await register(client, WORLD, episode.scan)
    robot = HttpRobot(client, WORLD)
    body = {"task_id": await robot.ensure_task(episode), "metadata": {"path_id": "p9"}}
    session = await robot.create_session(body)
    await robot.drive(session["id"], episode, max_steps=15)
    fin = await robot.finish(session["id"], {})
    assert fin is not None
    job = await wait_job(client, fin["reflection_job"]["id"])
    (exp_id,) = job["result"]["experience_ids"]
    exp = (await client.get(f"/v1/experiences/{exp_id}")).json()
    assert exp["metadata"]["path_id"] == "p9" and exp["lessons"]
    kinds = {lesson["kind"] for lesson in exp["lessons"]}
    assert kinds <= {"move", "stop", "option", "stop_state"} and "option" in kinds  # the start is on the path
    # the built-in policy recorded its stop state at every step, and each was judged (curated and rebuilt below)
    assert "stop_state" in kinds
    assert all(
        lesson["judged_by"] == "reference_path" and lesson["trust"] == 1.0 for lesson in exp["lessons"]
    )
    lessons = resources_of(client).retriever.lessons
    assert lessons.count() == len(exp["lessons"])
    patched = await client.patch(f"/v1/experiences/{exp_id}", json={"status": "quarantined", "version": 1})
    assert patched.status_code == 200 and lessons.count() == 0  # never retrieved again, not even its lessons
    await client.patch(f"/v1/experiences/{exp_id}", json={"status": "active"})
    assert lessons.count() == len(exp["lessons"])
    resources = resources_of(client)
    assert await resources.experiences.reindex() == 1 and lessons.count() == len(exp["lessons"])


async def _events(client: httpx.AsyncClient, sid: str) -> list[EventRow]:
    async with resources_of(client).db() as db:
        rows = await db.execute(select(EventRow).where(EventRow.session_id == sid).order_by(EventRow.seq))
        return list(rows.scalars().all())


async def test_zero_shot_when_reflection_disabled(client: httpx.AsyncClient) -> None:
    episode = WORLD.episodes("synthetic:test")[0]
    await register(client, WORLD, episode.scan)
    session, _, _ = await drive(client, WORLD, episode, config={"reflection": False, "shots": 0})
    resp = await client.post(f"/v1/sessions/{session['id']}/finish", json={"reference_path": episode.path})
    assert resp.status_code == 202 and resp.json()["reflection_job"] is None
    assert await _count(client, JobRow) == 0


async def test_failing_job_records_error_and_attempts(
    app_factory: AppFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    async with running(app_factory(job_max_attempts=2)) as client:
        calls: list[str] = []

        async def broken(*_a: Any, **_k: Any) -> None:
            calls.append("x")
            raise RuntimeError("corrector exploded")

        monkeypatch.setattr(resources_of(client).agent, "reflect", broken)
        sid, fin = await _finished_episode(client)
        job = await wait_job(client, fin["reflection_job"]["id"])
        assert job["status"] == "failed" and job["attempts"] == 2 and len(calls) == 2
        assert job["error"] == "RuntimeError: corrector exploded"
        assert [e.type for e in await _events(client, sid)][-1] == "reflection.failed"
        assert await _count(client, ExperienceRow) == 0


async def test_an_idle_worker_poll_takes_no_write_lock(client: httpx.AsyncClient) -> None:
    """With nothing to do, leasing is a read: it answers while another transaction holds the write lock
    (it used to queue behind every step's write, five times a second)."""
    resources = resources_of(client)
    worker = job_runner(resources)
    async with resources.db.begin() as db:
        await db.execute(select(func.count()).select_from(JobRow))
        assert await asyncio.wait_for(worker.lease(), timeout=5) is None
    sid, fin = await _finished_episode(client)
    job = await wait_job(client, fin["reflection_job"]["id"])
    assert job["status"] == "done" and job["attempts"] == 1


async def test_store_outage_retries_with_backoff_and_keeps_the_attempts(
    app_factory: AppFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Three failures with the store unreachable, on a job allowed two attempts: it still completes, each retry
    waited its backoff (0.2, 0.4, 0.8 s), and the experience is written once."""
    from app.core.ports import StoreUnavailable

    async with running(app_factory(job_max_attempts=2, job_retry_backoff_s=0.2)) as client:
        agent = resources_of(client).agent
        real = agent.reflect
        calls: list[float] = []

        async def flaky(*args: Any, **kwargs: Any) -> Any:
            calls.append(asyncio.get_running_loop().time())
            if len(calls) <= 3:
                raise StoreUnavailable("the Chroma server cannot be reached (ConnectError: refused)")
            return await real(*args, **kwargs)

        monkeypatch.setattr(agent, "reflect", flaky)
        _, fin = await _finished_episode(client)
        job = await wait_job(client, fin["reflection_job"]["id"])
        assert job["status"] == "done", job
        assert job["attempts"] == 4 and job["max_attempts"] == 5
        gaps = [b - a for a, b in zip(calls, calls[1:], strict=False)]
        assert all(gap >= want * 0.9 for gap, want in zip(gaps, (0.2, 0.4, 0.8), strict=True)), gaps
        assert await _count(client, ExperienceRow) == 1


async def test_dead_worker_lease_expires_and_job_completes_exactly_once(app_factory: AppFactory) -> None:
    """A worker that leased the job and died (no heartbeat, no release): the next app re-leases it after expiry."""
    async with running(app_factory(embedded_worker=False)) as client:
        sid, fin = await _finished_episode(client)
        job_id = fin["reflection_job"]["id"]
        async with resources_of(client).db.begin() as db:
            dead = await jobs_repo.lease_next(db, worker_id="dead-worker", lease_s=0.5)
            assert dead is not None and dead.id == job_id
        assert (await client.get(f"/v1/jobs/{job_id}")).json()["status"] == "running"

    await asyncio.sleep(0.6)
    async with running(app_factory()) as client:
        job = await wait_job(client, job_id)
        assert job["status"] == "done" and job["attempts"] == 2
        (exp_id,) = job["result"]["experience_ids"]
        # The dead worker's fencing token is stale: it can no longer complete or touch the job.
        async with resources_of(client).db() as db:
            assert await jobs_repo.get_fenced(db, job_id, worker_id="dead-worker", attempt=1) is None
        assert await _count(client, ExperienceRow) == 1
        assert await _count(client, ExperienceHistoryRow, ExperienceHistoryRow.experience_id == exp_id) == 1
        types = [e.type for e in await _events(client, sid)]
        assert types.count("reflection.started") == 1  # the dead worker wrote none (leased by hand)
        assert types.count("reflection.done") == 1 and types.count("experience.created") == 1
        hits = (
            await client.post(
                "/v1/experiences/search",
                json={
                    "query": "x",
                    "landmarks": (await client.get(f"/v1/experiences/{exp_id}")).json()["landmarks"],
                },
            )
        ).json()
        assert [h["experience"]["id"] for h in hits].count(exp_id) == 1


async def test_restart_in_the_middle_of_a_job(
    app_factory: AppFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The app stops while reflect() is running; the next app runs the job again and stores it once."""
    app = app_factory(job_lease_s=0.6)
    async with running(app) as client:
        entered = asyncio.Event()

        async def hang(*_a: Any, **_k: Any) -> None:
            entered.set()
            await asyncio.sleep(3600)

        monkeypatch.setattr(resources_of(client).agent, "reflect", hang)
        sid, fin = await _finished_episode(client)
        job_id = fin["reflection_job"]["id"]
        await asyncio.wait_for(entered.wait(), 10)
        await asyncio.sleep(0.4)  # long enough for one heartbeat to renew the lease
        running_job = (await client.get(f"/v1/jobs/{job_id}")).json()
        assert running_job["status"] == "running" and running_job["attempts"] == 1

    async with running(app_factory()) as client:
        job = await wait_job(client, job_id)
        assert job["status"] == "done" and job["attempts"] == 2
        assert await _count(client, ExperienceRow) == 1
        types = [e.type for e in await _events(client, sid)]
        assert types.count("reflection.started") == 2
        assert types.count("reflection.done") == 1 and types.count("experience.created") == 1


async def test_rerun_of_a_completed_reflection_does_not_duplicate(client: httpx.AsyncClient) -> None:
    """Re-queue a done job by hand: the deterministic id makes the second run store nothing new."""
    sid, fin = await _finished_episode(client)
    job_id = fin["reflection_job"]["id"]
    first = await wait_job(client, job_id)
    async with resources_of(client).db.begin() as db:
        row = await db.get(JobRow, job_id)
        assert row is not None
        row.status, row.updated_at, row.created_at = "queued", utcnow(), utcnow() - timedelta(seconds=1)
    resources_of(client).worker_wakeup.set()
    await asyncio.sleep(0.1)
    second = await wait_job(client, job_id)
    assert second["attempts"] == 2 and second["result"] == first["result"]
    assert await _count(client, ExperienceRow) == 1
    types = [e.type for e in await _events(client, sid)]
    assert types.count("reflection.done") == 2 and types.count("experience.created") == 1


async def test_job_long_poll_answers_when_the_job_is_done(client: httpx.AsyncClient) -> None:
    _, fin = await _finished_episode(client)
    job_id = fin["reflection_job"]["id"]
    t0 = asyncio.get_running_loop().time()
    job = (await client.get(f"/v1/jobs/{job_id}", params={"wait_s": 10})).json()
    assert job["status"] == "done" and job["result"]["experience_ids"]
    assert asyncio.get_running_loop().time() - t0 < 5.0
    for bad in (-1, 31, "soon"):
        resp = await client.get(f"/v1/jobs/{job_id}", params={"wait_s": bad})
        assert resp.status_code == 422 and resp.json()["error"] == "ValidationError", resp.text


async def test_job_long_poll_gives_up_after_wait_s(app_factory: AppFactory) -> None:
    async with running(app_factory(embedded_worker=False)) as client:
        _, fin = await _finished_episode(client)
        job_id = fin["reflection_job"]["id"]
        t0 = asyncio.get_running_loop().time()
        job = (await client.get(f"/v1/jobs/{job_id}", params={"wait_s": 0.6})).json()
        took = asyncio.get_running_loop().time() - t0
        assert job["status"] == "queued" and 0.55 <= took < 3.0, (job, took)
        assert (await client.get("/v1/jobs/job_nope", params={"wait_s": 1})).status_code == 404


async def _until_idle(client: httpx.AsyncClient) -> Any:
    """The embedded worker, once it waits for work (a reservation taken and given back proves it)."""
    worker = resources_of(client).sessions.handoff
    for _ in range(250):
        if worker.reserve():
            worker.hand_over(None)
            return worker
        await asyncio.sleep(0.02)
    pytest.fail("the embedded worker never waited for work")


async def test_an_idle_worker_takes_the_job_in_the_finish_transaction(app_factory: AppFactory) -> None:
    """No leasing transaction: finish commits the job as running under the idle embedded worker's lease (a long
    poll interval keeps the worker waiting rather than polling when finish comes)."""
    async with running(app_factory(worker_poll_s=30.0)) as client:
        await _until_idle(client)
        sid, fin = await _finished_episode(client)
        assert fin["reflection_job"]["status"] == "running"
        job = await wait_job(client, fin["reflection_job"]["id"])
        assert job["status"] == "done" and job["attempts"] == 1 and job["result"]["experience_ids"]
        types = [e.type for e in await _events(client, sid)]
        assert types[-5:] == [
            "session.stopped",
            "session.finished",
            "reflection.started",
            "reflection.done",
            "experience.created",
        ]


async def test_a_busy_worker_leaves_the_next_job_queued_for_its_next_lease(
    app_factory: AppFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    async with running(app_factory(worker_poll_s=30.0)) as client:
        await _until_idle(client)
        agent = resources_of(client).agent
        original = agent.reflect
        entered, release = asyncio.Event(), asyncio.Event()

        async def held(inputs: ReflectionInput) -> Any:
            entered.set()
            await release.wait()
            return await original(inputs)

        monkeypatch.setattr(agent, "reflect", held)
        _, first = await _finished_episode(client, 0)
        await asyncio.wait_for(entered.wait(), 10)
        _, second = await _finished_episode(client, 1)
        assert first["reflection_job"]["status"] == "running"
        assert second["reflection_job"]["status"] == "queued"  # the worker is busy: nothing is handed to it
        release.set()
        for fin in (first, second):
            job = await wait_job(client, fin["reflection_job"]["id"])
            assert job["status"] == "done" and job["attempts"] == 1
        assert await _count(client, ExperienceRow) == 2


async def test_a_job_handed_to_a_stopped_worker_is_queued_again(app_factory: AppFactory) -> None:
    """The worker stops between the reservation and the hand-over: the job goes back to queued (no lease to
    wait out), and the next app runs it; a reservation ended without a job frees the worker again."""
    async with running(app_factory(worker_poll_s=30.0)) as client:
        resources = resources_of(client)
        worker = await _until_idle(client)
        assert worker.reserve() and not worker.reserve()  # one reservation at a time
        worker.hand_over(None)  # the creating transaction failed
        assert worker.reserve()
        sid, _ = await _finished_episode(client)  # reserved meanwhile: this job is queued the usual way
        resources.worker_stop.set()
        await resources.worker_task
        now = utcnow()
        job = JobRow(
            id="job_handed_late", kind="reflection", status="queued", session_id=sid,
            attempts=0, max_attempts=3, created_at=now, updated_at=now,
        )  # fmt: skip
        worker.lease_new(job, now)
        async with resources.db.begin() as db:
            db.add(job)
        worker.hand_over(job)
        for _ in range(100):
            async with resources.db() as db:
                row = await db.get(JobRow, "job_handed_late")
            if row is not None and row.status == "queued":
                break
            await asyncio.sleep(0.02)
        assert row is not None and row.status == "queued" and row.leased_by is None and row.attempts == 1

    async with running(app_factory()) as client:
        job = await wait_job(client, "job_handed_late")
        assert job["status"] == "done" and job["attempts"] == 2


# -- jobs always end: slow, hanging and interrupted reflections --------------------------------------------
async def _job_row(client: httpx.AsyncClient, job_id: str) -> JobRow:
    async with resources_of(client).db() as db:
        row = await db.get(JobRow, job_id)
    assert row is not None
    return row


async def test_a_reflection_longer_than_its_lease_completes_on_the_first_attempt(
    app_factory: AppFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A slow LLM: the reflection takes 4.5 s, three times the 1.5 s lease (long enough that a loaded 2-core
    machine still renews it in time). The heartbeat keeps the lease (it is extended while the job runs) and the
    attempt timeout (10 s) is far away: done at attempt 1, once."""
    async with running(app_factory(job_lease_s=1.5, job_timeout_s=10.0)) as client:
        agent = resources_of(client).agent
        real = agent.reflect
        calls: list[float] = []

        async def slow(inputs: ReflectionInput) -> Any:
            calls.append(asyncio.get_running_loop().time())
            await asyncio.sleep(4.5)
            return await real(inputs)

        monkeypatch.setattr(agent, "reflect", slow)
        sid, fin = await _finished_episode(client)
        job_id = fin["reflection_job"]["id"]
        await asyncio.sleep(2.5)  # well past the first lease
        running_row = await _job_row(client, job_id)
        assert running_row.status == "running" and running_row.attempts == 1
        assert running_row.lease_until is not None and running_row.lease_until > utcnow()  # renewed
        job = await wait_job(client, job_id)
        assert job["status"] == "done" and job["attempts"] == 1 and job["error"] is None
        assert len(calls) == 1 and await _count(client, ExperienceRow) == 1
        types = [e.type for e in await _events(client, sid)]
        assert types.count("reflection.started") == 1 and types.count("reflection.done") == 1


async def test_a_reflection_that_hangs_fails_after_its_last_attempt_naming_the_timeout(
    app_factory: AppFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An LLM that never answers, while the heartbeat keeps the lease alive: each attempt is abandoned after
    SEVLN_JOB_TIMEOUT_S, and after the last one the job is failed, saying so (never running forever)."""
    app = app_factory(job_lease_s=0.6, job_timeout_s=0.8, job_max_attempts=2, job_retry_backoff_s=0.1)
    async with running(app) as client:
        calls: list[float] = []

        async def hang(*_a: Any, **_k: Any) -> None:
            calls.append(asyncio.get_running_loop().time())
            await asyncio.sleep(3600)

        monkeypatch.setattr(resources_of(client).agent, "reflect", hang)
        sid, fin = await _finished_episode(client)
        job = await wait_job(client, fin["reflection_job"]["id"], timeout=30.0)
        assert job["status"] == "failed" and job["attempts"] == 2 and len(calls) == 2
        assert job["error"] == (
            "ReflectionTimeout: the reflection did not finish within 0.8 s (SEVLN_JOB_TIMEOUT_S) on attempt 2 "
            "of 2; it was abandoned"
        )
        assert job["finished_at"] is not None
        events = await _events(client, sid)
        assert [e.type for e in events][-1] == "reflection.failed"
        assert events[-1].data == {"job_id": job["id"], "attempts": 2, "error": job["error"]}
        assert await _count(client, ExperienceRow) == 0


async def test_a_job_stopped_on_its_last_attempt_is_failed_not_left_queued(
    app_factory: AppFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The server stops during the only attempt a job has: handed back it could never run again (attempts =
    max_attempts), so it is failed with the reason instead of staying queued forever."""
    app = app_factory(job_max_attempts=1, job_timeout_s=600.0)
    async with running(app) as client:
        entered = asyncio.Event()

        async def hang(*_a: Any, **_k: Any) -> None:
            entered.set()
            await asyncio.sleep(3600)

        monkeypatch.setattr(resources_of(client).agent, "reflect", hang)
        sid, fin = await _finished_episode(client)
        job_id = fin["reflection_job"]["id"]
        await asyncio.wait_for(entered.wait(), 10)
    async with running(app_factory(embedded_worker=False)) as client:
        job = (await client.get(f"/v1/jobs/{job_id}")).json()
        assert job["status"] == "failed" and job["attempts"] == 1
        assert job["error"] == (
            "Interrupted: the worker stopped during the last attempt (1 of 1); it is not retried"
        )
        assert [e.type for e in await _events(client, sid)][-1] == "reflection.failed"


async def test_a_job_left_queued_without_attempts_is_failed_by_the_next_poll(app_factory: AppFactory) -> None:
    """What an older version left behind (a job handed back on its last attempt, queued with no attempts left)
    is failed by the worker's next poll."""
    async with running(app_factory(embedded_worker=False)) as client:
        sid, fin = await _finished_episode(client)
        job_id = fin["reflection_job"]["id"]
        async with resources_of(client).db.begin() as db:
            row = await db.get(JobRow, job_id)
            assert row is not None
            row.status, row.attempts, row.max_attempts = "queued", 3, 3
    async with running(app_factory()) as client:
        job = await wait_job(client, job_id)
        assert job["status"] == "failed" and job["attempts"] == 3
        assert job["error"] == (
            "Interrupted: the job was handed back on its last attempt (3 of 3); it is not retried"
        )
        assert [e.type for e in await _events(client, sid)][-1] == "reflection.failed"


async def test_a_lease_renewal_that_fails_once_is_retried_not_fatal(
    app_factory: AppFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The database refuses one heartbeat (briefly away): the lease is renewed on the next try and the slow
    reflection still completes at attempt 1."""
    async with running(app_factory(job_lease_s=0.6, job_timeout_s=10.0)) as client:
        agent = resources_of(client).agent
        real = agent.reflect
        original = jobs_repo.get_fenced
        failures: list[str] = []

        async def flaky_fenced(db: Any, job_id: str, **kwargs: Any) -> Any:
            if reflecting.is_set() and not failures:
                failures.append(job_id)
                raise ConnectionError("the database went away")
            return await original(db, job_id, **kwargs)

        reflecting = asyncio.Event()

        async def slow(inputs: ReflectionInput) -> Any:
            reflecting.set()
            await asyncio.sleep(1.5)
            reflecting.clear()
            return await real(inputs)

        monkeypatch.setattr(agent, "reflect", slow)
        monkeypatch.setattr(jobs_repo, "get_fenced", flaky_fenced)
        _, fin = await _finished_episode(client)
        job = await wait_job(client, fin["reflection_job"]["id"])
        assert failures and job["status"] == "done" and job["attempts"] == 1
