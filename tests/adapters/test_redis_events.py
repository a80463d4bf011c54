"""Events across processes (SEVLN_EVENTS_URL): two apps sharing SQL; what one writes, the other's subscribers see
live, each event once, in order. Redis only rings a doorbell; the events come from SQL. Needs the local Redis
(and redis-server for the restart test)."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import select

from app.db.models import EventRow
from app.services.events.bus import Subscription
from app.sim.synthetic import SyntheticWorld
from tests.robot import drive, register
from tests.scaled.redis_server import RedisServer, require_redis_server
from tests.servers import unavailable
from tests.service import AppFactory, resources_of, running, wait_job

WORLD = SyntheticWorld(seed=5, houses=2)
REDIS_URL = "redis://127.0.0.1:6379/12"


@pytest.fixture
def redis_url() -> str:
    import redis

    client = redis.Redis.from_url(REDIS_URL, socket_connect_timeout=2)
    try:
        client.ping()
    except redis.exceptions.ConnectionError as exc:
        unavailable(f"Redis at 127.0.0.1:6379 is unreachable ({exc}); start redis-server")
    finally:
        client.close()
    return REDIS_URL


async def _collect(
    sub: Subscription, session_id: str, until: str, timeout: float = 20.0
) -> list[dict[str, Any]]:
    """Messages of `session_id` from `sub` up to and including the first of type `until`."""
    got: list[dict[str, Any]] = []
    async with asyncio.timeout(timeout):
        while True:
            message = await sub.queue.get()
            assert message is not None, "the subscription ended"
            if message["session_id"] != session_id:
                continue  # another test's process on the same Redis
            got.append(message)
            if message["type"] == until:
                return got


async def test_a_subscriber_on_one_process_sees_every_event_of_another(
    app_factory: AppFactory, redis_url: str
) -> None:
    robot_app = app_factory(events_url=redis_url)  # steps, finish and the embedded worker's reflection
    viewer_app = app_factory(events_url=redis_url, embedded_worker=False)
    async with running(robot_app) as robot, running(viewer_app) as viewer:
        remote = resources_of(viewer).bus.subscribe(None)
        local = resources_of(robot).bus.subscribe(None)
        episode = WORLD.episodes("synthetic:test")[0]
        await register(robot, WORLD, episode.scan)
        session, steps, _ = await drive(robot, WORLD, episode)
        sid = session["id"]
        fin = await robot.post(f"/v1/sessions/{sid}/finish", json={"reference_path": episode.path})
        await wait_job(robot, fin.json()["reflection_job"]["id"])

        seen_remote = await _collect(remote, sid, "reflection.done")
        seen_local = await _collect(local, sid, "reflection.done")
        async with resources_of(viewer).db() as db:
            rows = (
                (await db.execute(select(EventRow).where(EventRow.session_id == sid).order_by(EventRow.seq)))
                .scalars()
                .all()
            )
        stored = [(r.seq, r.type) for r in rows if r.type != "experience.created"]
        assert [(m["seq"], m["type"]) for m in seen_remote] == stored  # every event once, in order
        assert [(m["seq"], m["type"]) for m in seen_local] == stored  # own events come back once, not twice
        assert sum(m["type"] == "step.decided" for m in seen_remote) == len(steps)


async def test_without_the_doorbell_the_other_process_still_gets_every_event_from_sql(
    app_factory: AppFactory, redis_url: str
) -> None:
    """Redis is only the doorbell: with the robot's process never ringing, the viewer's tail reads the log on
    its tick and its subscribers still see every event once, in order (within about a second)."""
    robot_app = app_factory(events_url=redis_url)
    viewer_app = app_factory(events_url=redis_url, embedded_worker=False)
    async with running(robot_app) as robot, running(viewer_app) as viewer:
        resources_of(robot).events.fanout.ring = lambda _last_id: None  # a doorbell that never rings
        remote = resources_of(viewer).bus.subscribe(None)
        episode = WORLD.episodes("synthetic:test")[1]
        await register(robot, WORLD, episode.scan)
        session, steps, _ = await drive(robot, WORLD, episode)
        sid = session["id"]
        fin = await robot.post(f"/v1/sessions/{sid}/finish", json={"reference_path": episode.path})
        await wait_job(robot, fin.json()["reflection_job"]["id"])
        seen = await _collect(remote, sid, "reflection.done", timeout=10.0)
        async with resources_of(viewer).db() as db:
            rows = (
                (await db.execute(select(EventRow).where(EventRow.session_id == sid).order_by(EventRow.seq)))
                .scalars()
                .all()
            )
        assert [(m["id"], m["seq"]) for m in seen] == [
            (r.id, r.seq) for r in rows if r.type != "experience.created"
        ]


async def test_doorbell_rings_coalesce_and_survive_a_redis_restart(tmp_path: Path) -> None:
    """Rings sent while Redis is down are sent once it is back (only the newest id: they coalesce), and the
    listener re-subscribes by itself and reports it (None: read the log, whatever was missed)."""
    from app.adapters.redis_events import RedisEventFanout, parse_ring

    assert parse_ring(b"42") == 42 and parse_ring('{"id": 7, "seq": 1}') == 7 and parse_ring("?") is None
    require_redis_server()
    server = RedisServer(tmp_path / "redis").start()
    heard: list[int | None] = []
    listener = RedisEventFanout(server.url, heard.append, channel="sevln:test-doorbell")
    ringer = RedisEventFanout(server.url, None, channel="sevln:test-doorbell")
    try:
        await listener.start()
        await ringer.start()
        assert heard == [None]  # the first subscription
        ringer.ring(5)
        await _eventually(lambda: 5 in heard)
        server.stop()
        for last_id in (6, 9, 8):
            ringer.ring(last_id)
        await asyncio.sleep(0.5)
        assert ringer.failed >= 1 and 9 not in heard
        server.start()  # same port, a new (empty) server
        await _eventually(lambda: listener.subscriptions == 2 and ringer.rung == 2, timeout=10.0)
        assert heard[:2] == [None, 5] and None in heard[2:]  # re-subscribed: told to read the log
        assert ringer._pending is None  # the three rings went out as one (the newest id, 9) ...
        assert all(h is None or h == 9 for h in heard[2:])  # ... heard, or missed while re-subscribing
        ringer.ring(10)
        await _eventually(lambda: 10 in heard)
    finally:
        await ringer.close()
        await listener.close()
        server.stop()


async def _eventually(check: Any, timeout: float = 5.0) -> None:
    async with asyncio.timeout(timeout):
        while not check():
            await asyncio.sleep(0.02)
