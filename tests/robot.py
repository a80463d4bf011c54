"""A robot that follows contract v1 in tests: the benchmark's HttpRobot over the test's client."""

from __future__ import annotations

from typing import Any

import httpx

from app.sim.world import Episode, NavigationWorld
from bench.http_robot import CONTRACT_MAX_STEPS, HttpRobot


async def register(client: httpx.AsyncClient, world: NavigationWorld, scan: str) -> None:
    """PUT the scan's navigation graph."""
    await HttpRobot(client, world).ensure_environment(scan)


async def drive(
    client: httpx.AsyncClient,
    world: NavigationWorld,
    episode: Episode,
    config: dict[str, Any] | None = None,
    *,
    task: bool = False,
) -> tuple[dict[str, Any], list[dict[str, Any]], list[str]]:
    """Create a session, step until done; returns (session, step responses, trajectory walked). With `task`
    the episode is registered as a server-held task first (an admin key) and the session names it, so its
    finish is scored by the server (send `{}`) and its experience is `server_scored`."""
    robot = HttpRobot(client, world)
    body: dict[str, Any] = {"external_id": episode.id}
    if task:
        body["task_id"] = await robot.ensure_task(episode)
    else:
        body |= {"instruction": episode.instruction, "environment_id": episode.scan}
    if config is not None:
        body["config"] = config
    session = await robot.create_session(body)
    max_steps = int((config or {}).get("max_steps", CONTRACT_MAX_STEPS))
    walk = await robot.drive(session["id"], episode, max_steps=max_steps)
    return session, walk.steps, walk.trajectory
