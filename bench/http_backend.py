"""The harness's HTTP mode: plays benchmark episodes through the HTTP robot and records them.

Leakage-free protocols over HTTP: each session's `config.exclude` names what it may not retrieve (bench.protocols),
and its `metadata.path_id` lets reflection record which reference path the new experience came from; every
session's returned `experiences` are checked afterwards (report field `leaked`, which must stay 0).
"""

from __future__ import annotations

import time
from datetime import datetime
from typing import Any

import httpx

from app.core.experience import Experience
from app.sim.runner import evaluate_episode
from app.sim.world import Episode, NavigationWorld
from bench.config import BenchConfig
from bench.http_robot import HttpRobot, RobotError, elapsed_ms, expect
from bench.protocols import Origin, exclusion_for, is_leak
from bench.records import EpisodeRecord, RetrievedRef, StepTiming

IMPORT_CHUNK = 2000
JSONL = {"content-type": "application/x-ndjson"}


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
        self._origins: dict[str, Origin] = {}
        self._session_paths: dict[str, str | None] = {}
        self._created: set[str] = set()
        self._order: list[str] = []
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

    async def load(self, experiences: list[Experience]) -> int:
        """POST /v1/experiences/import in chunks of JSON Lines (admin role); returns how many were created."""
        created = 0
        for start in range(0, len(experiences), IMPORT_CHUNK):
            body = "".join(e.model_dump_json() + "\n" for e in experiences[start : start + IMPORT_CHUNK])
            resp = await self.robot.send(
                "import",
                "POST",
                "/v1/experiences/import?keep_status=true",
                content=body.encode(),
                headers=JSONL,
            )
            created += int(expect(resp, 200).get("created", 0))
        self.initial_store += created
        return created

    async def created(self) -> list[Experience]:
        """The run's experiences, read back through GET /v1/experiences/{id} in the order they were written."""
        out = []
        for exp_id in self._order:
            resp = await self.robot.send("experience", "GET", f"/v1/experiences/{exp_id}")
            out.append(Experience.model_validate(expect(resp, 200)))
        return out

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

    # -- one episode --------------------------------------------------------------------------------------
    async def _create(self, episode: Episode, cfg: BenchConfig) -> tuple[dict[str, Any], float]:
        body: dict[str, Any] = {
            "instruction": episode.instruction,
            "environment_id": episode.scan,
            "external_id": f"{episode.dataset}:{episode.id}",
            "config": cfg.agent_config(exclusion_for(cfg.protocol, episode)).model_dump(exclude_none=True),
            "metadata": {
                "dataset": episode.dataset,
                "episode_id": episode.id,
                "path_id": str(episode.path_id),
            },
        }
        if cfg.evaluator:  # scored by the server against the episode, held as a task
            body["task_id"] = await self.robot.ensure_task(episode)
        t0 = time.perf_counter()
        session = await self.robot.create_session(body)
        return session, elapsed_ms(t0)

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
        session, start_ms = await self._create(episode, cfg)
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
                    llm_calls=int(st.get("llm_calls", 0)),
                    prompt_tokens=int(st.get("prompt_tokens", 0)),
                    completion_tokens=int(st.get("completion_tokens", 0)),
                    cached_tokens=int(st.get("cached_tokens", 0)),
                    cached_estimated=bool(st.get("cached_tokens_estimated", False)),
                )
            )
        first = walk.steps[0].get("server_timing") or {}
        retrieval_ms = float(first.get("retrieval_ms", 0.0))
        t0 = time.perf_counter()
        finished = await self.robot.finish(sid, {})  # a task session is scored against its task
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
                if exp_id not in self._created:
                    self._created.add(exp_id)
                    self._order.append(exp_id)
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
            finish_ms=finish_ms,
            reflection_ms=reflection_ms,
            job_ms=job_ms,
            wall_ms=elapsed_ms(t_start),
            step_timings=timings,
            started_at=started_at,
            ended_at=time.time(),
        )
