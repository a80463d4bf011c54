"""The HTTP robot and its client (httpx over aiohttp's connection handling) against a real loopback socket:
keep-alive, exact bodies, a dropped connection re-sent with the same step index, and a request log; then one
whole episode against the real app, as a test would drive it."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest

from app.sim.synthetic import SyntheticWorld
from bench.http_robot import Exchange, HttpRobot, http_client
from bench.processes import free_port
from tests.bench.benchkit import service


class FlakyStepServer:
    """A minimal HTTP/1.1 server: drops the connection on the requests whose numbers are in `drop`, answers
    the others with the step body it received echoed back."""

    def __init__(self, drop: set[int]) -> None:
        self.drop = drop
        self.bodies: list[bytes] = []
        self.connections = 0
        self.port = 0
        self._server: asyncio.Server | None = None

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        try:
            while True:
                head = await reader.readuntil(b"\r\n\r\n")
                length = 0
                for line in head.decode().split("\r\n"):
                    if line.lower().startswith("content-length:"):
                        length = int(line.split(":", 1)[1])
                body = await reader.readexactly(length)
                self.bodies.append(body)
                if len(self.bodies) in self.drop:
                    return  # close without answering
                sent = json.loads(body)
                answer = json.dumps(
                    {"step_index": sent["step_index"], "action": {"type": "stop"}, "done": True}
                ).encode()
                writer.write(
                    b"HTTP/1.1 200 OK\r\ncontent-type: application/json\r\ncontent-length: %d\r\n\r\n%s"
                    % (len(answer), answer)
                )
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            return
        finally:
            writer.close()

    async def __aenter__(self) -> FlakyStepServer:
        self._server = await asyncio.start_server(self._handle, "127.0.0.1", 0)
        self.port = self._server.sockets[0].getsockname()[1]
        return self

    async def __aexit__(self, *exc: object) -> None:
        assert self._server is not None
        self._server.close()
        await self._server.wait_closed()


@pytest.fixture
async def flaky() -> AsyncIterator[FlakyStepServer]:
    async with FlakyStepServer(drop={2}) as server:
        yield server


async def test_steps_reuse_the_connection_and_a_dropped_one_is_resent_with_the_same_index(
    flaky: FlakyStepServer,
) -> None:
    observation = b'{"viewpoint_id":"a","heading":0.0,"views":[],"candidates":[]}'
    seen: list[Exchange] = []
    async with http_client(f"http://127.0.0.1:{flaky.port}", api_key=None, concurrency=1) as client:
        robot = HttpRobot(client, SyntheticWorld(seed=0), on_exchange=seen.append)
        first = await robot.post_step("ses_1", 0, observation)
        second = await robot.post_step("ses_1", 1, observation)  # the server drops its first try
    assert first["step_index"] == 0 and second["step_index"] == 1
    assert robot.resends == 1
    assert [(e.kind, e.status) for e in seen] == [("step", 200), ("step", 0), ("step", 200)]
    assert seen[1].error is not None
    sent = [json.loads(b) for b in flaky.bodies]
    assert [s["step_index"] for s in sent] == [0, 1, 1]
    assert all(s["observation"] == json.loads(observation) for s in sent)
    assert flaky.connections == 2  # one kept alive for the first two requests, a new one after the drop


async def test_the_robot_plays_one_episode_against_the_real_app(tmp_path: Path, embedder: Any) -> None:
    """What a test needs from a robot: register, create, step until done, finish, wait for the job."""
    world = SyntheticWorld(seed=0)
    episode = world.episodes("synthetic:test")[0]
    async with service(tmp_path, embedder) as client:
        robot = HttpRobot(client, world)
        await robot.ensure_environment(episode.scan)
        session = await robot.create_session(
            {"instruction": episode.instruction, "environment_id": episode.scan}
        )
        walk = await robot.drive(str(session["id"]), episode, max_steps=15)
        finished = await robot.finish(str(session["id"]), {"reference_path": list(episode.path)})
        assert finished is not None and finished["reflection_job"]
        job = await robot.wait_job(str(finished["reflection_job"]["id"]), timeout_s=60.0)
    assert walk.done and walk.trajectory[0] == episode.start
    assert len(walk.steps) == len(walk.step_ms) and sorted(walk.decisions) == list(range(len(walk.steps)))
    assert len(walk.trajectory) == 1 + sum(s["action"]["type"] == "move" for s in walk.steps)
    assert job["status"] == "done"


def test_free_port_is_bindable() -> None:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", free_port()))
