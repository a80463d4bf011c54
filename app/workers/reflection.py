"""Running a reflection job: lease it in SQL → evaluate and correct → store the experience exactly once.

Exactly once: the job's `attempts` is a fencing token. The experience, the job's completion and the events are
written in one transaction that first re-checks that this worker still holds this attempt's lease; a worker whose
lease expired (and was re-leased by another) writes nothing. The experience id is deterministic, so even a second
completion path could only upsert the same row. The embedded worker (app/workers/embedded.py) and the arq job
(app/workers/arq_worker.py) both run jobs through this one `ReflectionJobRunner`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import socket
import uuid
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import TYPE_CHECKING, Any, Literal

from sqlalchemy import func, select
from sqlalchemy.ext.asyncio import AsyncSession

from app.core.admission import AdmissionPolicy, Provenance, admitted_status
from app.core.agent import NavigationAgent
from app.core.episode import EpisodeState, Feedback, ReflectionInput
from app.core.experience import Experience
from app.core.fleet import DEFAULT_FLEET
from app.core.ports import StoreUnavailable
from app.core.walking_on import with_beyond
from app.db.engine import Database
from app.db.models import EventRow, JobRow, SessionRow, utcnow
from app.observability import ServiceMetrics
from app.services.environments.graphs import EnvironmentGraphs
from app.services.events.service import EventService, Outbox
from app.services.experiences.service import ExperienceService
from app.services.fleets import repository as fleets_repo
from app.services.jobs import repository as jobs_repo
from app.services.jobs.queue import reflection_input
from app.services.sessions import repository as sessions_repo

if TYPE_CHECKING:
    from app.bootstrap import Resources

log = logging.getLogger(__name__)
RETRY_CAP_S = 60.0
STORE_RETRY_CAP_S = 10.0  # a store coming back is noticed within this long
KEEPALIVE_TIMEOUT_S = 1.0  # a queue engine's keepalive never delays the next lease renewal by more


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"


@dataclass(frozen=True)
class Lease:
    job_id: str
    session_id: str
    attempt: int
    max_attempts: int
    inputs: ReflectionInput | None = field(default=None, compare=False, repr=False)
    """What reflection needs, read in the leasing transaction (None: read it when the job runs)."""


Outcome = Literal["done", "lost", "released", "retry", "failed"]
"""done: completed; lost: another worker holds the job now; released: handed back on shutdown;
retry: failed with attempts left (queued again); failed: failed on its last attempt."""


class LeaseLost(Exception):
    """Another worker took the job over (our lease expired)."""


class _Stopped(Exception):
    """The worker is shutting down."""


class ReflectionTimeout(Exception):
    """One attempt ran longer than the job timeout (SEVLN_JOB_TIMEOUT_S); it was abandoned."""


Keepalive = Callable[[], Awaitable[None]]
"""Called after every renewal of the lease (and once when the job starts): a queue engine's own hold on the job
(arq's in-progress key) is extended with it, so the queue too notices a dead worker within a lease."""


class ReflectionJobRunner:
    """Leases reflection jobs and runs each to one outcome; many runners (processes) may share one database.

    `stop`, once set, abandons a running reflection and hands its lease back (cooperative shutdown). The lease
    (`lease_s`, renewed every third of it by a heartbeat) only tells a live worker from a dead one; how long one
    attempt may run is `attempt_timeout_s`, after which the reflection is abandoned and the attempt counts as
    failed (retried, or failed for good on the last attempt). Every job therefore ends done or failed."""

    def __init__(
        self,
        *,
        db: Database,
        agent: NavigationAgent,
        experiences: ExperienceService,
        events: EventService,
        metrics: ServiceMetrics,
        lease_s: float,
        retry_backoff_s: float = 1.0,
        worker_id: str | None = None,
        graphs: EnvironmentGraphs | None = None,
        stop: asyncio.Event | None = None,
        attempt_timeout_s: float | None = None,
        admission: AdmissionPolicy = "verified",
    ) -> None:
        self.db = db
        self.admission = admission
        self.attempt_timeout_s = attempt_timeout_s
        self.graphs = graphs or EnvironmentGraphs()
        self.agent = agent
        self.experiences = experiences
        self.events = events
        self.metrics = metrics
        self.lease_s = lease_s
        self.retry_backoff_s = retry_backoff_s
        self.worker_id = worker_id or worker_name()
        self.actor = f"worker:{self.worker_id}"
        self.stop = stop or asyncio.Event()

    # -- leasing ----------------------------------------------------------------------------------------
    async def lease(self, *, check_first: bool = True) -> Lease | None:
        """Lease the oldest runnable job (how the embedded worker finds work). A poll (`check_first`)
        reads first, so an idle one takes no write lock, and fails the jobs that ran out of attempts."""
        if check_first:
            async with self.db() as db:
                if not await jobs_repo.any_due(db):
                    return None
        return (await self._lease(None, fail_exhausted=check_first))[0]

    async def lease_job(self, job_id: str) -> tuple[Lease | None, float]:
        """Lease the job a queue delivered: (lease, 0), or (None, seconds until another worker's lease
        expires), or (None, 0) when the job needs nothing (unknown, done, failed, out of attempts)."""
        return await self._lease(job_id)

    async def _lease(self, job_id: str | None, *, fail_exhausted: bool = True) -> tuple[Lease | None, float]:
        outbox = Outbox()
        busy_s = 0.0
        async with self.db.begin() as db:
            if job_id is None:
                if fail_exhausted:  # polls do this; a queue worker's sweep does it instead
                    await self._fail_exhausted(db, outbox)
                job = await jobs_repo.lease_next(db, worker_id=self.worker_id, lease_s=self.lease_s)
            else:
                job, busy_s = await jobs_repo.lease_by_id(
                    db, job_id, worker_id=self.worker_id, lease_s=self.lease_s
                )
            lease = None
            if job is not None:
                session = await sessions_repo.get(db, str(job.session_id), for_update=True)
                inputs = None
                if session is not None:
                    # a failure here is met again in run_leased, which records it on the job
                    with contextlib.suppress(Exception):
                        inputs = await self._inputs_of(db, session)
                lease = Lease(job.id, str(job.session_id), job.attempts, job.max_attempts, inputs)
                if session is not None:
                    await self.events.emit(
                        db, outbox, session, "reflection.started", {"job_id": job.id, "attempt": job.attempts}
                    )
        self.events.publish(outbox)
        return lease, busy_s

    async def fail_exhausted(self) -> None:
        """Mark failed the jobs whose lease expired on their last attempt (their worker died every time)."""
        outbox = Outbox()
        async with self.db.begin() as db:
            await self._fail_exhausted(db, outbox)
        self.events.publish(outbox)

    async def _fail_exhausted(self, db: AsyncSession, outbox: Outbox) -> None:
        for dead in await jobs_repo.expired_exhausted(db):
            if dead.status == "running":
                dead.error = f"the lease expired on all {dead.attempts} attempts (the worker stopped mid-job)"
            else:  # handed back on its last attempt by an older version, which left it queued
                dead.error = (
                    f"Interrupted: the job was handed back on its last attempt ({dead.attempts} of "
                    f"{dead.max_attempts}); it is not retried"
                )
            await self._fail_for_good(db, outbox, dead)

    async def _fail_for_good(self, db: AsyncSession, outbox: Outbox, job: JobRow) -> None:
        """Mark `job` failed (its `error` already set) and tell its session's stream."""
        _finish(job, status="failed", result=None)
        session = await sessions_repo.get(db, str(job.session_id), for_update=True, with_state=False)
        if session is not None:
            await self.events.emit(
                db,
                outbox,
                session,
                "reflection.failed",
                {"job_id": job.id, "attempts": job.attempts, "error": job.error},
            )

    def lease_new(self, job: JobRow, now: datetime) -> None:
        """Lease a job row that is being created (attempt 1) to this runner, inside the creating transaction."""
        jobs_repo.assign_lease(job, worker_id=self.worker_id, lease_s=self.lease_s, now=now)

    # -- running ----------------------------------------------------------------------------------------
    async def run_leased(self, lease: Lease, *, keepalive: Keepalive | None = None) -> Outcome:
        """Run a leased job to one of its outcomes (the same path for the embedded and the queue worker)."""
        outcome: Outcome = "done"
        beat_stop = asyncio.Event()
        heartbeat = asyncio.create_task(self._heartbeat(lease, beat_stop, keepalive))
        try:
            inputs = lease.inputs if lease.inputs is not None else await self._inputs(lease)
            experience = await self._until_stopped(self.agent.reflect(inputs), heartbeat, lease)
            beat_stop.set()
            await heartbeat  # raises LeaseLost if the lease went to another worker meanwhile
            await self._complete(lease, experience)
        except LeaseLost:
            log.warning("lost the lease of job %s (attempt %s)", lease.job_id, lease.attempt)
            outcome = "lost"
        except _Stopped:
            outcome = await self.release(lease, why="the worker stopped")
        except asyncio.CancelledError:
            # cancelled by a queue engine shutting down
            await asyncio.shield(self.release(lease, why="the job was cancelled (its queue worker stopped)"))
            raise
        except Exception as exc:  # noqa: BLE001 - the failure is recorded on the job
            if isinstance(exc, ReflectionTimeout):
                log.warning("reflection job %s: %s", lease.job_id, exc)
            else:
                log.exception("reflection job %s failed", lease.job_id)
            outcome = "failed" if await self._fail(lease, exc) else "retry"
        finally:
            beat_stop.set()
            with contextlib.suppress(LeaseLost, Exception):
                await heartbeat
        return outcome

    async def _until_stopped(
        self, work: Any, heartbeat: asyncio.Task[None], lease: Lease
    ) -> Experience | None:
        """Run the reflection; abandon it when the worker stops, the lease is lost or the attempt times out."""
        task: asyncio.Task[Experience | None] = asyncio.ensure_future(work)
        stop = asyncio.ensure_future(self.stop.wait())
        try:
            await asyncio.wait(
                [task, stop, heartbeat], timeout=self.attempt_timeout_s, return_when=asyncio.FIRST_COMPLETED
            )
        except asyncio.CancelledError:
            task.cancel()
            raise
        finally:
            stop.cancel()
        if task.done():
            return task.result()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await task
        if heartbeat.done():
            heartbeat.result()  # raises LeaseLost
        if self.stop.is_set():
            raise _Stopped()
        raise ReflectionTimeout(
            f"the reflection did not finish within {self.attempt_timeout_s:g} s (SEVLN_JOB_TIMEOUT_S) on "
            f"attempt {lease.attempt} of {lease.max_attempts}; it was abandoned"
        )

    async def _heartbeat(self, lease: Lease, done: asyncio.Event, keepalive: Keepalive | None = None) -> None:
        """Extend the lease while the job runs; raise LeaseLost when it is no longer ours. A renewal that fails
        (the database briefly away) is tried again until the lease we last got has run out."""
        loop = asyncio.get_running_loop()
        held_until = loop.time() + self.lease_s * 0.9  # the lease was granted a moment ago
        interval = self.lease_s / 3
        await _call_quietly(keepalive)
        while True:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(done.wait(), timeout=interval)
            if done.is_set():
                return
            try:
                async with self.db.begin() as db:
                    job = await jobs_repo.get_fenced(
                        db, lease.job_id, worker_id=self.worker_id, attempt=lease.attempt
                    )
                    if job is None:
                        raise LeaseLost(lease.job_id)
                    job.lease_until = utcnow() + timedelta(seconds=self.lease_s)
            except LeaseLost:
                raise
            except Exception as exc:
                if loop.time() >= held_until:
                    raise LeaseLost(lease.job_id) from exc
                log.warning("could not renew the lease of job %s; retrying", lease.job_id, exc_info=True)
                interval = min(self.lease_s / 10, 1.0)
                continue
            held_until = loop.time() + self.lease_s * 0.9
            interval = self.lease_s / 3
            await _call_quietly(keepalive)

    async def _inputs(self, lease: Lease) -> ReflectionInput:
        """Everything agent.reflect needs, read from SQL."""
        async with self.db() as db:
            session = await sessions_repo.get(db, lease.session_id)
            if session is None:
                raise RuntimeError(f"session {lease.session_id} no longer exists")
            return await self._inputs_of(db, session)

    async def _inputs_of(self, db: AsyncSession, session: SessionRow) -> ReflectionInput:
        """agent.reflect's arguments from a session row read with its state."""
        graph = None
        if session.environment_id:  # the graph the session was scored on, else the current one
            if session.environment_version is not None:
                graph = await self.graphs.at(
                    db, session.fleet_id, session.environment_id, session.environment_version
                )
            if graph is None:
                graph = await self.graphs.get(db, session.fleet_id, session.environment_id)
        state = EpisodeState.model_validate(session.state)
        if session.task_id is not None:  # the places its robot walked past the stop, judged against the task
            state = with_beyond(state, await sessions_repo.walked_beyond(db, session))
        return reflection_input(
            state=state,
            session_id=session.id,
            environment_id=session.environment_id,
            graph=graph,
            reference_path=list(session.reference_path) if session.reference_path else None,
            metrics=session.metrics,
            feedback=Feedback.model_validate(session.feedback) if session.feedback else None,
            tags=session.meta,
            server_truth=session.task_id is not None,
        )

    async def _room_for_experience(self, lease: Lease) -> bool:
        """Whether the session's fleet may store one more experience (its SEVLN_QUOTA_EXPERIENCES)."""
        quotas = self.experiences.quotas
        if quotas is None:
            return True
        async with self.db() as db:
            owner = await sessions_repo.get(db, lease.session_id, with_state=False)
        fleet = owner.fleet_id if owner is not None else DEFAULT_FLEET
        if await quotas.room(fleet, "experiences") > 0:
            return True
        log.warning("fleet %s is at its experience quota: job %s stores no experience", fleet, lease.job_id)
        return False

    async def _complete(self, lease: Lease, experience: Experience | None) -> None:
        """Record first, index second, then done: the experience and its outbox mark commit, the index follows
        (an unreachable one parks the job, whose retry finds the row and the mark), and only then is the job
        done and its events written. The experience is the session's fleet's, admitted by its policy."""
        outbox = Outbox()
        if experience is not None and not await self._room_for_experience(lease):
            experience = None  # the fleet is at SEVLN_QUOTA_EXPERIENCES: the job completes without storing
        vectors = await self.experiences.embed([experience]) if experience is not None else None
        created = announce = False
        if experience is not None:
            async with self.db.begin() as db:
                if (
                    await jobs_repo.get_fenced(
                        db, lease.job_id, worker_id=self.worker_id, attempt=lease.attempt
                    )
                    is None
                ):
                    raise LeaseLost(lease.job_id)
                owner = await sessions_repo.get(db, lease.session_id, with_state=False)
                fleet_id = owner.fleet_id if owner is not None else DEFAULT_FLEET
                provenance = Provenance.model_validate(
                    experience.metadata.get("provenance") or {"outcome": "none"}
                )
                if owner is not None:  # whose episode it was: the fleet and the key that drove it
                    provenance = provenance.model_copy(update={"fleet": fleet_id, "key": owner.created_by})
                    experience.metadata["provenance"] = provenance.model_dump()
                fleet = await fleets_repo.get_fleet(db, fleet_id)
                policy = fleet.admission if fleet is not None and fleet.admission else self.admission
                experience.status = admitted_status(provenance, policy)  # type: ignore[arg-type]
                created = await self.experiences.insert_if_absent(
                    db, experience, fleet=fleet_id, actor=self.actor
                )
                if created:  # a re-run finds the row (maybe curated since): SQL's copy stays what is indexed
                    await self.experiences.mark(db, [experience.id], fleet=fleet_id)
            await self.experiences.sync_index(
                [experience.id],
                fleet=fleet_id,
                written=[experience] if created else (),
                embedded=vectors,
                strict=True,
            )
            announce = created or not await self._announced(lease.session_id)
        async with self.db.begin() as db:
            job = await jobs_repo.get_fenced(
                db, lease.job_id, worker_id=self.worker_id, attempt=lease.attempt
            )
            if job is None:
                raise LeaseLost(lease.job_id)
            session = await sessions_repo.get(db, lease.session_id, for_update=True, with_state=False)
            ids = [experience.id] if experience is not None else []
            _finish(job, status="done", result={"experience_ids": ids})
            if session is not None:
                await self.events.emit(
                    db,
                    outbox,
                    session,
                    "reflection.done",
                    {"job_id": job.id, "attempt": job.attempts, "experience_ids": ids},
                )
                if announce and experience is not None:
                    await self.events.emit(
                        db,
                        outbox,
                        session,
                        "experience.created",
                        {
                            "experience_id": experience.id,
                            "landmarks": experience.landmarks,
                            "revised_step": experience.revised.step_index if experience.revised else None,
                            "status": experience.status,
                        },
                    )
        self.events.publish(outbox)
        self.metrics.jobs.labels("reflection", "done").inc()

    async def _announced(self, session_id: str) -> bool:
        """Whether an earlier attempt already wrote this session's `experience.created` event."""
        async with self.db() as db:
            stmt = select(func.count()).where(
                EventRow.session_id == session_id, EventRow.type == "experience.created"
            )
            return bool((await db.execute(stmt)).scalar_one())

    async def _fail(self, lease: Lease, exc: BaseException) -> bool:
        """Record the failure; True when it was the last attempt (the job is failed for good).

        A job that failed because a shared store was unreachable (StoreUnavailable) keeps its attempts: the
        attempt is added back to `max_attempts` (attempts stays the monotonic fencing token), so a store
        outage of any length delays experience writes but never loses one. Every retry waits
        `retry_backoff_s · 2^(attempt−1)` (at most STORE_RETRY_CAP_S / RETRY_CAP_S) before a worker takes it."""
        outbox = Outbox()
        error = f"{type(exc).__name__}: {exc}"[:2000]
        store_down = _store_down(exc)
        async with self.db.begin() as db:
            job = await jobs_repo.get_fenced(
                db, lease.job_id, worker_id=self.worker_id, attempt=lease.attempt
            )
            if job is None:
                return False
            job.error = error
            if store_down:
                job.max_attempts += 1
            final = job.attempts >= job.max_attempts
            if final:
                await self._fail_for_good(db, outbox, job)
            else:
                cap = STORE_RETRY_CAP_S if store_down else RETRY_CAP_S
                delay = min(self.retry_backoff_s * 2 ** max(job.attempts - 1, 0), cap)
                now = utcnow()
                job.status, job.leased_by, job.updated_at = "queued", None, now
                job.lease_until = now + timedelta(seconds=delay)
        self.events.publish(outbox)
        self.metrics.jobs.labels("reflection", "failed" if final else "retried").inc()
        return final

    async def release(self, lease: Lease, *, why: str = "the worker stopped", ran: bool = True) -> Outcome:
        """Hand the job back (shutdown, cancellation) so the next worker need not wait for the lease to expire:
        "released". On its last attempt there is no next one, so the job is failed, saying why ("failed"). A
        job that never started (`ran=False`) gets its attempt back (`max_attempts` + 1; attempts stays the
        fencing token). "lost" when the lease is no longer ours."""
        outbox = Outbox()
        outcome: Outcome = "released"
        try:
            async with self.db.begin() as db:
                job = await jobs_repo.get_fenced(
                    db, lease.job_id, worker_id=self.worker_id, attempt=lease.attempt
                )
                if job is None:
                    return "lost"
                if not ran:
                    job.max_attempts += 1
                if job.attempts >= job.max_attempts:
                    job.error = (
                        f"Interrupted: {why} during the last attempt ({job.attempts} of {job.max_attempts}); "
                        "it is not retried"
                    )
                    await self._fail_for_good(db, outbox, job)
                    outcome = "failed"
                else:
                    job.status, job.lease_until, job.leased_by, job.updated_at = (
                        "queued",
                        None,
                        None,
                        utcnow(),
                    )
        except Exception:  # noqa: BLE001 - the lease will expire instead
            log.warning("could not hand job %s back", lease.job_id, exc_info=True)
            return "released"
        self.events.publish(outbox)
        if outcome == "failed":
            self.metrics.jobs.labels("reflection", "failed").inc()
        return outcome


async def _call_quietly(keepalive: Keepalive | None) -> None:
    if keepalive is None:
        return
    try:
        await asyncio.wait_for(keepalive(), timeout=KEEPALIVE_TIMEOUT_S)
    except Exception:  # noqa: BLE001 - the queue's hold is a convenience; the SQL lease is what counts
        log.debug("keepalive failed", exc_info=True)


def _store_down(exc: BaseException | None) -> bool:
    """True when `exc`, or what caused it, says a shared store cannot be reached."""
    while exc is not None:
        if isinstance(exc, StoreUnavailable):
            return True
        exc = exc.__cause__
    return False


def _finish(job: JobRow, *, status: str, result: dict | None) -> None:
    now = utcnow()
    job.status = status
    job.result = result
    job.lease_until = None
    job.finished_at = now
    job.updated_at = now


def job_runner(resources: Resources, *, stop: asyncio.Event | None = None) -> ReflectionJobRunner:
    """A runner over the resources a process opened (app.bootstrap.open_resources)."""
    s = resources.settings
    return ReflectionJobRunner(
        db=resources.db,
        agent=resources.agent,
        experiences=resources.experiences,
        events=resources.events,
        metrics=resources.metrics,
        lease_s=s.job_lease_s,
        retry_backoff_s=s.job_retry_backoff_s,
        graphs=resources.graphs,
        stop=stop,
        attempt_timeout_s=s.job_timeout_s,
        admission=s.experience_admission,
    )
