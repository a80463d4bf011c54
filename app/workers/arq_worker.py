"""`sevln worker`: reflection jobs from the arq queue (SEVLN_QUEUE_URL), run as their own process.

The job function leases the delivered job id in SQL and runs it through `ReflectionJobRunner.run_leased`, the
embedded worker's own code path, so the deterministic experience id and the fenced, single-transaction completion are
the same. A failure with attempts left is retried by arq after an exponential backoff; a job still leased by a
live worker (a duplicate delivery) is deferred until that lease ends. How long a reflection may run is the runner's
SEVLN_JOB_TIMEOUT_S (arq's own timeout is longer, a backstop); while it runs, the heartbeat renews the SQL lease and
arq's in-progress key together, so either notices a dead worker within a lease. A sweep re-enqueues queued jobs and jobs
whose lease expired, so a job whose enqueue was lost (Redis down at finish) or whose worker died still runs.
`supervise` keeps the process alive through a Redis outage (at start-up too): arq's worker exits when its
connection drops, so it is rebuilt, with a growing pause, until Redis answers again. Any other failure of the
worker itself (say the store timing out while a rebuilt worker opens its resources) is rebuilt the same way, and
only MAX_QUICK_FAILURES of them in a row, none after a healthy run, end the process (a bug, not a hiccup).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
from typing import Any

from app.bootstrap import close_resources, freeze_startup_objects, open_resources
from app.core.ports import Embedder
from app.observability import ServiceMetrics
from app.services.jobs import repository as jobs_repo
from app.services.jobs.queues import JOB_FUNCTION, QUEUE_NAME, ArqJobQueue, redis_settings
from app.settings import Settings
from app.workers.reflection import job_runner

log = logging.getLogger(__name__)
SWEEP_EVERY_S = 5
REDIS_RETRY_CAP_S = 10.0
HEALTHY_RUN_S = 30.0
FIRST_PAUSE_S = 1.0  # the pause before the first rebuild; it doubles up to REDIS_RETRY_CAP_S
# Failures in a row that are not Redis outages, each within HEALTHY_RUN_S of its build, before the process exits.
MAX_QUICK_FAILURES = 5
# arq takes at most `max_jobs` jobs per poll and then sleeps `poll_delay` (default 0.5 s): with 2 jobs of
# ~0.1 s each, a worker would sit idle 80% of the time under load (~4 reflections/s at most).
POLL_DELAY_S = 0.05
BACKOFF_CAP_S = 60.0
QUEUE_TIMEOUT_MARGIN_S = 60.0  # arq's job timeout = SEVLN_JOB_TIMEOUT_S + this
IN_PROGRESS_EXTRA_S = 10.0  # arq's hold on a running job outlives its SQL lease by this much
SWEEP_TIMEOUT_S = 60.0
OUTAGE_DRAIN_S = 60.0  # how long running jobs may go on after Redis went away, before the worker is rebuilt


def backoff_s(base_s: float, job_try: int) -> float:
    """Delay before try `job_try + 1`: base, 2·base, 4·base, … capped at a minute."""
    return float(min(base_s * 2 ** max(job_try - 1, 0), BACKOFF_CAP_S))


async def reflect(ctx: dict[str, Any], job_id: str) -> str:
    """The arq job: lease `job_id` in SQL and run it; raise Retry to run it again later."""
    from arq import Retry

    worker = ctx["reflection"]
    settings: Settings = ctx["settings"]
    lease, busy_s = await worker.lease_job(job_id)
    if lease is None:
        if busy_s > 0:
            raise Retry(defer=busy_s + 0.5)
        return "nothing to do"
    outcome = await worker.run_leased(lease, keepalive=_in_progress_keepalive(ctx, settings))
    if outcome in ("retry", "released"):
        raise Retry(defer=backoff_s(settings.job_retry_backoff_s, int(ctx.get("job_try", 1))))
    return str(outcome)


def _in_progress_keepalive(ctx: dict[str, Any], settings: Settings) -> Any:
    """Keep arq's in-progress key of this job alive for one lease (+10 s) at a time, renewed with the SQL
    lease. arq sets it for the whole job timeout, which is generous (SEVLN_JOB_TIMEOUT_S + a margin); held
    that long, a job whose worker died would wait for it before arq hands it to another worker."""
    from arq.constants import in_progress_key_prefix

    redis, key = ctx.get("redis"), in_progress_key_prefix + str(ctx.get("job_id", ""))
    ttl_ms = int((settings.job_lease_s + IN_PROGRESS_EXTRA_S) * 1000)
    if redis is None or "job_id" not in ctx:
        return None

    async def keepalive() -> None:
        await redis.pexpire(key, ttl_ms)

    return keepalive


def queue_timeout_s(settings: Settings) -> float:
    """arq's timeout for one reflection: longer than an attempt may run (the runner's own SEVLN_JOB_TIMEOUT_S
    ends it first and records why), so arq never cancels a slow reflection whose heartbeat keeps its lease."""
    return settings.job_timeout_s + QUEUE_TIMEOUT_MARGIN_S


async def sweep(ctx: dict[str, Any]) -> int:
    """Enqueue every job SQL says should run (arq keeps one entry per job id)."""

    resources = ctx["resources"]
    await ctx["reflection"].fail_exhausted()
    async with resources.db() as db:
        ids = await jobs_repo.pending_ids(db)
    for job_id in ids:
        await ctx["queue"].submit(job_id)
    return len(ids)


def build_worker(
    settings: Settings, *, burst: bool = False, embedder: Embedder | None = None, handle_signals: bool = True
) -> Any:
    """An arq Worker whose startup opens the service's resources (SQL, Chroma, embedder, LLM, events);
    `embedder` may be injected (tests share one), `handle_signals=False` runs it inside another program."""
    from arq import Worker, cron, func

    async def startup(ctx: dict[str, Any]) -> None:
        resources = await open_resources(
            settings, ServiceMetrics(), embedder=embedder, follow_events=False, warm_options=False
        )
        freeze_startup_objects()
        ctx["resources"] = resources
        ctx["settings"] = settings
        ctx["reflection"] = job_runner(resources)
        ctx["queue"] = ArqJobQueue(ctx["redis"])
        log.info("reflection worker %s is ready", ctx["reflection"].worker_id)

    async def shutdown(ctx: dict[str, Any]) -> None:
        resources = ctx.pop("resources", None)
        if resources is not None:
            await close_resources(resources, owns_llm=True)

    return Worker(
        functions=[
            func(
                reflect,
                name=JOB_FUNCTION,
                max_tries=max(settings.job_max_attempts * 4, 10),
                timeout=queue_timeout_s(settings),
            )
        ],
        cron_jobs=[
            cron(sweep, second=set(range(0, 60, SWEEP_EVERY_S)), run_at_startup=True, timeout=SWEEP_TIMEOUT_S)
        ],
        redis_settings=redis_settings(str(settings.queue_url)),
        queue_name=QUEUE_NAME,
        on_startup=startup,
        on_shutdown=shutdown,
        job_timeout=queue_timeout_s(settings),
        keep_result=0,
        max_jobs=settings.worker_concurrency,
        poll_delay=POLL_DELAY_S,
        burst=burst,
        handle_signals=handle_signals,
    )


def is_redis_outage(exc: BaseException) -> bool:
    """Redis refused, dropped or timed out a connection (as opposed to a bug in a job)."""
    import redis.exceptions

    return isinstance(exc, (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError, OSError))


async def supervise(settings: Settings, *, burst: bool = False, embedder: Embedder | None = None) -> None:
    """Run the arq worker until SIGINT/SIGTERM (or, with `burst`, until the queue is empty), rebuilding it
    whenever Redis goes away. The embedding model is loaded once and shared by every rebuilt worker."""
    from app.adapters.embedder import open_embedder

    owned = embedder is None
    model: Any = embedder
    if model is None:
        model = await asyncio.to_thread(
            open_embedder, settings.embedding_model_path, settings.embedder_workers
        )
    stopping = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stopping.set)
    pause = FIRST_PAUSE_S
    failures = 0  # quick failures in a row that were not Redis outages
    try:
        while not stopping.is_set():
            worker = build_worker(settings, burst=burst, embedder=model, handle_signals=False)
            started = loop.time()
            main = asyncio.create_task(worker.main(), name="arq-worker")
            stop = asyncio.create_task(stopping.wait())
            await asyncio.wait([main, stop], return_when=asyncio.FIRST_COMPLETED)
            stop.cancel()
            if not main.done():
                main.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await main
            failure = None if main.cancelled() else main.exception()
            if failure is not None and is_redis_outage(failure):
                await _let_running_jobs_finish(worker, stopping)
            await _close(worker)
            if failure is None:
                if burst:
                    return
                continue
            if loop.time() - started > HEALTHY_RUN_S:
                # a new failure after a healthy spell starts from the short pause, and a fresh count, again
                pause, failures = FIRST_PAUSE_S, 0
            if is_redis_outage(failure):
                failures = 0
                log.warning("Redis is unreachable (%s); the worker retries in %.0f s", failure, pause)
            else:
                failures += 1
                log.error(
                    "the queue worker failed (%s, %d of %d in a row)",
                    type(failure).__name__,
                    failures,
                    MAX_QUICK_FAILURES,
                    exc_info=failure,
                )
                if failures >= MAX_QUICK_FAILURES:
                    raise failure
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stopping.wait(), timeout=pause)
            pause = min(pause * 2, REDIS_RETRY_CAP_S)
    finally:
        if owned:
            close = getattr(model, "close", None)
            if close is not None:
                await asyncio.to_thread(close)


async def _let_running_jobs_finish(worker: Any, stopping: asyncio.Event) -> None:
    """Redis went away under running jobs. They need only SQL, so they may finish (for up to
    OUTAGE_DRAIN_S, or until the process is asked to stop) instead of being cancelled with the worker, which
    would cost each an attempt (and fail one on its last)."""
    worker.allow_pick_jobs = False
    loop = asyncio.get_running_loop()
    deadline = loop.time() + OUTAGE_DRAIN_S
    stop = asyncio.ensure_future(stopping.wait())
    try:
        while not stopping.is_set():
            running = [t for t in worker.tasks.values() if not t.done()]
            left = deadline - loop.time()
            if not running or left <= 0:
                return
            await asyncio.wait([*running, stop], timeout=left, return_when=asyncio.FIRST_COMPLETED)
    finally:
        stop.cancel()


async def _close(worker: Any) -> None:
    """Close an arq worker whose Redis may be gone, still releasing the service resources it opened."""
    try:
        await worker.close()
    except Exception:  # noqa: BLE001 - Redis gone: arq's own cleanup fails before on_shutdown
        log.debug("arq worker close failed", exc_info=True)
    if worker.ctx.get("resources") is not None and worker.on_shutdown is not None:
        with contextlib.suppress(Exception):
            await worker.on_shutdown(worker.ctx)
