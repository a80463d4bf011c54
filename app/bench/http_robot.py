"""The HTTP robot: plays text-world episodes against a service that speaks contract v1 (DESIGN §3).

Per episode: PUT /v1/environments/{scan} (once per scan), POST /v1/sessions, POST /v1/sessions/{id}/steps with
the world's observation until `done`, moving as told, POST /v1/sessions/{id}/finish with the reference path, and
with reflection on, GET /v1/jobs/{id} until the job is done so the next episode can retrieve the new experience.

Leakage-free protocols over HTTP: the contract has no per-session retrieval filter, so before creating a session
the robot asks POST /v1/experiences/search (the same landmarks and query vector the session will use) and
quarantines, for the moment of the session's creation, the experiences this episode may not see that rank above
its N-th allowed one (PATCH status=quarantined, then back to active). Retrieval happens only at session
creation, so the session then holds only allowed experience; the creation is serialised while this happens, and
every session's returned `experiences` are checked (report field `leaked`). It needs the admin role and bumps
each such experience's version twice.
"""

from __future__ import annotations

import asyncio
import json
import time
from datetime import datetime
from typing import Any

import httpx

from app.bench.config import BenchConfig
from app.bench.protocols import Origin, is_leak
from app.bench.records import EpisodeRecord, RetrievedRef, StepTiming
from app.sim.runner import evaluate_episode
from app.sim.world import Episode, NavigationWorld

STEP_RETRIES = 3
LONG_POLL_S = 10.0  # GET /v1/jobs/{id}?wait_s: how long one request may wait on the server
RETRY_STATUS = frozenset({502, 503, 504})
SEARCH_K = 50
OBSERVATION_CACHE = 20_000


class BenchError(RuntimeError):
    """The service answered something the contract does not allow, or could not be reached."""


def _ms(since: float) -> float:
    return (time.perf_counter() - since) * 1000.0


def _span_ms(start: str | None, end: str | None) -> float | None:
    """Milliseconds between two ISO timestamps of the server (None when either is missing)."""
    if not start or not end:
        return None
    a = datetime.fromisoformat(start.replace("Z", "+00:00"))
    b = datetime.fromisoformat(end.replace("Z", "+00:00"))
    return (b - a).total_seconds() * 1000.0


def _check(resp: httpx.Response, *expected: int) -> dict[str, Any]:
    if resp.status_code not in expected:
        raise BenchError(
            f"{resp.request.method} {resp.request.url.path} answered {resp.status_code}: {resp.text[:500]}"
        )
    if resp.status_code == 204 or not resp.content:
        return {}
    data = resp.json()
    return data if isinstance(data, dict) else {"items": data}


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


class HttpBackend:
    """Plays episodes over HTTP against one service; tracks the experience store size client-side."""

    mode = "http"

    def __init__(self, client: httpx.AsyncClient, world: NavigationWorld) -> None:
        self.client = client
        self.world = world
        self._registered: dict[str, asyncio.Lock] = {}
        self._done_scans: set[str] = set()
        self._guard = asyncio.Lock()
        self._origins: dict[str, Origin] = {}
        self._session_paths: dict[str, str | None] = {}
        self._created: set[str] = set()
        self._observations = ObservationEncoder(world)
        self.initial_store = 0

    # -- store --------------------------------------------------------------------------------------------
    async def indexed_count(self) -> int | None:
        """Experiences in the server's vector index (GET /readyz `checks.experiences_indexed`), if reported."""
        resp = await self.client.get("/readyz")
        if resp.status_code != 200:
            raise BenchError(f"the server is not ready: {resp.text[:500]}")
        value = resp.json().get("checks", {}).get("experiences_indexed")
        return int(value) if isinstance(value, int) else None

    async def prepare(self, cfg: BenchConfig) -> None:
        """Check the server is ready, and that a fresh-store run really starts from an empty store."""
        count = await self.indexed_count()
        self.initial_store = count or 0
        if cfg.fresh_store and self.initial_store > 0:
            raise BenchError(
                f"the server already holds {self.initial_store} experiences, so this is not a fresh store: point "
                "--server at an empty service, let the harness start its own (omit --server), or pass --keep-store"
            )

    async def store_size(self) -> int:
        return self.initial_store + len(self._created)

    async def aclose(self) -> None:
        return None

    # -- environments -------------------------------------------------------------------------------------
    async def ensure_environment(self, scan: str) -> None:
        """PUT the scan's navigation graph once per run (concurrent robots share the one upload)."""
        if scan in self._done_scans:
            return
        lock = self._registered.setdefault(scan, asyncio.Lock())
        async with lock:
            if scan in self._done_scans:
                return
            resp = await self.client.put(f"/v1/environments/{scan}", json=self.world.environment_wire(scan))
            _check(resp, 200, 201)
            self._done_scans.add(scan)

    # -- leakage-free protocols ---------------------------------------------------------------------------
    async def _origin(self, exp: dict[str, Any]) -> Origin:
        known = self._origins.get(str(exp["id"]))
        if known is not None:
            return known
        meta = exp.get("metadata") or {}
        path = meta.get("path_id")
        source = exp.get("source_session_id")
        if path is None and source:
            if source not in self._session_paths:
                resp = await self.client.get(f"/v1/sessions/{source}")
                found = resp.json().get("metadata", {}).get("path_id") if resp.status_code == 200 else None
                self._session_paths[source] = None if found is None else str(found)
            path = self._session_paths[source]
        origin = Origin(exp.get("environment_id"), None if path is None else str(path))
        self._origins[str(exp["id"])] = origin
        return origin

    async def _set_status(self, experience_id: str, status: str) -> None:
        resp = await self.client.patch(f"/v1/experiences/{experience_id}", json={"status": status})
        _check(resp, 200)

    async def _quarantine_leaks(self, episode: Episode, cfg: BenchConfig) -> list[str]:
        """Quarantine forbidden experiences ranked above the episode's N-th allowed one; returns their ids."""
        quarantined: list[str] = []
        while True:
            resp = await self.client.post(
                "/v1/experiences/search", json={"query": episode.instruction, "k": SEARCH_K}
            )
            hits = _check(resp, 200).get("items", [])
            clean = 0
            batch: list[str] = []
            for hit in hits:
                exp = hit["experience"]
                if is_leak(cfg.protocol, episode, await self._origin(exp)):
                    batch.append(str(exp["id"]))
                else:
                    clean += 1
                    if clean >= cfg.shots:
                        break
            for exp_id in batch:
                await self._set_status(exp_id, "quarantined")
                quarantined.append(exp_id)
            if clean >= cfg.shots or len(hits) < SEARCH_K or not batch:
                return quarantined

    # -- one episode --------------------------------------------------------------------------------------
    async def _create(self, episode: Episode, cfg: BenchConfig) -> tuple[dict[str, Any], float, float]:
        body = {
            "instruction": episode.instruction,
            "environment_id": episode.scan,
            "external_id": f"{episode.dataset}:{episode.id}",
            "config": cfg.agent_config().model_dump(),
            "metadata": {
                "dataset": episode.dataset,
                "episode_id": episode.id,
                "path_id": str(episode.path_id),
            },
        }
        guard_ms = 0.0
        if cfg.protocol == "dataset-order" or cfg.shots == 0:
            t0 = time.perf_counter()
            session = _check(await self.client.post("/v1/sessions", json=body), 201)
            return session, _ms(t0), guard_ms
        async with self._guard:
            g0 = time.perf_counter()
            quarantined = await self._quarantine_leaks(episode, cfg)
            guard_ms = _ms(g0)
            try:
                t0 = time.perf_counter()
                session = _check(await self.client.post("/v1/sessions", json=body), 201)
                create_ms = _ms(t0)
            finally:
                g1 = time.perf_counter()
                for exp_id in quarantined:
                    await self._set_status(exp_id, "active")
                guard_ms += _ms(g1)
        return session, create_ms, guard_ms

    def observation_json(self, scan: str, viewpoint_id: str, heading: float) -> bytes:
        """The world's observation as contract JSON, encoded once per (scan, viewpoint, heading)."""
        return self._observations.encode(scan, viewpoint_id, heading)

    async def _post_step(self, session_id: str, index: int, observation: bytes) -> dict[str, Any]:
        """POST one step; on a dropped connection or 502/503/504, re-send the same index (idempotent)."""
        body = b'{"step_index":%d,"observation":%s}' % (index, observation)
        headers = {"content-type": "application/json"}
        for attempt in range(STEP_RETRIES + 1):
            try:
                resp = await self.client.post(
                    f"/v1/sessions/{session_id}/steps", content=body, headers=headers
                )
            except httpx.TransportError:
                if attempt == STEP_RETRIES:
                    raise
            else:
                if resp.status_code not in RETRY_STATUS or attempt == STEP_RETRIES:
                    return _check(resp, 200)
            await asyncio.sleep(0.05 * 2**attempt)
        raise BenchError("unreachable")  # pragma: no cover - the loop returns or raises

    async def _wait_job(self, job_id: str, timeout_s: float) -> dict[str, Any]:
        """GET /v1/jobs/{id}?wait_s=…: the server answers when the job is done (a long poll). A server that
        answers at once anyway is polled every 10 ms for the first second (a job takes tens of ms), then less."""
        started = time.monotonic()
        delay = 0.01
        while True:
            wait_s = max(0.0, min(LONG_POLL_S, timeout_s - (time.monotonic() - started)))
            resp = await self.client.get(f"/v1/jobs/{job_id}", params={"wait_s": round(wait_s, 3)})
            job = _check(resp, 200)
            if job.get("status") in ("done", "failed"):
                return job
            waited = time.monotonic() - started
            if waited > timeout_s:
                raise BenchError(f"reflection job {job_id} did not finish within {timeout_s:g} s: {job}")
            await asyncio.sleep(delay)
            if waited > 1.0:
                delay = min(delay * 1.5, 0.25)

    async def run_episode(self, index: int, episode: Episode, cfg: BenchConfig, before: int) -> EpisodeRecord:
        """Play one episode end to end over HTTP and score it client-side from the exact trajectory."""
        t_start = time.perf_counter()
        started_at = time.time()
        await self.ensure_environment(episode.scan)
        session, start_ms, protocol_ms = await self._create(episode, cfg)
        sid = str(session["id"])
        retrieved = [
            RetrievedRef(id=str(r["id"]), similarity=float(r["similarity"])) for r in session["experiences"]
        ]
        leaked = 0
        if cfg.protocol != "dataset-order":
            for ref in retrieved:
                origin = self._origins.get(ref.id)
                if origin is None:
                    exp = _check(await self.client.get(f"/v1/experiences/{ref.id}"), 200)
                    origin = await self._origin(exp)
                leaked += int(is_leak(cfg.protocol, episode, origin))
        here, heading = episode.start, episode.heading
        trajectory = [here]
        timings: list[StepTiming] = []
        retrieval_ms = 0.0
        stopped = False
        for step_index in range(cfg.max_steps + 1):
            obs = self.observation_json(episode.scan, here, heading)
            t0 = time.perf_counter()
            step = await self._post_step(sid, step_index, obs)
            wall = _ms(t0)
            st = step.get("server_timing") or {}
            agent_ms = float(st.get("policy_ms", st.get("total_ms", 0.0)))
            timings.append(
                StepTiming(
                    wall_ms=wall,
                    server_ms=float(st.get("total_ms", 0.0)),
                    agent_ms=agent_ms,
                    llm_ms=float(st.get("llm_ms", 0.0)),
                    fallback=bool(step.get("fallback", False)),
                )
            )
            if step_index == 0:
                retrieval_ms = float(st.get("retrieval_ms", 0.0))
            action = step["action"]
            if action["type"] == "move":
                nxt = str(action["viewpoint_id"])
                heading = self.world.heading_after_move(episode.scan, here, nxt)
                here = nxt
                trajectory.append(here)
            else:
                stopped = True
            if step["done"]:
                break
        else:
            raise BenchError(f"session {sid} was not done after {cfg.max_steps + 1} steps (max_steps)")
        finish_body: dict[str, Any] = {"reference_path": list(episode.path)} if cfg.evaluator else {}
        t0 = time.perf_counter()
        finished = _check(await self.client.post(f"/v1/sessions/{sid}/finish", json=finish_body), 202)
        finish_ms = _ms(t0)
        job_ref = finished.get("reflection_job")
        job_status = job_error = None
        exp_ids: list[str] = []
        reflection_ms = 0.0
        job_ms: float | None = None
        if job_ref:
            t0 = time.perf_counter()
            job = await self._wait_job(str(job_ref["id"]), cfg.job_timeout_s)
            reflection_ms = _ms(t0)
            job_status, job_error = str(job["status"]), job.get("error")
            job_ms = _span_ms(job.get("created_at"), job.get("finished_at"))
            exp_ids = [str(i) for i in (job.get("result") or {}).get("experience_ids", [])]
            for exp_id in exp_ids:
                self._origins[exp_id] = Origin(episode.scan, str(episode.path_id))
                self._created.add(exp_id)
        metrics = evaluate_episode(self.world, episode, trajectory).as_dict()
        return EpisodeRecord(
            index=index,
            id=episode.id,
            dataset=episode.dataset,
            scan=episode.scan,
            path_id=str(episode.path_id),
            instruction=episode.instruction,
            trajectory=trajectory,
            reference_path=list(episode.path),
            target_viewpoints=sorted(episode.target_viewpoints),
            metrics=metrics,
            server_metrics=finished.get("metrics"),
            steps=len(timings),
            stopped=stopped,
            experiences_before=before,
            retrieved=retrieved,
            leaked=leaked,
            experience_ids=exp_ids,
            session_id=sid,
            job_status=job_status,
            job_error=job_error,
            retrieval_ms=retrieval_ms,
            start_ms=start_ms,
            protocol_ms=protocol_ms,
            finish_ms=finish_ms,
            reflection_ms=reflection_ms,
            job_ms=job_ms,
            wall_ms=_ms(t_start),
            step_timings=timings,
            started_at=started_at,
            ended_at=time.time(),
        )
