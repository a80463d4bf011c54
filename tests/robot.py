"""A robot that follows contract v1: drives one episode of a world over HTTP."""

from __future__ import annotations

from typing import Any

import httpx

from app.sim.world import Episode, NavigationWorld


async def register(client: httpx.AsyncClient, world: NavigationWorld, scan: str) -> None:
    resp = await client.put(f"/v1/environments/{scan}", json=world.environment_wire(scan))
    assert resp.status_code in (200, 201), resp.text


async def drive(
    client: httpx.AsyncClient, world: NavigationWorld, episode: Episode, config: dict[str, Any] | None = None
) -> tuple[dict[str, Any], list[dict[str, Any]], list[str]]:
    """Create a session, step until done; returns (session, step responses, trajectory walked)."""
    body: dict[str, Any] = {
        "instruction": episode.instruction,
        "environment_id": episode.scan,
        "external_id": episode.id,
    }
    if config is not None:
        body["config"] = config
    resp = await client.post("/v1/sessions", json=body)
    assert resp.status_code == 201, resp.text
    session = resp.json()
    vp, heading = episode.start, episode.heading
    trajectory = [vp]
    steps: list[dict[str, Any]] = []
    for index in range(100):
        obs = world.observe(episode.scan, vp, heading).model_dump(mode="json")
        resp = await client.post(
            f"/v1/sessions/{session['id']}/steps", json={"step_index": index, "observation": obs}
        )
        assert resp.status_code == 200, resp.text
        step = resp.json()
        steps.append(step)
        if step["action"]["type"] == "move":
            nxt = step["action"]["viewpoint_id"]
            heading = world.heading_after_move(episode.scan, vp, nxt)
            vp = nxt
            trajectory.append(vp)
        if step["done"]:
            break
    return session, steps, trajectory
