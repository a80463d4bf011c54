"""The harness's HTTP mode: plays benchmark episodes through the HTTP robot and records them.

Leakage-free protocols over HTTP: the contract has no per-session retrieval filter, so before creating a session
the backend asks POST /v1/experiences/search (the same landmarks and query vector the session will use) and
quarantines, for the moment of the session's creation, the experiences this episode may not see that rank above
its N-th allowed one (PATCH status=quarantined, then back to active). Retrieval happens only at session
creation, so the session then holds only allowed experience; the creation is serialised while this happens, and
every session's returned `experiences` are checked (report field `leaked`). It needs the admin role and bumps
each such experience's version twice.
"""

from __future__ import annotations

import asyncio
import time
from datetime import datetime
from typing import Any

import httpx

from app.sim.runner import evaluate_episode
from app.sim.world import Episode, NavigationWorld
from bench.config import BenchConfig
from bench.http_robot import HttpRobot, RobotError, elapsed_ms, expect
from bench.protocols import Origin, is_leak
from bench.records import EpisodeRecord, RetrievedRef, StepTiming

SEARCH_K = 50


def _span_ms(start: str | None, end: str | None) -> float | None:
    """Milliseconds between two ISO timestamps of the server (None when either is missing)."""
    if not start or not end:
        return None
    a = datetime.fromisoformat(start.replace("Z", "+00:00"))
    b = datetime.fromisoformat(end.replace("Z", "+00:00"))
    return (b - a).total_seconds() * 1000.0


class HttpBackend:
    """Plays episodes over HTTP against one service; tracks the experience store size client-side."""

    mode = "http"

    def __init__(self, client: httpx.AsyncClient, world: NavigationWorld) -> None:
        self.robot = HttpRobot(client, world)
        self.world = world
        self._guard = asyncio.Lock()
        self._origins: dict[str, Origin] = {}
        self._session_paths: dict[str, str | None] = {}
        self._created: set[str] = set()
        self.initial_store = 0

    # -- store --------------------------------------------------------------------------------------------
    async def indexed_count(self) -> int | None:
        """Experiences in the server's vector index, if it reports them."""
        return await self.robot.indexed_count()

    async def prepare(self, cfg: BenchConfig) -> None:
        """Check the server is ready, and that a fresh-store run really starts from an empty store."""
        count = await self.indexed_count()
        self.initial_store = count or 0
        if cfg.fresh_store and self.initial_store > 0:
            raise RobotError(
                f"the server already holds {self.initial_store} experiences, so this is not a fresh store: point "
                "--server at an empty service, let the harness start its own (omit --server), or pass --keep-store"
            )

    async def store_size(self) -> int:
        return self.initial_store + len(self._created)

    async def aclose(self) -> None:
        return None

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
                resp = await self.robot.send("session", "GET", f"/v1/sessions/{source}")
                found = resp.json().get("metadata", {}).get("path_id") if resp.status_code == 200 else None
                self._session_paths[source] = None if found is None else str(found)
            path = self._session_paths[source]
        origin = Origin(exp.get("environment_id"), None if path is None else str(path))
        self._origins[str(exp["id"])] = origin
        return origin

    async def _set_status(self, experience_id: str, status: str) -> None:
        url = f"/v1/experiences/{experience_id}"
        expect(await self.robot.send("experience", "PATCH", url, json={"status": status}), 200)

    async def _quarantine_leaks(self, episode: Episode, cfg: BenchConfig) -> list[str]:
        """Quarantine forbidden experiences ranked above the episode's N-th allowed one; returns their ids."""
        quarantined: list[str] = []
        while True:
            resp = await self.robot.send(
                "search", "POST", "/v1/experiences/search", json={"query": episode.instruction, "k": SEARCH_K}
            )
            hits = expect(resp, 200).get("items", [])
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
            session = await self.robot.create_session(body)
            return session, elapsed_ms(t0), guard_ms
        async with self._guard:
            g0 = time.perf_counter()
            quarantined = await self._quarantine_leaks(episode, cfg)
            guard_ms = elapsed_ms(g0)
            try:
                t0 = time.perf_counter()
                session = await self.robot.create_session(body)
                create_ms = elapsed_ms(t0)
            finally:
                g1 = time.perf_counter()
                for exp_id in quarantined:
                    await self._set_status(exp_id, "active")
                guard_ms += elapsed_ms(g1)
        return session, create_ms, guard_ms

    async def _leaked(self, retrieved: list[RetrievedRef], episode: Episode, cfg: BenchConfig) -> int:
        """How many of the session's experiences the protocol forbids (always 0 when the guard works)."""
        if cfg.protocol == "dataset-order":
            return 0
        leaked = 0
        for ref in retrieved:
            origin = self._origins.get(ref.id)
            if origin is None:
                exp = expect(await self.robot.send("experience", "GET", f"/v1/experiences/{ref.id}"), 200)
                origin = await self._origin(exp)
            leaked += int(is_leak(cfg.protocol, episode, origin))
        return leaked

    async def run_episode(self, index: int, episode: Episode, cfg: BenchConfig, before: int) -> EpisodeRecord:
        """Play one episode end to end over HTTP and score it client-side from the exact trajectory."""
        t_start = time.perf_counter()
        started_at = time.time()
        await self.robot.ensure_environment(episode.scan)
        session, start_ms, protocol_ms = await self._create(episode, cfg)
        sid = str(session["id"])
        retrieved = [
            RetrievedRef(id=str(r["id"]), similarity=float(r["similarity"])) for r in session["experiences"]
        ]
        leaked = await self._leaked(retrieved, episode, cfg)
        walk = await self.robot.drive(sid, episode, max_steps=cfg.max_steps)
        timings: list[StepTiming] = []
        for step, wall in zip(walk.steps, walk.step_ms, strict=True):
            st = step.get("server_timing") or {}
            timings.append(
                StepTiming(
                    wall_ms=wall,
                    server_ms=float(st.get("total_ms", 0.0)),
                    agent_ms=float(st.get("policy_ms", st.get("total_ms", 0.0))),
                    llm_ms=float(st.get("llm_ms", 0.0)),
                    fallback=bool(step.get("fallback", False)),
                )
            )
        first = walk.steps[0].get("server_timing") or {}
        retrieval_ms = float(first.get("retrieval_ms", 0.0))
        finish_body: dict[str, Any] = {"reference_path": list(episode.path)} if cfg.evaluator else {}
        t0 = time.perf_counter()
        finished = await self.robot.finish(sid, finish_body)
        finish_ms = elapsed_ms(t0)
        if finished is None:
            raise RobotError(
                f"finish of {sid} was re-sent after its first attempt went unanswered and finished it"
            )
        job_ref = finished.get("reflection_job")
        job_status = job_error = None
        exp_ids: list[str] = []
        reflection_ms = 0.0
        job_ms: float | None = None
        if job_ref:
            t0 = time.perf_counter()
            job = await self.robot.wait_job(str(job_ref["id"]), cfg.job_timeout_s)
            reflection_ms = elapsed_ms(t0)
            job_status, job_error = str(job["status"]), job.get("error")
            job_ms = _span_ms(job.get("created_at"), job.get("finished_at"))
            exp_ids = [str(i) for i in (job.get("result") or {}).get("experience_ids", [])]
            for exp_id in exp_ids:
                self._origins[exp_id] = Origin(episode.scan, str(episode.path_id))
                self._created.add(exp_id)
        metrics = evaluate_episode(self.world, episode, walk.trajectory).as_dict()
        return EpisodeRecord(
            index=index,
            id=episode.id,
            dataset=episode.dataset,
            scan=episode.scan,
            path_id=str(episode.path_id),
            instruction=episode.instruction,
            trajectory=walk.trajectory,
            reference_path=list(episode.path),
            target_viewpoints=sorted(episode.target_viewpoints),
            metrics=metrics,
            server_metrics=finished.get("metrics"),
            steps=len(timings),
            stopped=walk.stopped,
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
            wall_ms=elapsed_ms(t_start),
            step_timings=timings,
            started_at=started_at,
            ended_at=time.time(),
        )
