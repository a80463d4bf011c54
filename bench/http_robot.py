"""The HTTP robot: drives text-world episodes against a service that speaks contract v1 (docs/contract.md).

Per episode: PUT /v1/environments/{scan} (once per scan and robot), PUT /v1/tasks/{id} where the episode is
scored (once per episode and robot; an admin key), POST /v1/sessions naming the task, POST
/v1/sessions/{id}/steps with the world's observation until `done`, moving as told (and where the stopping step
asks, `walk_on`, POST /v1/sessions/{id}/walk-on place by place), POST /v1/sessions/{id}/finish, and GET
/v1/jobs/{id} (a long poll) until the reflection job is done. Requests that are safe to repeat (the environment
PUT, steps with the same step_index, walk-on places, finish) are re-sent after a transport error or 502/503/504;
session creation is not (a second POST would open a second session).

The one HTTP episode runner of the benchmark: the harness's HttpBackend, the load driver and the overhead figure
all play through it, and a test can drive a service with it directly.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import quote

import httpx
from httpx_aiohttp import AiohttpTransport

from app.sim.world import Episode, NavigationWorld

STEP_RETRIES = 3
LONG_POLL_S = 10.0  # GET /v1/jobs/{id}?wait_s: how long one request may wait on the server
RETRY_STATUS = frozenset({502, 503, 504})
OBSERVATION_CACHE = 20_000
CONTRACT_MAX_STEPS = 100  # the most steps a session config may allow (contract v1)
_JSON = {"content-type": "application/json"}


class RobotError(RuntimeError):
    """The service answered something the contract does not allow, or could not be reached."""


def expect(resp: httpx.Response, *statuses: int) -> dict[str, Any]:
    """The JSON body of a response with one of the expected statuses (a list becomes {"items": [...]})."""
    if resp.status_code not in statuses:
        raise RobotError(
            f"{resp.request.method} {resp.request.url.path} answered {resp.status_code}: {resp.text[:500]}"
        )
    if resp.status_code == 204 or not resp.content:
        return {}
    data = resp.json()
    return data if isinstance(data, dict) else {"items": data}


def elapsed_ms(since: float) -> float:
    """Milliseconds since a time.perf_counter() reading."""
    return (time.perf_counter() - since) * 1000.0


def http_client(base_url: str, *, api_key: str | None, concurrency: int) -> httpx.AsyncClient:
    """The robots' client: httpx's API over aiohttp's connection handling, which costs about half as much CPU
    per request on loopback as httpcore's (0.28 vs 0.55 ms per GET here); the harness is the robot, so its
    client's cost is part of every HTTP episode it times."""
    headers = {"Authorization": f"Bearer {api_key}"} if api_key else None
    limits = httpx.Limits(
        max_connections=max(concurrency * 2, 10), max_keepalive_connections=max(concurrency, 10)
    )
    return httpx.AsyncClient(
        base_url=base_url,
        headers=headers,
        timeout=httpx.Timeout(300.0),
        transport=AiohttpTransport(limits=limits),
    )


@dataclass(frozen=True)
class RetryPolicy:
    """How a repeatable request is re-sent: up to `resends` times, waiting first_delay_s · 2^(n−1) (at most
    max_delay_s) before re-send n."""

    resends: int = STEP_RETRIES
    first_delay_s: float = 0.05
    max_delay_s: float = math.inf

    def delay_s(self, resend: int) -> float:
        return min(self.max_delay_s, self.first_delay_s * 2 ** (resend - 1))


@dataclass(frozen=True)
class Exchange:
    """One request as the robot saw it: its kind, status (0: no response), latency and error text."""

    kind: str
    status: int
    ms: float
    started: float  # time.perf_counter() when it was sent
    error: str | None = None


@dataclass
class Walk:
    """What one session's steps did, filled in step by step (so a failure part-way keeps what happened)."""

    trajectory: list[str] = field(default_factory=list)
    steps: list[dict[str, Any]] = field(default_factory=list)  # the step responses, in order
    step_ms: list[float] = field(default_factory=list)  # what the robot waited for each (re-sends included)
    stopped: bool = False
    done: bool = False
    walked_on: list[str] = field(default_factory=list)  # places walked to past the stop, when asked to

    @property
    def decisions(self) -> dict[int, dict[str, Any]]:
        """step_index → the action the service decided."""
        return {i: step["action"] for i, step in enumerate(self.steps)}


class ObservationEncoder:
    """A world's observations as contract JSON bytes, encoded once per (scan, viewpoint, heading)."""

    def __init__(self, world: NavigationWorld, size: int = OBSERVATION_CACHE) -> None:
        self.world = world
        self.size = size
        self._items: dict[tuple[str, str, float], bytes] = {}

    def encode(self, scan: str, viewpoint_id: str, heading: float) -> bytes:
        key = (scan, viewpoint_id, heading)
        data = self._items.get(key)
        if data is None:
            obs = self.world.observe(scan, viewpoint_id, heading).model_dump(mode="json")
            data = json.dumps(obs, separators=(",", ":")).encode()
            if len(self._items) >= self.size:
                self._items.pop(next(iter(self._items)))
            self._items[key] = data
        return data


class HttpRobot:
    """A contract-v1 robot over one httpx client and one world.

    `on_exchange` hears of every request (the load driver records them); `resends` counts re-sent requests.
    """

    def __init__(
        self,
        client: httpx.AsyncClient,
        world: NavigationWorld,
        *,
        retry: RetryPolicy | None = None,
        observations: ObservationEncoder | None = None,
        on_exchange: Callable[[Exchange], None] | None = None,
    ) -> None:
        self.client = client
        self.world = world
        self.retry = retry or RetryPolicy()
        self.observations = observations or ObservationEncoder(world)
        self.on_exchange = on_exchange
        self.resends = 0
        self._environment_locks: dict[str, asyncio.Lock] = {}
        self._environments: set[str] = set()
        self._tasks: set[str] = set()

    # -- requests -----------------------------------------------------------------------------------------
    async def send(self, kind: str, method: str, url: str, **kwargs: Any) -> httpx.Response:
        """One request; a transport error is reported to on_exchange, then raised."""
        started = time.perf_counter()
        try:
            resp = await self.client.request(method, url, **kwargs)
        except httpx.TransportError as exc:
            if self.on_exchange is not None:
                failure = f"{type(exc).__name__}: {exc}"
                self.on_exchange(Exchange(kind, 0, elapsed_ms(started), started, failure))
            raise
        if self.on_exchange is not None:
            text = None if resp.status_code < 400 else resp.text[:300]
            self.on_exchange(Exchange(kind, resp.status_code, elapsed_ms(started), started, text))
        return resp

    async def send_repeatable(
        self, kind: str, method: str, url: str, **kwargs: Any
    ) -> tuple[httpx.Response, bool]:
        """A request that is safe to repeat, re-sent after a transport error or 502/503/504; returns the
        response and whether an earlier attempt went unanswered (so it may have taken effect)."""
        last = "no attempt"
        for attempt in range(self.retry.resends + 1):
            if attempt:
                self.resends += 1
                await asyncio.sleep(self.retry.delay_s(attempt))
            try:
                resp = await self.send(kind, method, url, **kwargs)
            except httpx.TransportError as exc:
                last = f"{type(exc).__name__}: {exc}"
                continue
            if resp.status_code in RETRY_STATUS:
                last = f"{resp.status_code}: {resp.text[:200]}"
                continue
            return resp, attempt > 0
        raise RobotError(f"{method} {url} failed {self.retry.resends + 1} times; last: {last}")

    # -- the contract's calls -----------------------------------------------------------------------------
    async def indexed_count(self) -> int | None:
        """Experiences in the server's vector index (GET /readyz `checks.experiences_indexed`), if reported."""
        resp = await self.send("ready", "GET", "/readyz")
        if resp.status_code != 200:
            raise RobotError(f"the server is not ready: {resp.text[:500]}")
        value = resp.json().get("checks", {}).get("experiences_indexed")
        return int(value) if isinstance(value, int) else None

    async def ensure_environment(self, scan: str) -> None:
        """PUT the scan's navigation graph once (concurrent episodes on this robot share the one upload)."""
        if scan in self._environments:
            return
        async with self._environment_locks.setdefault(scan, asyncio.Lock()):
            if scan in self._environments:
                return
            body = self.world.environment_wire(scan)
            resp, _ = await self.send_repeatable("environment", "PUT", f"/v1/environments/{scan}", json=body)
            expect(resp, 200, 201)
            self._environments.add(scan)

    async def ensure_task(self, episode: Episode) -> str:
        """PUT the episode as a server-held task (needs an admin key; its environment registered first) and
        return its id: a session that names it is scored by the server against the episode's reference path,
        the only outcome the default `verified` admission lets land active."""
        task_id = f"{episode.dataset}:{episode.id}"
        if task_id in self._tasks:
            return task_id
        await self.ensure_environment(episode.scan)
        body = {
            "instruction": episode.instruction,
            "environment_id": episode.scan,
            "reference_path": list(episode.path),
        }
        url = f"/v1/tasks/{quote(task_id, safe=':')}"
        resp, _ = await self.send_repeatable("task", "PUT", url, json=body)
        expect(resp, 200, 201)
        self._tasks.add(task_id)
        return task_id

    async def create_session(self, body: dict[str, Any]) -> dict[str, Any]:
        """POST /v1/sessions, once: a second POST would open a second session."""
        try:
            resp = await self.send("create", "POST", "/v1/sessions", json=body)
        except httpx.TransportError as exc:
            raise RobotError(f"POST /v1/sessions: {type(exc).__name__}: {exc}") from exc
        return expect(resp, 201)

    async def post_step(self, session_id: str, index: int, observation: bytes) -> dict[str, Any]:
        """POST one step (observation: contract JSON bytes); re-sent with the same index when unanswered."""
        body = b'{"step_index":%d,"observation":%s}' % (index, observation)
        url = f"/v1/sessions/{session_id}/steps"
        resp, _ = await self.send_repeatable("step", "POST", url, content=body, headers=_JSON)
        step = expect(resp, 200)
        if step.get("step_index") != index:
            raise RobotError(f"step {index} of {session_id} came back as step_index {step.get('step_index')}")
        return step

    async def drive(
        self,
        session_id: str,
        episode: Episode,
        *,
        max_steps: int,
        walk: Walk | None = None,
        pace_s: float = 0.0,
    ) -> Walk:
        """Step the session from the episode's start until `done`, moving as told (at most max_steps + 1
        steps: the last one stops); fills `walk` as it goes and returns it. `pace_s`: seconds between an
        answer and the next step (the robot moving), 0 for as fast as the server answers."""
        walk = Walk() if walk is None else walk
        here, heading = episode.start, episode.heading
        walk.trajectory.append(here)
        for index in range(max_steps + 1):
            if index and pace_s > 0:
                await asyncio.sleep(pace_s)
            observation = self.observations.encode(episode.scan, here, heading)
            t0 = time.perf_counter()
            step = await self.post_step(session_id, index, observation)
            walk.step_ms.append(elapsed_ms(t0))
            walk.steps.append(step)
            action = step["action"]
            if action["type"] == "move":
                nxt = str(action["viewpoint_id"])
                heading = self.world.heading_after_move(episode.scan, here, nxt)
                here = nxt
                walk.trajectory.append(here)
            else:
                walk.stopped = True
            if step["done"]:
                walk.done = True
                if step.get("walk_on"):
                    await self.walk_past_stop(session_id, episode, here, heading, step["walk_on"], walk)
                return walk
        raise RobotError(f"session {session_id} was not done after {max_steps + 1} steps (max_steps)")

    async def walk_past_stop(
        self,
        session_id: str,
        episode: Episode,
        here: str,
        heading: float,
        request: dict[str, Any],
        walk: Walk,
    ) -> None:
        """Walk on past the stop as the service asks (`walk_on`, for learning), place by place, until it asks
        for no more; the episode's trajectory stays that of its stop."""
        asked: dict[str, Any] | None = request
        while asked:
            nxt = str(asked["viewpoint_id"])
            heading = self.world.heading_after_move(episode.scan, here, nxt)
            here = nxt
            walk.walked_on.append(here)
            observation = self.observations.encode(episode.scan, here, heading)
            body = b'{"place":%d,"observation":%s}' % (int(asked["place"]), observation)
            url = f"/v1/sessions/{session_id}/walk-on"
            resp, _ = await self.send_repeatable("walk-on", "POST", url, content=body, headers=_JSON)
            asked = expect(resp, 200).get("walk_on")

    async def finish(self, session_id: str, body: dict[str, Any]) -> dict[str, Any] | None:
        """POST finish (re-sent when unanswered); None when a re-send met 409 because an unanswered earlier
        attempt had already finished the session (its reflection job is then unknown to the robot)."""
        url = f"/v1/sessions/{session_id}/finish"
        resp, resent = await self.send_repeatable("finish", "POST", url, json=body)
        if resp.status_code == 409 and resent:
            return None
        return expect(resp, 202)

    async def wait_job(self, job_id: str, timeout_s: float) -> dict[str, Any]:
        """GET /v1/jobs/{id}?wait_s=…: the server answers when the job is done (a long poll). A server that
        answers at once anyway is polled every 10 ms for the first second (a job takes tens of ms), then less."""
        started = time.monotonic()
        delay = 0.01
        while True:
            wait_s = max(0.0, min(LONG_POLL_S, timeout_s - (time.monotonic() - started)))
            resp = await self.send("job", "GET", f"/v1/jobs/{job_id}", params={"wait_s": round(wait_s, 3)})
            job = expect(resp, 200)
            if job.get("status") in ("done", "failed"):
                return job
            waited = time.monotonic() - started
            if waited > timeout_s:
                raise RobotError(f"reflection job {job_id} did not finish within {timeout_s:g} s: {job}")
            await asyncio.sleep(delay)
            if waited > 1.0:
                delay = min(delay * 1.5, 0.25)
