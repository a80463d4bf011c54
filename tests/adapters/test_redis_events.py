"""Event fan-out over Redis pub/sub (SEVLN_EVENTS_URL): two apps sharing SQL; what one writes, the other's
subscribers see live, each event once, in seq order. Needs the local Redis."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest
from sqlalchemy import select

from app.db.models import EventRow
from app.services.events.bus import Subscription
from app.sim.synthetic import SyntheticWorld
from tests.robot import drive, register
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
        pytest.skip(f"Redis at 127.0.0.1:6379 is unreachable ({exc}); start redis-server")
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
