"""Shared stores briefly unavailable: the Chroma server, and Redis (queue + event fan-out).

Steps keep answering (retrieval degrades to zero-shot and the session says so), nothing is lost (every step,
event, job and experience is in SQL, the system of record), and the system recovers by itself once the store is
back: a parked reflection job completes, retrieval returns experiences again. Live events never stop: a subscriber
of the whole run receives every stored event once, in id order, Redis outage or not (SQL is the event log; Redis
only rings a doorbell). Five Redis restarts under ten robots: tests/scaled/test_event_delivery.py."""

from __future__ import annotations

import asyncio
import contextlib
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.sim.synthetic import SyntheticWorld
from bench.processes import chroma_executable
from tests.robot import drive, register
from tests.scaled.redis_server import RedisServer, require_redis_server
from tests.servers import ChromaServer, unavailable
from tests.service import make_settings, running

pytestmark = [pytest.mark.scaled, pytest.mark.slow]  # slow: processes, servers, seconds each
WORLD = SyntheticWorld(seed=11, houses=2)


async def _job(client: httpx.AsyncClient, job_id: str) -> dict[str, Any]:
    return (await client.get(f"/v1/jobs/{job_id}")).json()


async def _wait_done(client: httpx.AsyncClient, job_id: str, timeout: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = await _job(client, job_id)
        if job["status"] in ("done", "failed"):
            return job
        await asyncio.sleep(0.1)
    raise AssertionError(f"job {job_id} did not finish in {timeout:.0f} s: {await _job(client, job_id)}")


async def _episode(client: httpx.AsyncClient, index: int) -> tuple[dict[str, Any], list[dict[str, Any]], str]:
    """Drive one synthetic episode and finish it; (session, steps, reflection job id)."""
    episode = WORLD.episodes("synthetic:test")[index]
    await register(client, WORLD, episode.scan)
    session, steps, _ = await drive(client, WORLD, episode, task=True)
    t0 = time.monotonic()
    fin = await client.post(f"/v1/sessions/{session['id']}/finish", json={})
    assert fin.status_code == 202, fin.text
    assert time.monotonic() - t0 < 5.0, "finish must not wait for a store that is down"
    return session, steps, fin.json()["reflection_job"]["id"]


async def _stored(app: Any) -> list[tuple[int, str, int, str]]:
    """(id, session_id, seq, type) of every stored event, in id order."""
    from sqlalchemy import select

    from app.db.models import EventRow

    async with app.state.resources.db() as db:
        rows = (await db.execute(select(EventRow).order_by(EventRow.id))).scalars().all()
    return [(r.id, r.session_id, r.seq, r.type) for r in rows]


async def _drain_until(sub: Any, count: int, timeout: float) -> list[dict[str, Any]]:
    """Messages of a bus subscription until `count` have come (or `timeout` passes), then a moment more (so
    that a duplicate would show)."""
    got: list[dict[str, Any]] = []
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while loop.time() < deadline and len(got) < count:
        with contextlib.suppress(TimeoutError):
            message = await asyncio.wait_for(sub.queue.get(), timeout=0.2)
            assert message is not None, "the bus ended the subscription"
            got.append(message)
    await asyncio.sleep(1.5)
    while not sub.queue.empty():
        got.append(sub.queue.get_nowait())
    return got


# -- Chroma ------------------------------------------------------------------------------------------------
@pytest.fixture
def chroma(tmp_path: Path) -> Iterator[ChromaServer]:
    if chroma_executable() is None:
        unavailable("the chroma CLI (from the chromadb package) is not installed")
    server = ChromaServer(tmp_path / "chroma").start()
    yield server
    server.stop()


async def test_chroma_down_steps_answer_zero_shot_and_reflection_waits_for_it(
    chroma: ChromaServer, embedder: Any, tmp_path: Path
) -> None:
    settings = make_settings(
        tmp_path / "var", chroma_url=chroma.url, job_retry_backoff_s=0.2, worker_poll_s=0.1
    )
    from app.main import create_app

    async with running(create_app(settings, embedder=embedder)) as client:
        first, _, job_id = await _episode(client, 0)
        job = await _wait_done(client, job_id, 30)
        assert job["status"] == "done"
        (kept,) = job["result"]["experience_ids"]

        chroma.stop()
        session, steps, down_job = await _episode(client, 1)
        assert session["experiences"] == []
        assert "Chroma server cannot be reached" in (session["retrieval_note"] or "")
        assert steps and all(s["action"]["type"] in ("move", "stop") for s in steps)
        search = await client.post("/v1/experiences/search", json={"query": "kitchen", "k": 2})
        assert search.status_code == 503 and search.json()["error"] == "Unavailable", search.text
        await asyncio.sleep(2.0)
        parked = await _job(client, down_job)
        assert parked["status"] in ("queued", "running"), parked  # never failed for an outage
        assert "StoreUnavailable" in (parked["error"] or "") or parked["attempts"] == 0

        chroma.start()  # same port, same data
        job = await _wait_done(client, down_job, 40)
        assert job["status"] == "done", job
        (written,) = job["result"]["experience_ids"]
        listed = (await client.get("/v1/experiences", params={"limit": 50})).json()["items"]
        assert sorted(e["id"] for e in listed) == sorted({kept, written})
        again = (
            await client.post("/v1/experiences/search", json={"query": first["instruction"], "k": 5})
        ).json()
        assert {kept, written} <= {h["experience"]["id"] for h in again}

        episode = WORLD.episodes("synthetic:test")[2]
        resp = await client.post(
            "/v1/sessions", json={"instruction": episode.instruction, "environment_id": episode.scan}
        )
        assert resp.status_code == 201
        assert resp.json()["retrieval_note"] is None and len(resp.json()["experiences"]) == 2


# -- Redis -------------------------------------------------------------------------------------------------
@pytest.fixture
def redis_server(tmp_path: Path) -> Iterator[RedisServer]:
    require_redis_server()
    server = RedisServer(tmp_path / "redis").start()
    yield server
    server.stop()


async def test_redis_down_steps_answer_and_queue_and_events_recover(
    redis_server: RedisServer, embedder: Any, tmp_path: Path
) -> None:
    var = tmp_path / "var"
    overrides = {
        "queue_url": redis_server.url,
        "events_url": redis_server.url,
        "embedded_worker": False,
        "job_retry_backoff_s": 0.2,
        "job_lease_s": 5.0,
    }
    settings = make_settings(var, **overrides)
    env = {k: v for k, v in os.environ.items() if not k.startswith("SEVLN_")}
    env.update(
        SEVLN_VAR_DIR=str(var),
        SEVLN_QUEUE_URL=redis_server.url,
        SEVLN_EVENTS_URL=redis_server.url,
        SEVLN_JOB_RETRY_BACKOFF_S="0.2",
        SEVLN_JOB_LEASE_S="5",
        SEVLN_EMBEDDER_PROCESSES="0",
        HF_HUB_OFFLINE="1",
    )
    from app.main import create_app

    app = create_app(settings, embedder=embedder)
    async with running(app) as client:
        log = (tmp_path / "worker.log").open("ab")
        worker = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "worker"], env=env, stdout=log, stderr=subprocess.STDOUT
        )
        try:
            bus = app.state.resources.bus
            live = bus.subscribe()
            _, _, job_id = await _episode(client, 0)
            assert (await _wait_done(client, job_id, 90))["status"] == "done"

            redis_server.stop()
            session, steps, down_job = await _episode(client, 1)
            assert steps and steps[-1]["done"]
            await asyncio.sleep(1.0)
            assert (await _job(client, down_job))["status"] == "queued"
            assert worker.poll() is None, "the worker must outlive a Redis outage"

            redis_server.start()  # same port, empty: the queue entry was never written
            job = await _wait_done(client, down_job, 60)
            assert job["status"] == "done", job
            assert worker.poll() is None

            # Live events flow again, and the bus subscriber of the whole run got every event in SQL — those
            # written while Redis was down and the worker process's reflection events included — once each,
            # in global id order.
            _, _, third = await _episode(client, 2)
            assert (await _wait_done(client, third, 60))["status"] == "done"
            stored_events = await _stored(app)
            got = await _drain_until(live, len(stored_events), timeout=10.0)
            assert [m["id"] for m in got] == [e[0] for e in stored_events]  # nothing missing, nothing twice
            assert [(m["session_id"], m["seq"], m["type"]) for m in got] == [e[1:] for e in stored_events]
            third_session = (await client.get(f"/v1/jobs/{third}")).json()["session_id"]
            assert [m["type"] for m in got if m["session_id"] == third_session][-1] == "experience.created"
            assert sum(m["type"] == "reflection.done" for m in got) == 3
            stored = (await client.get(f"/v1/sessions/{session['id']}")).json()
            assert stored["status"] == "finished" and stored["step_count"] == len(steps)
        finally:
            worker.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                worker.wait(timeout=15)
            if worker.poll() is None:
                worker.kill()
            log.close()
