"""Sessions: start an episode, decide steps (idempotent, one at a time per session), finish and queue reflection."""

from __future__ import annotations

import asyncio
import hashlib
import logging
import time
import uuid
import weakref
from collections import OrderedDict
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy.exc import IntegrityError
from sqlalchemy.ext.asyncio import AsyncSession

from app.core.agent import EpisodeStopped, InvalidDecision, NavigationAgent, StepResult
from app.core.decision import TokenUsage
from app.core.episode import EpisodeState, Feedback
from app.core.navgraph import NavigationGraph
from app.core.observation import Observation
from app.core.retrieval import FleetRetrievers
from app.core.topological_map import VerbalTopologicalMap
from app.core.walking_on import PastStopWalk, StepFn, begin_walk, walk_on, walking_agent, with_beyond
from app.db.engine import Database
from app.db.models import JobRow, SessionRow, StepRow, TaskRow, utcnow
from app.observability import ServiceMetrics
from app.services.environments.graphs import EnvironmentGraphs
from app.services.errors import (
    AlreadyFinished,
    Forbidden,
    Invalid,
    NotFound,
    PolicyUnavailable,
    SessionNotActive,
    StepOutOfOrder,
    sentence,
)
from app.services.events import repository as events_repo
from app.services.events.service import EventService, Outbox
from app.services.fleets.quotas import FleetQuotaCheck
from app.services.jobs.queue import JobHandoff, JobQueue, reflection_input
from app.services.paging import BadCursor, Page, split_page
from app.services.principal import OPEN, Principal
from app.services.sessions import repository as repo
from app.services.sessions.schemas import (
    FinishIn,
    FinishOut,
    JobRef,
    MapOut,
    RetrievedRef,
    ServerTiming,
    SessionCreate,
    SessionOut,
    StepIn,
    StepOut,
    TokenUsageOut,
    WalkOnIn,
    WalkOnOut,
    WalkOnRequest,
    json_bytes,
    wire_action,
)
from app.services.sessions.state_cache import SessionLessons, StateCache
from app.services.tasks import repository as tasks_repo
from app.settings import Settings

log = logging.getLogger(__name__)
# A queue that does not take a job id this fast is treated as down: finish answers anyway (the job row is
# committed) and the worker's sweep enqueues the job when the queue is back.
QUEUE_SUBMIT_TIMEOUT_S = 2.0
FINISH_ATTEMPTS = 3  # scorings of one finish while other processes keep storing steps of its session
STATE_CACHE_SIZE = 512  # sessions whose latest state stays in memory (~40 kB each on R2R)
OWNER_CACHE_SIZE = 100_000  # sessions whose owner (a short string) stays in memory


def new_id(prefix: str) -> str:
    return f"{prefix}_{uuid.uuid4().hex[:20]}"


def session_out(row: SessionRow) -> SessionOut:
    return SessionOut(
        id=row.id,
        status=row.status,  # type: ignore[arg-type]
        instruction=row.instruction,
        landmarks=list(row.landmarks),
        experiences=[RetrievedRef.model_validate(r) for r in row.retrieved],
        config=row.config,  # type: ignore[arg-type]
        created_at=row.created_at,
        environment_id=row.environment_id,
        environment_version=row.environment_version,
        external_id=row.external_id,
        task_id=row.task_id,
        metadata=row.meta,
        step_count=row.step_count,
        retrieval_note=row.retrieval_note,
        metrics=row.metrics,
        updated_at=row.updated_at,
        finished_at=row.finished_at,
    )


class SessionService:
    """The robot-facing episode lifecycle. Each call owns its short transactions; no transaction spans the
    policy/LLM call, and a per-session lock keeps steps of one session strictly one at a time."""

    def __init__(
        self,
        *,
        db: Database,
        agent: NavigationAgent,
        events: EventService,
        metrics: ServiceMetrics,
        settings: Settings,
        wakeup: asyncio.Event,
        queue: JobQueue | None = None,
        graphs: EnvironmentGraphs | None = None,
        handoff: JobHandoff | None = None,
        retrievers: FleetRetrievers | None = None,
        quotas: FleetQuotaCheck | None = None,
    ) -> None:
        self.db = db
        self.quotas = quotas  # SEVLN_QUOTA_SESSIONS and SEVLN_QUOTA_BYTES at create (None: no quota)
        self.graphs = graphs or EnvironmentGraphs()
        self.agent = agent
        # Each fleet retrieves from its own indexes; without fleets configured, everything is the agent's.
        self.retrievers = retrievers or FleetRetrievers(agent.retriever)
        self.events = events
        self.metrics = metrics
        self.settings = settings
        self.wakeup = wakeup
        self.queue = queue
        self.handoff = handoff
        self._locks: weakref.WeakValueDictionary[str, asyncio.Lock] = weakref.WeakValueDictionary()
        self._states = StateCache(STATE_CACHE_SIZE)
        self._lessons = SessionLessons(STATE_CACHE_SIZE)
        # Each session's fleet and who started it (Principal.actor), so a step checks both without reading SQL.
        self._owners: OrderedDict[str, tuple[str, str | None]] = OrderedDict()
        # Walks on past a stop where a session asks (config.look_past_stop); None without a built-in policy.
        self._walker = walking_agent(agent)
        agent.usage_listeners.append(metrics.count_llm_usage)  # sevln_llm_tokens_total at /metrics

    def _lock(self, session_id: str) -> asyncio.Lock:
        lock = self._locks.get(session_id)
        if lock is None:
            lock = asyncio.Lock()
            self._locks[session_id] = lock
        return lock

    async def _load(
        self,
        db: AsyncSession,
        session_id: str,
        *,
        fleet: str | None = None,
        for_update: bool = False,
        with_state: bool = True,
    ) -> SessionRow:
        """The session row; with `fleet`, a session of another fleet does not exist (404, never 403)."""
        row = await repo.get(db, session_id, for_update=for_update, with_state=with_state)
        if row is None or (fleet is not None and row.fleet_id != fleet):
            raise NotFound(f"There is no session {session_id}.")
        return row

    # -- ownership -------------------------------------------------------------------------------------
    def _remember_owner(self, session_id: str, fleet: str, owner: str | None) -> None:
        self._owners[session_id] = (fleet, owner)
        self._owners.move_to_end(session_id)
        while len(self._owners) > OWNER_CACHE_SIZE:
            self._owners.popitem(last=False)

    async def check_owner(self, session_id: str, principal: Principal) -> None:
        """Only the key that started a session, or its fleet's admin, may step or finish it (403 otherwise; 404
        for a session that does not exist or belongs to another fleet). Sessions from before ownership was
        recorded have no owner: any robot of the fleet."""
        if session_id in self._owners:
            fleet, owner = self._owners[session_id]
        else:
            async with self.db() as db:
                row = await self._load(db, session_id, with_state=False)
            fleet, owner = row.fleet_id, row.created_by
            self._remember_owner(session_id, fleet, owner)
        if fleet != principal.fleet:
            raise NotFound(f"There is no session {session_id}.")
        if principal.is_admin:
            return
        if owner is not None and owner != principal.actor:
            raise Forbidden(
                f"Session {session_id} was started by another key; only that key or an admin may step or "
                "finish it."
            )

    # -- create / read -----------------------------------------------------------------------------------
    async def create(self, body: SessionCreate, principal: Principal) -> SessionOut:
        if "policy" not in body.config.model_fields_set:  # the server's default (SEVLN_DEFAULT_POLICY)
            body.config.policy = self.settings.session_default_policy
        if body.config.policy not in self.agent.policies:
            raise PolicyUnavailable(
                f"The '{body.config.policy}' policy is not available: no LLM is configured on this server "
                "(set SEVLN_LLM_BASE_URL and SEVLN_LLM_MODEL)."
            )
        task = await self._task_for(body, principal) if body.task_id else None
        if body.config.look_past_stop and (
            task is None or body.config.policy != "builtin" or not body.config.reflection
        ):
            raise Invalid(
                "config.look_past_stop needs a session on a task (task_id) with the builtin policy and "
                "reflection on: the places past the stop are judged against the task's reference path."
            )
        if self.quotas is not None:
            await self.quotas.require(principal.fleet, "sessions", "bytes")
        instruction = task.instruction if task is not None else str(body.instruction)
        retriever = await self.retrievers.get(principal.fleet)
        try:
            state = await self.agent.start(instruction, body.config, retriever=retriever)
        except ValueError as exc:
            raise Invalid(sentence(str(exc))) from exc
        lessons = await self.agent.lessons_for(state, retriever)
        retrieved = [
            {"id": r.experience.id, "landmarks": list(r.experience.landmarks), "similarity": r.similarity}
            for r in state.experiences
        ]
        now = utcnow()
        row = SessionRow(
            id=new_id("ses"),
            fleet_id=principal.fleet,
            status="active",
            instruction=instruction,
            environment_id=task.environment_id if task is not None else body.environment_id,
            environment_version=task.environment_version if task is not None else None,
            task_id=task.id if task is not None else None,
            external_id=body.external_id,
            config=body.config.model_dump(mode="json"),
            meta=body.metadata,
            stored_bytes=json_bytes(body.metadata),
            landmarks=list(state.landmarks),
            retrieved=retrieved,
            retrieval_note=state.retrieval_note,
            state=state.model_dump(mode="json"),
            step_count=0,
            last_seq=0,
            created_by=principal.actor,
            created_at=now,
            updated_at=now,
        )
        self._remember_owner(row.id, principal.fleet, principal.actor)
        outbox = Outbox()
        async with self.db.begin() as db:
            db.add(row)
            await db.flush()
            await self.events.emit(
                db,
                outbox,
                row,
                "session.created",
                {
                    "instruction": row.instruction,
                    "landmarks": row.landmarks,
                    "experiences": retrieved,
                    "config": row.config,
                    "environment_id": row.environment_id,
                    "external_id": row.external_id,
                    "task_id": row.task_id,
                },
            )
        self.events.publish(outbox)
        self._lessons.put(row.id, lessons)
        self.metrics.sessions.inc()
        return session_out(row)

    async def _task_for(self, body: SessionCreate, principal: Principal) -> TaskRow:
        """The fleet's task a new session names; what the body also says must agree with it."""
        async with self.db() as db:
            task = await tasks_repo.get(db, principal.fleet, str(body.task_id))
        if task is None:
            raise NotFound(f"There is no task {body.task_id}.")
        if body.instruction is not None and body.instruction != task.instruction:
            raise Invalid(f"The instruction differs from task {task.id}'s; send none to use the task's.")
        if body.environment_id is not None and body.environment_id != task.environment_id:
            raise Invalid(
                f"environment_id {body.environment_id} differs from task {task.id}'s ({task.environment_id})."
            )
        return task

    async def get(self, session_id: str, principal: Principal) -> SessionOut:
        async with self.db() as db:
            return session_out(await self._load(db, session_id, fleet=principal.fleet))

    async def page(
        self,
        principal: Principal,
        *,
        status: str | None,
        environment_id: str | None,
        limit: int,
        cursor: str | None,
    ) -> Page[SessionOut]:
        try:
            async with self.db() as db:
                rows = await repo.page(
                    db,
                    fleet=principal.fleet,
                    status=status,
                    environment_id=environment_id,
                    limit=limit + 1,
                    cursor=cursor,
                )
        except BadCursor as exc:
            raise Invalid("The cursor is not one this server issued.") from exc
        rows, nxt = split_page(rows, limit)
        return Page[SessionOut](items=[session_out(r) for r in rows], next_cursor=nxt)

    async def map(self, session_id: str, principal: Principal) -> MapOut:
        async with self.db() as db:
            row = await self._load(db, session_id, fleet=principal.fleet)
        state = row.state
        return MapOut.model_validate(VerbalTopologicalMap.from_json(state.get("map") or {}).to_wire())

    # -- steps --------------------------------------------------------------------------------------------
    def _check_observation(self, obs: Observation) -> None:
        limit = self.settings.max_image_chars
        images = [("views", i, v.image) for i, v in enumerate(obs.views)]
        images += [("candidates", i, c.image) for i, c in enumerate(obs.candidates)]
        for where, i, image in images:
            if image is not None and len(image) > limit:
                raise Invalid(
                    f"observation.{where}.{i}.image is {len(image)} characters; the limit is {limit}."
                )
        seen: set[str] = set()
        for cand in obs.candidates:
            if cand.viewpoint_id in seen:
                raise Invalid(f"Candidate {cand.viewpoint_id} is listed twice in the observation.")
            if cand.viewpoint_id == obs.viewpoint_id:
                raise Invalid(f"Candidate {cand.viewpoint_id} is the viewpoint the robot stands on.")
            seen.add(cand.viewpoint_id)

    async def step(self, session_id: str, body: StepIn, principal: Principal = OPEN) -> StepOut:
        started = time.perf_counter()
        await self.check_owner(session_id, principal)
        async with self._lock(session_id):
            found: EpisodeState | StepOut | None = self._states.get(session_id, body.step_index)
            if found is None:
                found = await self._state_for_step(session_id, body)
            if isinstance(found, StepOut):
                return found
            state = found
            self._check_observation(body.observation)
            try:
                result = await self.agent.step(
                    state,
                    body.observation,
                    body.step_index,
                    retriever=await self.retrievers.get(principal.fleet),
                    lessons=self._lessons.get(session_id),
                )
            except InvalidDecision as exc:
                raise Invalid(sentence(str(exc))) from exc
            except EpisodeStopped as exc:
                raise SessionNotActive(
                    f"Session {session_id} has stopped; it accepts no more steps."
                ) from exc
            walk = await self._begin_walk(state, body, result, principal.fleet, session_id)
            return await self._store_step(session_id, principal.fleet, body, result, started, walk)

    async def _begin_walk(
        self, state: EpisodeState, body: StepIn, result: StepResult, fleet: str, session_id: str
    ) -> PastStopWalk | None:
        """Where the session asks for it and its policy just stopped, the first place of a walk past the stop."""
        places = state.config.look_past_stop
        if not places or self._walker is None or result.decision.action.type != "stop":
            return None
        step = await self._walking_step(fleet, session_id)
        return await begin_walk(
            step, state, body.observation, body.step_index, places=places, max_steps=state.config.max_steps
        )

    async def _walking_step(self, fleet: str, session_id: str) -> StepFn:
        """A step of the walking policy with the fleet's store and the session's lessons."""
        retriever = await self.retrievers.get(fleet)
        lessons = self._lessons.get(session_id)
        walker = self._walker
        if walker is None:
            raise PolicyUnavailable("This server has no built-in policy to walk on past the stop with.")

        async def step(state: EpisodeState, observation: Observation, index: int) -> StepResult:
            return await walker.step(state, observation, index, retriever=retriever, lessons=lessons)

        return step

    async def _state_for_step(self, session_id: str, body: StepIn) -> EpisodeState | StepOut:
        """The state to decide `body` from, read from SQL; or the stored answer when the step is a replay."""
        async with self.db() as db:
            row = await self._load(db, session_id)
            if row.step_count > 0 and body.step_index == row.step_count - 1:
                stored = await repo.get_step(db, session_id, body.step_index)
                if stored is not None:
                    return StepOut.model_validate(stored.response)
            if body.step_index != row.step_count:
                raise StepOutOfOrder(
                    f"step_index {body.step_index} is out of order: {row.step_count} steps are decided, "
                    f"so the next step_index is {row.step_count}."
                )
            if row.status != "active":
                raise SessionNotActive(f"Session {session_id} is {row.status}; it accepts no more steps.")
            return EpisodeState.model_validate(row.state)

    async def _store_step(
        self,
        session_id: str,
        fleet: str,
        body: StepIn,
        result: StepResult,
        started: float,
        walk: PastStopWalk | None = None,
    ) -> StepOut:
        """Write the decided step (one transaction), publish its events, and answer it; a step stored first
        by another request is answered from SQL instead."""
        response = step_response(body.step_index, result)
        response.walk_on = walk_request(walk)
        outbox = Outbox()
        try:
            await self._write_step(session_id, fleet, body, result, response, outbox, started, walk)
        except (_Raced, IntegrityError):
            # Another process stored this step first: return what it stored (same index) or refuse.
            self._states.drop(session_id)
            return await self._stored_step(session_id, body.step_index)
        self.events.publish(outbox)
        self._states.put(session_id, body.step_index + 1, result.state)  # a stopped one is kept for finish
        self.metrics.steps.labels(result.state.config.policy).inc()
        overhead = max(0.0, response.server_timing.total_ms - result.timing.total_ms) / 1000.0
        self.metrics.step_overhead.observe(overhead)
        return response

    async def _write_step(
        self,
        session_id: str,
        fleet: str,
        body: StepIn,
        result: StepResult,
        response: StepOut,
        outbox: Outbox,
        started: float,
        walk: PastStopWalk | None = None,
    ) -> None:
        """One transaction: advance the session (checking step_count and status as the state was read), append
        the step's events and the step row; raises _Raced when another request advanced it first."""
        decision = result.decision
        now = utcnow()
        events = 2 if result.done else 1  # step.decided, and session.stopped when the episode ends
        observation = stored_observation(body.observation, keep_images=self.settings.keep_step_images)
        async with self.db.begin() as db:
            last_seq = await repo.advance(
                db,
                session_id,
                step_index=body.step_index,
                state=result.state.model_dump(mode="json"),
                now=now,
                events=events,
                stop=result.done,
            )
            if last_seq is None:
                row = await self._load(db, session_id, with_state=False)
                if row.status != "active":  # finished by another request since the state was read
                    self._states.drop(session_id)
                    raise SessionNotActive(f"Session {session_id} is {row.status}; it accepts no more steps.")
                raise _Raced()
            seq = events_repo.Reserved(session_id, last_seq - events, fleet)
            await self.events.emit(db, outbox, seq, "step.decided", step_event(body.step_index, result))
            if result.done:
                reason = "stop" if decision.action.type == "stop" else "max_steps"
                await self.events.emit(
                    db, outbox, seq, "session.stopped", {"reason": reason, "steps": body.step_index + 1}
                )
            response.server_timing.total_ms = round((time.perf_counter() - started) * 1000.0, 3)
            stored_response = response.model_dump(mode="json")
            stored = json_bytes(observation) + json_bytes(stored_response)
            if walk is not None:
                walk_json = walk.model_dump(mode="json")
                await repo.set_past_stop_walk(db, session_id, walk_json)
                stored += json_bytes(walk_json)
            await repo.add_stored_bytes(db, session_id, stored)
            db.add(
                StepRow(
                    session_id=session_id,
                    step_index=body.step_index,
                    viewpoint_id=body.observation.viewpoint_id,
                    observation=observation,
                    decision=decision.model_dump(mode="json"),
                    response=stored_response,
                    done=result.done,
                    created_at=now,
                )
            )

    async def _stored_step(self, session_id: str, step_index: int) -> StepOut:
        """The answer another request stored for this step index, or StepOutOfOrder when there is none."""
        async with self.db() as db:
            stored = await repo.get_step(db, session_id, step_index)
        if stored is None:
            raise StepOutOfOrder(f"step_index {step_index} was overtaken by another request.") from None
        return StepOut.model_validate(stored.response)

    # -- the walk past the stop ---------------------------------------------------------------------------
    async def walk_on(self, session_id: str, body: WalkOnIn, principal: Principal = OPEN) -> WalkOnOut:
        """One place of the walk past the stop the session asked for: the walking policy's stop state there is
        kept for reflection, and the next place is asked for (re-sending a place answers it again)."""
        started = time.perf_counter()
        await self.check_owner(session_id, principal)
        async with self._lock(session_id):
            walk, answered = await self._walk_for(session_id, body)
            if answered is not None:
                return answered
            if body.observation.viewpoint_id != walk.viewpoint_id:
                raise Invalid(
                    f"Place {body.place} of the walk is {walk.viewpoint_id}; the observation was taken at "
                    f"{body.observation.viewpoint_id}."
                )
            self._check_observation(body.observation)
            step = await self._walking_step(principal.fleet, session_id)
            t0 = time.perf_counter()
            try:
                walked = await walk_on(step, walk, body.observation)
            except InvalidDecision as exc:
                raise Invalid(sentence(str(exc))) from exc
            policy_ms = (time.perf_counter() - t0) * 1000.0
            answer = WalkOnOut(
                place=body.place,
                walk_on=walk_request(walked),
                server_timing=ServerTiming(total_ms=0.0, llm_ms=0.0, retrieval_ms=0.0, policy_ms=policy_ms),
            )
            answer.server_timing.total_ms = round((time.perf_counter() - started) * 1000.0, 3)
            answers = {**walk.answers, str(body.place): answer.model_dump(mode="json")}
            walk_json = walked.model_copy(update={"answers": answers}).model_dump(mode="json")
            async with self.db.begin() as db:
                row = await self._load(db, session_id, for_update=True, with_state=False)
                await db.refresh(row, ["past_stop_walk"])
                kept = row.past_stop_walk or {}
                raced = row.status != "stopped" or kept.get("next_index") != walk.next_index
                if not raced:
                    await repo.set_past_stop_walk(db, session_id, walk_json)
                    await repo.add_stored_bytes(db, session_id, json_bytes(walk_json) - json_bytes(kept))
            if raced:  # another process answered this place first, or finished the session
                if row.status != "stopped":
                    raise SessionNotActive(
                        f"Session {session_id} is {row.status}; its walk past the stop is over."
                    )
                stored = (kept.get("answers") or {}).get(str(body.place))
                if stored is None:
                    raise StepOutOfOrder(f"Place {body.place} of the walk was overtaken by another request.")
                return WalkOnOut.model_validate(stored)
            return answer

    async def _walk_for(self, session_id: str, body: WalkOnIn) -> tuple[PastStopWalk, WalkOnOut | None]:
        """The session's walk in progress, and the stored answer when `body` re-sends an answered place."""
        async with self.db() as db:
            row = await self._load(db, session_id, with_state=False)
            await db.refresh(row, ["past_stop_walk"])
        if row.past_stop_walk is None:
            raise SessionNotActive(
                f"Session {session_id} has no walk past its stop: it is asked for only at the stop of a session "
                "on a task with config.look_past_stop."
            )
        if row.status == "finished":
            raise SessionNotActive(f"Session {session_id} is finished; its walk past the stop is over.")
        walk = PastStopWalk.model_validate(row.past_stop_walk)
        stored = walk.answers.get(str(body.place))
        if stored is not None:
            return walk, WalkOnOut.model_validate(stored)
        if walk.viewpoint_id is None:
            raise SessionNotActive(f"The walk past the stop of session {session_id} is over; finish it.")
        if body.place != walk.place:
            raise StepOutOfOrder(f"place {body.place} is out of order: the walk asks for place {walk.place}.")
        return walk, None

    # -- finish -------------------------------------------------------------------------------------------
    async def finish(self, session_id: str, body: FinishIn, principal: Principal = OPEN) -> FinishOut:
        """Close the episode, score it when the environment is known, and queue (or hand over) reflection.

        Scoring runs first, off the event loop and outside any transaction, under the fleet's graph-work bound;
        the closing transaction then only checks that no step landed meanwhile (else it scores again)."""
        await self.check_owner(session_id, principal)
        async with self._lock(session_id):
            cached = self._states.latest(session_id)
            self._states.drop(session_id)
            self._lessons.drop(session_id)
            for _ in range(FINISH_ATTEMPTS):
                scored = await self._score(session_id, body, cached)
                try:
                    job, handoff, closed = await self._commit_finish(session_id, body, scored)
                    break
                except _Raced:
                    cached = None  # another process stored a step since: score the longer episode
            else:
                raise StepOutOfOrder(f"Session {session_id} kept taking steps while it was being finished.")
        if job is not None:
            await self._dispatch(job, handoff, closed)
        return FinishOut(
            session_id=session_id,
            status="finished",
            metrics=closed.metrics,
            reflection_job=JobRef(id=job.id, status=job.status) if job else None,
            usage=session_usage(closed.state),
        )

    async def _commit_finish(
        self, session_id: str, body: FinishIn, scored: _Scored
    ) -> tuple[JobRow | None, JobHandoff | None, _Closed]:
        """One short transaction: mark the session finished with its scores, add its reflection job."""
        outbox = Outbox()
        handoff: JobHandoff | None = None  # the idle in-process worker the job is leased to, if any
        try:
            async with self.db.begin() as db:
                closed = await self._close(db, outbox, session_id, body, scored)
                job = self._reflection_job(closed) if closed.state.config.reflection else None
                if job is not None:
                    handoff = self._reserve_handoff(job, closed.now)
                    db.add(job)
                await self._emit_finished(db, outbox, closed, job, handed=handoff is not None)
        except BaseException:
            if handoff is not None:
                handoff.hand_over(None)
            raise
        self.events.publish(outbox)
        return job, handoff, closed

    async def _score(
        self, session_id: str, body: FinishIn, cached: tuple[int, EpisodeState] | None
    ) -> _Scored:
        """Read the episode and score it (no transaction held): against the session's task when it has one
        (the server's truth), else against the reference path the robot sent on the registered graph."""
        async with self.db() as db:
            row = await self._load(db, session_id, with_state=False)
            if row.status == "finished":
                raise AlreadyFinished(f"Session {session_id} is already finished.")
            if cached is not None and cached[0] == row.step_count:
                state = cached[1]
            else:
                await db.refresh(row, ["state"])
                state = EpisodeState.model_validate(row.state)
            if row.task_id is not None:  # the places walked past the stop are judged against the task
                state = with_beyond(state, await repo.walked_beyond(db, row))
            scored = _Scored(step_count=row.step_count, state=state, task_id=row.task_id)
            if row.task_id is not None:
                task = await tasks_repo.get(db, row.fleet_id, row.task_id)
                version = row.environment_version
                if task is None or version is None:
                    scored.metrics = body.metrics  # the task was removed since: nothing to score against
                    return scored
                graph = await self.graphs.at(db, row.fleet_id, task.environment_id, version)
                path: list[str] | None = list(task.reference_path) if task.reference_path else None
                goal: str | None = task.goal
            else:
                found = (
                    await self.graphs.current(db, row.fleet_id, row.environment_id)
                    if row.environment_id
                    else None
                )
                if found is None:
                    scored.metrics = body.metrics
                    return scored
                version, graph = found
                path, goal = body.reference_path, None
        scored.version, scored.graph = version, graph
        if graph is None or not (path or goal):
            scored.metrics = body.metrics
            return scored
        if path is not None:
            unknown = [vp for vp in path if vp not in graph]
            if unknown:
                raise Invalid(
                    f"reference_path names viewpoints not in environment {row.environment_id}: "
                    f"{', '.join(unknown[:5])}."
                )
        if not state.steps:
            scored.metrics = body.metrics if row.task_id is None else None
            scored.reference_path = path
            return scored
        try:
            reference, metrics = await self.graphs.work.run(
                row.fleet_id, _evaluate, self.agent, state, graph, path, goal
            )
        except ValueError as exc:
            raise Invalid(sentence(str(exc))) from exc
        scored.reference_path, scored.metrics = reference, metrics
        return scored

    async def _close(
        self, db: AsyncSession, outbox: Outbox, session_id: str, body: FinishIn, scored: _Scored
    ) -> _Closed:
        """Mark the session finished (stopping it first if active), as scored; raises _Raced when a step landed
        since it was scored."""
        row = await self._load(db, session_id, for_update=True, with_state=False)
        if row.status == "finished":
            raise AlreadyFinished(f"Session {session_id} is already finished.")
        if row.step_count != scored.step_count:
            raise _Raced()
        if scored.version is not None:
            row.environment_version = scored.version  # scored on this version, kept for good
        now = utcnow()
        if row.status == "active":
            row.stopped_at = now
            await self.events.emit(
                db, outbox, row, "session.stopped", {"reason": "finished", "steps": row.step_count}
            )
        row.status = "finished"
        row.finished_at = now
        row.updated_at = now
        row.metrics = scored.metrics
        # A task session keeps the server's reference path; any other the one the robot sent.
        row.reference_path = scored.reference_path if row.task_id is not None else body.reference_path
        row.feedback = body.feedback.model_dump(mode="json") if body.feedback else None
        return _Closed(
            row=row,
            state=scored.state,
            graph=scored.graph,
            metrics=scored.metrics,
            now=now,
            reference_path=row.reference_path,
            feedback=body.feedback,
        )

    def _reflection_job(self, closed: _Closed) -> JobRow:
        return JobRow(
            id=new_id("job"),
            kind="reflection",
            fleet_id=closed.row.fleet_id,
            status="queued",
            session_id=closed.row.id,
            attempts=0,
            max_attempts=self.settings.job_max_attempts,
            created_at=closed.now,
            updated_at=closed.now,
        )

    def _reserve_handoff(self, job: JobRow, now: datetime) -> JobHandoff | None:
        """Lease the new job to the idle in-process worker, when there is one (inside the transaction)."""
        if self.handoff is None or not self.handoff.reserve():
            return None
        self.handoff.lease_new(job, now)
        return self.handoff

    async def _emit_finished(
        self, db: AsyncSession, outbox: Outbox, closed: _Closed, job: JobRow | None, *, handed: bool
    ) -> None:
        row = closed.row
        data = {
            "metrics": closed.metrics,
            "reflection_job_id": job.id if job else None,
            "feedback": row.feedback,
        }
        await self.events.emit(db, outbox, row, "session.finished", data)
        if handed and job is not None:
            await self.events.emit(
                db, outbox, row, "reflection.started", {"job_id": job.id, "attempt": job.attempts}
            )

    async def _dispatch(self, job: JobRow, handoff: JobHandoff | None, closed: _Closed) -> None:
        """After commit: hand the leased job to the in-process worker, or wake/enqueue whoever runs jobs."""
        if handoff is not None:
            handoff.hand_over(
                job,
                reflection_input(
                    state=closed.state,
                    session_id=closed.row.id,
                    environment_id=closed.row.environment_id,
                    graph=closed.graph,
                    reference_path=closed.reference_path,
                    metrics=closed.metrics,
                    feedback=closed.feedback,
                    tags=closed.row.meta,
                    server_truth=closed.row.task_id is not None,
                ),
            )
            return
        self.wakeup.set()
        if self.queue is None:
            return
        try:
            await asyncio.wait_for(self.queue.submit(job.id), timeout=QUEUE_SUBMIT_TIMEOUT_S)
        except Exception:  # noqa: BLE001 - the job row is committed; the worker's sweep enqueues it
            log.warning("could not enqueue job %s; the worker sweep will pick it up", job.id, exc_info=True)


@dataclass
class _Scored:
    """An episode as scored before its closing transaction: at `step_count` steps, on `graph` (its version)."""

    step_count: int
    state: EpisodeState
    task_id: str | None
    graph: NavigationGraph | None = None
    version: int | None = None
    reference_path: list[str] | None = None
    metrics: dict[str, float] | None = None


@dataclass
class _Closed:
    """A session closed by finish, with what reflection needs."""

    row: SessionRow
    state: EpisodeState
    graph: NavigationGraph | None
    metrics: dict[str, float] | None
    now: datetime
    reference_path: list[str] | None
    feedback: Feedback | None


def _evaluate(
    agent: NavigationAgent,
    state: EpisodeState,
    graph: NavigationGraph,
    path: list[str] | None,
    goal: str | None,
) -> tuple[list[str], dict[str, float]]:
    """The reference path and the metrics against it (in a worker thread): a goal-only task's path is the
    shortest one from where the robot started."""
    if path is None:
        start = state.trajectory()[0]
        if start not in graph:
            raise ValueError(f"the episode started at {start}, which is not in the task's environment")
        path = graph.shortest_path(start, str(goal))
    return path, agent.evaluate(state, graph, path)


def walk_request(walk: PastStopWalk | None) -> WalkOnRequest | None:
    """The contract's request for the next place of a walk past the stop (None: there is none, or it is over)."""
    if walk is None or walk.viewpoint_id is None:
        return None
    return WalkOnRequest(place=walk.place, viewpoint_id=walk.viewpoint_id, places_left=walk.places_left)


def step_response(step_index: int, result: StepResult) -> StepOut:
    """The contract's answer to a decided step (`total_ms` is filled in when the step is written)."""
    decision = result.decision
    return StepOut(
        step_index=step_index,
        thinking=decision.thinking,
        planning=decision.planning,
        action=wire_action(decision.action),
        done=result.done,
        server_timing=ServerTiming(
            total_ms=0.0,
            llm_ms=result.timing.llm_ms,
            retrieval_ms=result.timing.retrieval_ms,
            policy_ms=result.timing.total_ms,
            llm_calls=decision.usage.calls,
            prompt_tokens=decision.usage.prompt_tokens,
            completion_tokens=decision.usage.completion_tokens,
            cached_tokens=decision.usage.cached_tokens,
            cached_tokens_estimated=decision.usage.cached_estimated,
        ),
        fallback=decision.fallback,
    )


def session_usage(state: EpisodeState) -> TokenUsageOut:
    """The LLM usage of a session's steps (landmark extraction and reflection are counted at /metrics)."""
    usage = TokenUsage()
    for step in state.steps:
        usage = usage + step.decision.usage
    return TokenUsageOut(
        llm_calls=usage.calls,
        prompt_tokens=usage.prompt_tokens,
        completion_tokens=usage.completion_tokens,
        cached_tokens=usage.cached_tokens,
        cached_tokens_estimated=usage.cached_estimated,
    )


def stored_observation(observation: Observation, *, keep_images: bool) -> dict[str, Any]:
    """A step's observation as its row keeps it: without `keep_images` every image is replaced by its length in
    characters and its SHA-256 (`image: null, image_stored: {chars, sha256}`), so a step stores its text only."""
    data = observation.model_dump(mode="json")
    if keep_images:
        return data
    for item in (*data["views"], *data["candidates"]):
        image = item.get("image")
        if image is not None:
            item["image"] = None
            item["image_stored"] = {"chars": len(image), "sha256": hashlib.sha256(image.encode()).hexdigest()}
    return data


def step_event(step_index: int, result: StepResult) -> dict[str, Any]:
    """The data of a step.decided event."""
    decision = result.decision
    return {
        "step_index": step_index,
        "viewpoint_id": decision.viewpoint_id,
        "thinking": decision.thinking,
        "planning": decision.planning,
        "action": decision.action.wire(),
        "done": result.done,
    }


class _Raced(Exception):
    """The step was stored by someone else between our read and our write."""
