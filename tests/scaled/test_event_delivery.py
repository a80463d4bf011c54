"""Events are never lost: the scaled topology (two API processes, `sevln worker`, PostgreSQL, `chroma run`) on a
Redis server this test owns, which it kills and restarts five times while ten robots drive episodes. Every stream
— each session's stream, the all-sessions stream of each API, and an all-sessions stream that reconnects with
`after_id` after every restart — ends up with exactly the events in SQL: none missing, none twice, in order."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import statistics
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.sim.synthetic import SyntheticWorld
from bench.http_robot import CONTRACT_MAX_STEPS, HttpRobot
from bench.processes import chroma_executable, free_port, uvicorn_command
from tests.robot import register
from tests.scaled.redis_server import RedisServer, require_redis_server
from tests.servers import ChromaServer, postgres_server, unavailable

pytestmark = [pytest.mark.scaled, pytest.mark.slow]  # slow: processes, servers, seconds each
WORLD = SyntheticWorld(seed=23, houses=3)
ROBOTS = 10
RESTARTS = 5
DOWN_S = 1.5  # Redis away this long each time
UP_S = 3.0  # and back this long before the next kill
START_TIMEOUT_S = 240.0


@dataclass
class Stack:
    apis: list[str]
    procs: list[subprocess.Popen[bytes]]
    redis: RedisServer
    database_url: str
    logs: Path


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


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[Stack]:
    pg, why = postgres_server(os.environ.get("SEVLN_TEST_DATABASE_URL"))
    if pg is None:
        unavailable(why)
    if chroma_executable() is None:
        unavailable("the chroma CLI (from the chromadb package) is not installed")
    require_redis_server()
    redis = RedisServer(tmp_path / "redis").start()
    db_name = f"sevln_events_{uuid.uuid4().hex[:10]}"
    database_url = pg.create_database(db_name)
    chroma = ChromaServer(tmp_path / "chroma").start()
    env = {k: v for k, v in os.environ.items() if not k.startswith("SEVLN_") or k == "SEVLN_DATA_DIR"}
    env.update(
        SEVLN_DATABASE_URL=database_url,
        SEVLN_CHROMA_URL=chroma.url,
        SEVLN_QUEUE_URL=redis.url,
        SEVLN_EVENTS_URL=redis.url,
        SEVLN_EMBEDDED_WORKER="false",
        SEVLN_VAR_DIR=str(tmp_path / "var"),
        SEVLN_JOB_LEASE_S="4",
        SEVLN_JOB_RETRY_BACKOFF_S="0.5",
        SEVLN_EMBEDDER_PROCESSES="0",
        SEVLN_WS_QUEUE_SIZE="2048",
        # One test client on loopback is ten robots and a dashboard per session (hundreds of streams) polling
        # their jobs: in open mode they are all one client address, which the per-caller limits would throttle.
        SEVLN_RATE_LIMIT="off",
        SEVLN_WS_MAX_PER_KEY="10000",
        HF_HUB_OFFLINE="1",
        TOKENIZERS_PARALLELISM="false",
        OMP_NUM_THREADS="1",
    )
    procs: list[subprocess.Popen[bytes]] = []
    urls: list[str] = []
    try:
        for i in (1, 2):  # the first API migrates the fresh database; the second starts once it is ready
            port = free_port()
            log_path = tmp_path / f"api{i}.log"
            with log_path.open("ab") as log:
                procs.append(
                    subprocess.Popen(uvicorn_command(port), env=env, stdout=log, stderr=subprocess.STDOUT)
                )
            urls.append(f"http://127.0.0.1:{port}")
            _wait_ready(urls[-1], procs[-1], log_path)
        with (tmp_path / "worker.log").open("ab") as log:
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-m", "app.cli", "worker"], env=env, stdout=log, stderr=subprocess.STDOUT
                )
            )
        yield Stack(urls, procs, redis, database_url, tmp_path)
    finally:
        for proc in reversed(procs):
            _stop(proc)
        chroma.stop()
        redis.stop()
        pg.drop_database(db_name)


def _assert_alive(stack: Stack) -> None:
    """Every process outlives the Redis restarts; one that did not is named, with the end of its log."""
    names = ["api1", "api2", "worker"]
    for name, proc in zip(names, stack.procs, strict=True):
        if proc.poll() is not None:
            log = (stack.logs / f"{name}.log").read_text(errors="replace")[-4000:]
            raise AssertionError(f"{name} exited with {proc.returncode} under the Redis restarts:\n{log}")


def _stored(database_url: str) -> list[tuple[int, str, int, str, datetime]]:
    """(id, session_id, seq, type, ts) of every stored event, in id order."""
    import psycopg
    from sqlalchemy.engine import make_url

    conninfo = make_url(database_url).set(drivername="postgresql").render_as_string(hide_password=False)
    with psycopg.connect(conninfo) as conn:
        rows = conn.execute("SELECT id, session_id, seq, type, ts FROM events ORDER BY id").fetchall()
    return [(int(i), str(s), int(q), str(t), ts) for i, s, q, t, ts in rows]


@dataclass
class Stream:
    """One WebSocket stream's messages (with the time each arrived) and how often it (re)connected."""

    name: str
    messages: list[dict[str, Any]] = field(default_factory=list)
    arrived: list[float] = field(default_factory=list)
    connects: int = 0

    @property
    def ids(self) -> list[int]:
        return [m["id"] for m in self.messages]


class Reconnects:
    """Reconnections asked of a follower, each taken once: a restart that comes while the follower is still
    closing or reopening (a loaded machine takes seconds) makes it reconnect once more, never folds into the
    last one."""

    def __init__(self) -> None:
        self.asked = 0
        self.taken = 0
        self.pending = asyncio.Event()

    def ask(self) -> None:
        self.asked += 1
        self.pending.set()

    def take(self) -> None:
        self.taken += 1
        if self.taken == self.asked:
            self.pending.clear()


async def _follow(
    base: str,
    stream: Stream,
    stop: asyncio.Event,
    reconnect: Reconnects | None = None,
    *,
    session: bool = False,
) -> None:
    """Read a stream into `stream` until `stop`; when `reconnect` is set (or the server closes it), come back
    with `after_seq` (a session) / `after_id` (all sessions) of the last message, as a dashboard does."""
    import websockets
    from websockets.exceptions import ConnectionClosed

    while not stop.is_set():
        last = stream.messages[-1] if stream.messages else None
        if session:
            query = f"?after_seq={last['seq'] if last else 0}"
        else:
            query = f"?after_id={last['id']}" if last else ""
        stream.connects += 1
        with contextlib.suppress(ConnectionClosed):
            async with websockets.connect(base + query, max_size=None) as ws:
                waits = [asyncio.ensure_future(stop.wait())]
                if reconnect is not None:
                    waits.append(asyncio.ensure_future(reconnect.pending.wait()))
                try:
                    while True:
                        recv = asyncio.ensure_future(ws.recv())
                        done, _ = await asyncio.wait([recv, *waits], return_when=asyncio.FIRST_COMPLETED)
                        if recv not in done:
                            if reconnect is not None and reconnect.pending.is_set():
                                reconnect.take()
                            recv.cancel()
                            with contextlib.suppress(BaseException):
                                await recv
                            break
                        stream.messages.append(json.loads(recv.result()))
                        stream.arrived.append(time.time())
                finally:
                    for w in waits:
                        w.cancel()


async def test_five_redis_restarts_under_ten_robots_lose_and_repeat_no_event(stack: Stack) -> None:
    api_ws = [u.replace("http://", "ws://") for u in stack.apis]
    stop = asyncio.Event()
    reconnect = Reconnects()
    globals_ = [Stream("all@api1"), Stream("all@api2"), Stream("all@api2, reconnecting")]
    followers = [
        asyncio.create_task(_follow(f"{api_ws[0]}/v1/events", globals_[0], stop)),
        asyncio.create_task(_follow(f"{api_ws[1]}/v1/events", globals_[1], stop)),
        asyncio.create_task(_follow(f"{api_ws[1]}/v1/events", globals_[2], stop, reconnect)),
    ]
    sessions: dict[str, Stream] = {}
    origin: dict[str, int] = {}  # session id → the API its robot drives
    jobs: list[str] = []
    chaos_done = asyncio.Event()
    outages: list[tuple[float, float]] = []
    episodes = WORLD.episodes("synthetic:test")
    clients = [httpx.AsyncClient(base_url=u, timeout=60) for u in stack.apis]
    try:
        for episode in episodes:
            await register(clients[0], WORLD, episode.scan)
        await asyncio.sleep(0.5)  # the all-sessions streams are live

        async def robot(index: int) -> None:
            api, other = index % 2, 1 - index % 2
            n = index
            while not chaos_done.is_set():
                episode = episodes[n % len(episodes)]
                n += ROBOTS
                driver = HttpRobot(clients[api], WORLD)
                session = await driver.create_session(
                    {
                        "instruction": episode.instruction,
                        "environment_id": episode.scan,
                        "external_id": episode.id,
                    }
                )
                sid = session["id"]
                origin[sid] = api
                # a dashboard follows the session live on the other API, from its first event
                sessions[sid] = Stream(f"session {sid}@api{other + 1}")
                url = f"{api_ws[other]}/v1/sessions/{sid}/events"
                followers.append(asyncio.create_task(_follow(url, sessions[sid], stop, session=True)))
                await driver.drive(sid, episode, max_steps=CONTRACT_MAX_STEPS)
                fin = await clients[api].post(
                    f"/v1/sessions/{sid}/finish", json={"reference_path": episode.path}
                )
                assert fin.status_code == 202, fin.text
                jobs.append(fin.json()["reflection_job"]["id"])

        async def chaos() -> None:
            await asyncio.sleep(3.0)
            for _ in range(RESTARTS):
                down = time.time()
                stack.redis.stop()
                await asyncio.sleep(DOWN_S)
                await asyncio.to_thread(stack.redis.start)
                outages.append((down, time.time()))
                reconnect.ask()  # the reconnecting dashboard drops and resumes with after_id
                await asyncio.sleep(UP_S)
            chaos_done.set()

        await asyncio.gather(chaos(), *(robot(i) for i in range(ROBOTS)))
        _assert_alive(stack)

        # Every reflection ends (the worker's events come from its process through the log).
        deadline = time.monotonic() + 240
        pending = set(jobs)
        while pending and time.monotonic() < deadline:
            for job_id in list(pending):
                job = (await clients[0].get(f"/v1/jobs/{job_id}")).json()
                if job["status"] in ("done", "failed"):
                    assert job["status"] == "done", job
                    pending.discard(job_id)
            await asyncio.sleep(0.5)
        assert not pending, f"{len(pending)} reflection jobs did not finish"

        # Every stream converges on SQL.
        stored = _stored(stack.database_url)
        by_session: dict[str, list[tuple[int, int, str]]] = {}
        for event_id, sid, seq, type_, _ in stored:
            by_session.setdefault(sid, []).append((event_id, seq, type_))
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (
            any(len(s.messages) < len(stored) for s in globals_)
            or any(len(s.messages) < len(by_session[sid]) for sid, s in sessions.items())
            or reconnect.taken < reconnect.asked
        ):
            await asyncio.sleep(0.2)
        await asyncio.sleep(1.5)  # long enough for a duplicate to show
        stop.set()
        ended = await asyncio.gather(*followers, return_exceptions=True)
        assert [e for e in ended if isinstance(e, BaseException)] == []  # every stream ran to the end

        all_ids = [e[0] for e in stored]
        for stream in globals_:
            assert stream.ids == all_ids, (
                f"{stream.name}: missing {sorted(set(all_ids) - set(stream.ids))[:20]}, "
                f"repeated {len(stream.ids) - len(set(stream.ids))}"
            )
        assert (reconnect.asked, reconnect.taken) == (RESTARTS, RESTARTS)
        assert [s.connects for s in globals_] == [1, 1, RESTARTS + 1]  # only the reconnecting one came back
        assert all(s.connects == 1 for s in sessions.values())
        assert len(sessions) == len(jobs) >= ROBOTS
        for sid, stream in sessions.items():
            got = [(m["id"], m["seq"], m["type"]) for m in stream.messages]
            assert got == by_session[sid], (stream.name, got, by_session[sid])
            assert got[-1][2] in ("reflection.done", "experience.created")

        # The outages were real: events were committed while Redis was away, and they reached the streams.
        during = [e for e in stored if any(a <= e[4].timestamp() <= b for a, b in outages)]
        assert len(during) >= 10, f"only {len(during)} events were written during the outages"
        _report(stored, globals_[0], outages, origin, stack.logs)
        for i, client in enumerate(clients):  # how each tail got there (printed with -s)
            metrics = (await client.get("/metrics")).text.splitlines()
            print(f"api{i + 1}:", [m for m in metrics if m.startswith("sevln_event_log_")])
    finally:
        stop.set()
        for task in followers:
            task.cancel()
        await asyncio.gather(*followers, return_exceptions=True)
        for client in clients:
            await client.aclose()


def _report(
    stored: list[tuple[int, str, int, str, datetime]],
    stream: Stream,
    outages: list[tuple[float, float]],
    origin: dict[str, int],
    out: Path,
) -> None:
    """Delivery latency (arrival on the stream − the event's ts, taken just before its commit) on API 1's
    all-sessions stream: for events committed by API 1 itself (handed to its bus after commit), by API 2 or
    the worker (doorbell + read of the log), while Redis was down (the tick), and in the 3 s after Redis came
    back (the doorbell re-subscribing). Printed with -s and written to delivery.json."""
    ts = {e[0]: e[4].timestamp() for e in stored}
    groups: dict[str, list[float]] = {}
    for message, arrived in zip(stream.messages, stream.arrived, strict=True):
        at = ts[message["id"]]
        latency_ms = (arrived - at) * 1000
        if any(a <= at <= b for a, b in outages):
            group = "redis down (tick)"
        elif any(b < at <= b + 3.0 for _, b in outages):
            group = "3 s after redis came back"
        elif message["type"].startswith(("reflection.", "experience.")):
            group = "steady: the worker's events"
        elif origin.get(message["session_id"]) == 0:
            group = "steady: API 1's own events"
        else:
            group = "steady: API 2's events"
        groups.setdefault(group, []).append(latency_ms)

    def summary(values: list[float]) -> dict[str, float]:
        ordered = sorted(values)
        return {
            "n": len(values),
            "p50_ms": round(statistics.median(ordered), 1),
            "p90_ms": round(ordered[int(len(ordered) * 0.9)], 1),
            "p99_ms": round(ordered[min(len(ordered) - 1, int(len(ordered) * 0.99))], 1),
            "max_ms": round(ordered[-1], 1),
        }

    report = {"events": len(stored), **{name: summary(values) for name, values in sorted(groups.items())}}
    (out / "delivery.json").write_text(json.dumps(report, indent=2))
    print(f"\nevent delivery on {stream.name}: {json.dumps(report, indent=1)}")
