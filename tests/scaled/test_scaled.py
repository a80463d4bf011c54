"""The scaled topology as processes: two API processes (uvicorn), one `sevln worker`, a `chroma run` server, a fresh
database on the local PostgreSQL and the local Redis (arq queue + event pub/sub)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import subprocess
import sys
import time
import uuid
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.sim.synthetic import SyntheticWorld
from bench.processes import chroma_executable, free_port
from tests.robot import drive, register
from tests.servers import ChromaServer, PostgresServer, postgres_server, unavailable

pytestmark = [pytest.mark.scaled, pytest.mark.slow]  # slow: processes, servers, seconds each
WORLD = SyntheticWorld(seed=5, houses=2)
REDIS_URL = "redis://127.0.0.1:6379/13"
START_TIMEOUT_S = 180.0


@dataclass
class Topology:
    api1: str
    api2: str
    env: dict[str, str]
    pg: PostgresServer
    database_url: str
    logs: Path
    apis: list[subprocess.Popen[bytes]]
    worker: subprocess.Popen[bytes] | None = None

    def start_worker(self) -> subprocess.Popen[bytes]:
        log = (self.logs / f"worker-{time.monotonic_ns()}.log").open("ab")
        self.worker = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "worker"], env=self.env, stdout=log, stderr=subprocess.STDOUT
        )
        return self.worker


def _requirements() -> tuple[PostgresServer, str]:
    import redis

    server, why = postgres_server(os.environ.get("SEVLN_TEST_DATABASE_URL"))
    if server is None:
        unavailable(why)
    if chroma_executable() is None:
        unavailable("the chroma CLI (from the chromadb package) is not installed")
    client = redis.Redis.from_url(REDIS_URL, socket_connect_timeout=2)
    try:
        client.ping()
        client.flushdb()
    except redis.exceptions.ConnectionError as exc:
        unavailable(f"Redis at 127.0.0.1:6379 is unreachable ({exc}); start redis-server")
    finally:
        client.close()
    return server, REDIS_URL


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def _wait_ready(url: str, proc: subprocess.Popen[bytes], log: Path) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"{url} exited with {proc.returncode}:\n{log.read_text()[-3000:]}")
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return
        time.sleep(0.3)
    raise AssertionError(f"{url} was not ready in {START_TIMEOUT_S:.0f} s:\n{log.read_text()[-3000:]}")


@pytest.fixture
def topology(tmp_path: Path) -> Iterator[Topology]:
    pg, redis_url = _requirements()
    db_name = f"sevln_scaled_{uuid.uuid4().hex[:10]}"
    database_url = pg.create_database(db_name)
    chroma = ChromaServer(tmp_path / "chroma").start()
    env = {k: v for k, v in os.environ.items() if not k.startswith("SEVLN_") or k == "SEVLN_DATA_DIR"}
    env.update(
        SEVLN_DATABASE_URL=database_url,
        SEVLN_CHROMA_URL=chroma.url,
        SEVLN_QUEUE_URL=redis_url,
        SEVLN_EVENTS_URL=redis_url,
        SEVLN_EMBEDDED_WORKER="false",
        SEVLN_VAR_DIR=str(tmp_path / "var"),
        SEVLN_JOB_LEASE_S="4",
        SEVLN_JOB_RETRY_BACKOFF_S="0.5",
        HF_HUB_OFFLINE="1",
        TOKENIZERS_PARALLELISM="false",
    )
    procs: list[subprocess.Popen[bytes]] = []
    urls: list[str] = []
    try:
        # The first API migrates the fresh database; the second starts once it is ready.
        for i in (1, 2):
            port = free_port()
            log_path = tmp_path / f"api{i}.log"
            with log_path.open("ab") as log:
                proc = subprocess.Popen(
                    [sys.executable, "-m", "uvicorn", "--factory", "app.main:create_app",
                     "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
                    env=env, stdout=log, stderr=subprocess.STDOUT,
                )  # fmt: skip
            procs.append(proc)
            urls.append(f"http://127.0.0.1:{port}")
            _wait_ready(urls[-1], proc, log_path)
        topo = Topology(urls[0], urls[1], env, pg, database_url, tmp_path, procs)
        topo.start_worker()
        yield topo
    finally:
        if "topo" in locals() and topo.worker is not None:
            _stop(topo.worker)
        for proc in procs:
            _stop(proc)
        chroma.stop()
        pg.drop_database(db_name)


@contextlib.asynccontextmanager
async def watch(url: str) -> AsyncIterator[list[dict[str, Any]]]:
    """Every message of the global stream `/v1/events` of the API at `url`, collected while the block runs."""
    import websockets

    seen: list[dict[str, Any]] = []
    ws = await websockets.connect(url.replace("http://", "ws://") + "/v1/events")

    async def pump() -> None:
        async for raw in ws:
            seen.append(json.loads(raw))

    task = asyncio.create_task(pump())
    try:
        yield seen
    finally:
        await ws.close()
        with contextlib.suppress(Exception):
            await task


async def _wait_job(api: httpx.AsyncClient, job_id: str, timeout: float = 90.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = (await api.get(f"/v1/jobs/{job_id}")).json()
        if job["status"] in ("done", "failed"):
            return job
        await asyncio.sleep(0.1)
    raise AssertionError(f"job {job_id} did not finish in {timeout:.0f} s")


def _stored_events(database_url: str, session_id: str) -> list[tuple[int, str]]:
    import psycopg
    from sqlalchemy.engine import make_url

    conninfo = make_url(database_url).set(drivername="postgresql").render_as_string(hide_password=False)
    with psycopg.connect(conninfo) as conn:
        rows = conn.execute(
            "SELECT seq, type FROM events WHERE session_id = %s ORDER BY seq", (session_id,)
        ).fetchall()
    return [(int(seq), str(type_)) for seq, type_ in rows]


async def test_two_apis_one_worker_shared_engines(topology: Topology) -> None:
    episodes = WORLD.episodes("synthetic:test")[:3]
    async with (
        httpx.AsyncClient(base_url=topology.api1, timeout=30) as api1,
        httpx.AsyncClient(base_url=topology.api2, timeout=30) as api2,
        watch(topology.api2) as seen,
    ):
        await asyncio.sleep(0.3)  # the stream is subscribed

        async def robot(index: int) -> tuple[str, str, str]:
            episode = episodes[index]
            await register(api1, WORLD, episode.scan)
            session, _, _ = await drive(api1, WORLD, episode, task=True)
            fin = await api1.post(f"/v1/sessions/{session['id']}/finish", json={})
            assert fin.status_code == 202, fin.text
            return session["id"], fin.json()["reflection_job"]["id"], episode.instruction

        runs = await asyncio.gather(*(robot(i) for i in range(len(episodes))))
        jobs = [await _wait_job(api2, job_id) for _, job_id, _ in runs]
        assert all(j["status"] == "done" and j["attempts"] == 1 for j in jobs), jobs
        await asyncio.sleep(1.0)  # the last events cross Redis

        assert topology.worker is not None
        for (sid, _, instruction), job in zip(runs, jobs, strict=True):
            (exp_id,) = job["result"]["experience_ids"]
            history = (await api2.get(f"/v1/experiences/{exp_id}/history")).json()
            assert (
                history[0]["actor"].startswith("worker:")
                and f":{topology.worker.pid}:" in history[0]["actor"]
            )
            live = [(m["seq"], m["type"]) for m in seen if m["session_id"] == sid]
            stored = _stored_events(topology.database_url, sid)
            assert live == stored, (sid, live, stored)  # API 2 saw every event of API 1 and the worker, once
            assert stored[-1][1] == "experience.created"
            hits = (await api2.post("/v1/experiences/search", json={"query": instruction, "k": 5})).json()
            assert exp_id in [h["experience"]["id"] for h in hits]


async def _watch_session(url: str, session_id: str, after_seq: int, seen: list[dict[str, Any]]) -> None:
    """Append the messages of one session stream to `seen` until the connection ends."""
    import websockets

    ws_url = url.replace("http://", "ws://") + f"/v1/sessions/{session_id}/events?after_seq={after_seq}"
    with contextlib.suppress(websockets.exceptions.ConnectionClosed, OSError):
        async with websockets.connect(ws_url) as ws:
            async for raw in ws:
                seen.append(json.loads(raw))


async def test_dashboard_reconnects_to_the_other_api_and_misses_nothing(topology: Topology) -> None:
    episode = WORLD.episodes("synthetic:test")[1]
    async with httpx.AsyncClient(base_url=topology.api1, timeout=30) as api1:
        await register(api1, WORLD, episode.scan)
        resp = await api1.post(
            "/v1/sessions", json={"instruction": episode.instruction, "environment_id": episode.scan}
        )
        sid = resp.json()["id"]
        seen: list[dict[str, Any]] = []
        stream = asyncio.create_task(_watch_session(topology.api2, sid, 0, seen))
        vp, heading = episode.start, episode.heading

        async def step(index: int) -> bool:
            nonlocal vp, heading
            obs = WORLD.observe(episode.scan, vp, heading).model_dump(mode="json")
            body = (
                await api1.post(f"/v1/sessions/{sid}/steps", json={"step_index": index, "observation": obs})
            ).json()
            if body["action"]["type"] == "move":
                nxt = body["action"]["viewpoint_id"]
                heading, vp = WORLD.heading_after_move(episode.scan, vp, nxt), nxt
            return bool(body["done"])

        done = await step(0)
        deadline = time.monotonic() + 10
        while len(seen) < 2 and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        assert [m["type"] for m in seen] == ["session.created", "step.decided"]

        topology.apis[1].kill()  # API 2 dies while the dashboard streams from it
        await asyncio.wait_for(stream, timeout=10)
        index = 1
        while not done and index < 100:  # the robot keeps going on API 1 meanwhile
            done = await step(index)
            index += 1
        fin = await api1.post(f"/v1/sessions/{sid}/finish", json={})
        assert fin.status_code == 202

        resumed: list[dict[str, Any]] = []
        stream = asyncio.create_task(_watch_session(topology.api1, sid, seen[-1]["seq"], resumed))
        job = await _wait_job(api1, fin.json()["reflection_job"]["id"])
        assert job["status"] == "done"
        stored = _stored_events(topology.database_url, sid)
        deadline = time.monotonic() + 10
        while len(seen) + len(resumed) < len(stored) and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        stream.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await stream
        assert [(m["seq"], m["type"]) for m in seen + resumed] == stored  # nothing missed, nothing twice


async def test_worker_killed_mid_job_completes_exactly_once_after_restart(topology: Topology) -> None:
    """SIGKILL of the worker process while it holds a job. The built-in reflection takes milliseconds, so the
    job is first leased in SQL exactly as the worker does before it runs (attempt 1, a lease that the dead
    worker never renews); a second, real kill lands at whatever moment the jobs of three more sessions are at."""
    from sqlalchemy.ext.asyncio import create_async_engine

    from app.db.engine import Database
    from app.services.jobs import repository as jobs_repo

    assert topology.worker is not None
    async with httpx.AsyncClient(base_url=topology.api1, timeout=30) as api1:
        episodes = WORLD.episodes("synthetic:test")[:4]
        for episode in episodes:
            await register(api1, WORLD, episode.scan)
        topology.worker.kill()
        topology.worker.wait(timeout=10)

        session, _, _ = await drive(api1, WORLD, episodes[0], task=True)
        fin = await api1.post(f"/v1/sessions/{session['id']}/finish", json={})
        held_sid, held_id = session["id"], fin.json()["reflection_job"]["id"]
        engine = create_async_engine(topology.database_url)
        try:
            async with Database(engine).begin() as db:
                held = await jobs_repo.lease_by_id(db, held_id, worker_id="killed-worker", lease_s=3.0)
                assert held[0] is not None and held[0].attempts == 1
        finally:
            await engine.dispose()

        topology.start_worker()
        runs = []
        for episode in episodes[1:]:
            session, _, _ = await drive(api1, WORLD, episode, task=True)
            fin = await api1.post(f"/v1/sessions/{session['id']}/finish", json={})
            runs.append((session["id"], fin.json()["reflection_job"]["id"]))
        await asyncio.sleep(0.05)
        topology.worker.kill()  # wherever its jobs are now
        topology.worker.wait(timeout=10)
        topology.start_worker()

        jobs = {job_id: await _wait_job(api1, job_id) for job_id in [held_id] + [j for _, j in runs]}
        assert all(j["status"] == "done" for j in jobs.values()), jobs
        assert jobs[held_id]["attempts"] == 2  # the killed worker's attempt, then the restarted worker's
        for sid, _ in [(held_sid, held_id), *runs]:
            stored = [t for _, t in _stored_events(topology.database_url, sid)]
            assert stored.count("reflection.done") == 1 and stored.count("experience.created") == 1
        for job in jobs.values():
            (exp_id,) = job["result"]["experience_ids"]
            history = (await api1.get(f"/v1/experiences/{exp_id}/history")).json()
            assert [h["action"] for h in history] == ["created"]
        listed = (await api1.get("/v1/experiences", params={"limit": 50})).json()["items"]
        assert sorted(e["id"] for e in listed) == sorted(
            j["result"]["experience_ids"][0] for j in jobs.values()
        )
