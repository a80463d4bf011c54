"""The app factory; the lifespan owns the SQL engine, Chroma, the embedder, the LLM client, the bus and the worker."""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from app.adapters.chroma_index import ChromaExperienceIndex, make_client
from app.api.deps import Resources
from app.api.environments.endpoints import router as environments_router
from app.api.environments.graphs import EnvironmentGraphs
from app.api.environments.service import EnvironmentService
from app.api.errors import install_error_handlers
from app.api.events.bus import EventBus
from app.api.events.endpoints import router as events_router
from app.api.events.service import EventService
from app.api.experiences.endpoints import router as experiences_router
from app.api.experiences.service import ExperienceService
from app.api.jobs.endpoints import router as jobs_router
from app.api.jobs.service import JobService
from app.api.ops.endpoints import router as ops_router
from app.api.ops.metrics import RequestMetricsMiddleware, ServiceMetrics
from app.api.sessions.endpoints import router as sessions_router
from app.api.sessions.service import SessionService
from app.core.agent import NavigationAgent
from app.core.builtin_policy import BuiltinPolicy
from app.core.corrector import ExperienceCorrector
from app.core.landmarks import LandmarkMatcher
from app.core.policy import Policy
from app.core.ports import ChatModel, Embedder
from app.core.retrieval import ExperienceRetriever
from app.core.scene import SceneDescriber
from app.db.engine import Database, create_engine
from app.db.migrate import upgrade_head
from app.settings import Settings
from app.workers.queue import JobQueue, LocalJobQueue
from app.workers.reflection import ReflectionWorker

log = logging.getLogger(__name__)
API_VERSION = "1.0.0"
WORKER_GRACE_S = 30.0


def build_llm(settings: Settings) -> ChatModel | None:
    """The OpenAI-compatible client when SEVLN_LLM_BASE_URL and SEVLN_LLM_MODEL are set."""
    if not settings.llm_configured:
        return None
    from app.adapters.openai_chat import OpenAIChatModel

    return OpenAIChatModel(
        str(settings.llm_base_url),
        str(settings.llm_model),
        api_key=settings.llm_api_key,
        timeout=settings.llm_timeout_s,
        supports_vision=settings.llm_vision,
    )


def build_agent(retriever: ExperienceRetriever, embedder: Embedder, llm: ChatModel | None) -> NavigationAgent:
    """The episode loop with the built-in policy, and the LLM decider when an LLM is configured."""
    policies: dict[str, Policy] = {"builtin": BuiltinPolicy(embedder)}
    if llm is not None:
        from app.core.decider import MultiStepDecider
        from app.core.prompting import PromptGenerator

        policies["llm"] = MultiStepDecider(llm, PromptGenerator())
    return NavigationAgent(
        retriever=retriever,
        policies=policies,
        landmarks=LandmarkMatcher(),
        corrector=ExperienceCorrector(llm),
        describer=SceneDescriber(llm),
    )


async def open_resources(
    settings: Settings,
    metrics: ServiceMetrics,
    *,
    embedder: Embedder | None = None,
    llm: ChatModel | None = None,
) -> Resources:
    """Create and connect everything the service needs (migrating SQL to head first)."""
    engine = create_engine(settings.sql_url)
    await upgrade_head(engine)
    db = Database(engine)
    owns_embedder = embedder is None
    if embedder is None:
        from app.adapters.embedder import open_embedder

        embedder = await asyncio.to_thread(
            open_embedder, settings.embedding_model_path, settings.embedder_workers
        )
    await asyncio.to_thread(embedder.embed, ["warm up the embedding model"])
    chroma = await asyncio.to_thread(make_client, path=settings.chroma_dir, url=settings.chroma_url)
    index = await asyncio.to_thread(
        ChromaExperienceIndex, chroma, model_name=embedder.model_name, dimension=embedder.dimension
    )
    llm = llm if llm is not None else build_llm(settings)
    retriever = ExperienceRetriever(embedder, index)
    agent = build_agent(retriever, embedder, llm)
    bus = EventBus(settings.ws_queue_size)
    events = EventService(bus, metrics)
    fanout = None
    if settings.events_url:
        from app.adapters.redis_events import RedisEventFanout

        fanout = RedisEventFanout(settings.events_url, bus, on_delivered=events.count_dropped)
        await fanout.start()
        events.fanout = fanout
    wakeup = asyncio.Event()
    queue = await open_queue(settings, wakeup)
    graphs = EnvironmentGraphs()
    return Resources(
        settings=settings,
        engine=engine,
        db=db,
        embedder=embedder,
        chroma=chroma,
        index=index,
        retriever=retriever,
        agent=agent,
        llm=llm,
        bus=bus,
        events=events,
        metrics=metrics,
        sessions=SessionService(
            db=db,
            agent=agent,
            events=events,
            metrics=metrics,
            settings=settings,
            wakeup=wakeup,
            queue=queue,
            graphs=graphs,
        ),
        experiences=ExperienceService(db=db, retriever=retriever, index=index, agent=agent),
        environments=EnvironmentService(db=db),
        jobs=JobService(db=db, bus=bus),
        worker_wakeup=wakeup,
        queue=queue,
        graphs=graphs,
        fanout=fanout,
        owns_embedder=owns_embedder,
    )


async def open_queue(settings: Settings, wakeup: asyncio.Event) -> JobQueue:
    """arq on Redis when SEVLN_QUEUE_URL is set, else the embedded worker's wake-up."""
    if settings.queue_url:
        from app.workers.queue import ArqJobQueue

        return await ArqJobQueue.connect(settings.queue_url)
    return LocalJobQueue(wakeup)


def freeze_startup_objects() -> None:
    """Everything loaded at startup (~570k objects in the service) lives as long as the process: keep it out
    of the cyclic collector's full passes, which would otherwise walk all of it every time."""
    gc.collect()
    gc.freeze()


def make_worker(resources: Resources) -> ReflectionWorker:
    s = resources.settings
    return ReflectionWorker(
        db=resources.db,
        agent=resources.agent,
        experiences=resources.experiences,
        events=resources.events,
        metrics=resources.metrics,
        lease_s=s.job_lease_s,
        poll_s=s.worker_poll_s,
        retry_backoff_s=s.job_retry_backoff_s,
        graphs=resources.graphs,
    )


async def close_resources(resources: Resources, *, owns_llm: bool) -> None:
    task = resources.worker_task
    if task is not None:
        resources.worker_stop.set()
        try:
            await asyncio.wait_for(asyncio.shield(task), timeout=WORKER_GRACE_S)
        except TimeoutError:
            log.warning("the reflection worker did not stop in %.0f s; cancelling it", WORKER_GRACE_S)
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
    if resources.fanout is not None:
        with contextlib.suppress(Exception):
            await resources.fanout.close()
    resources.bus.close()
    if resources.queue is not None:
        with contextlib.suppress(Exception):
            await resources.queue.close()
    if owns_llm and resources.llm is not None:
        aclose = getattr(resources.llm, "aclose", None)
        if aclose is not None:
            await aclose()
    await resources.engine.dispose()
    close = getattr(resources.embedder, "close", None)
    if resources.owns_embedder and close is not None:
        await asyncio.to_thread(close)


def create_app(
    settings: Settings | None = None, *, embedder: Embedder | None = None, llm: ChatModel | None = None
) -> FastAPI:
    """The SE-VLN service. `embedder`/`llm` may be injected (tests share one embedder across apps)."""
    settings = settings or Settings()
    metrics = ServiceMetrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        resources = await open_resources(settings, metrics, embedder=embedder, llm=llm)
        app.state.resources = resources
        if settings.embedded_worker:
            worker = make_worker(resources)
            if not settings.queue_url:  # no queue to deliver job ids: the idle worker takes them from finish
                resources.sessions.handoff = worker
            resources.worker_task = asyncio.create_task(
                worker.run_forever(resources.worker_wakeup, resources.worker_stop), name="reflection-worker"
            )
        freeze_startup_objects()
        try:
            yield
        finally:
            await close_resources(resources, owns_llm=llm is None)

    app = FastAPI(
        title="SE-VLN service",
        version=API_VERSION,
        summary="A training-free, self-evolving vision-language navigation agent (contract v1).",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.metrics = metrics
    install_error_handlers(app)

    @app.exception_handler(Exception)
    async def _unexpected(_request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error", exc_info=exc)
        return JSONResponse(
            {"error": "InternalError", "detail": "The server failed to handle the request."}, status_code=500
        )

    app.add_middleware(RequestMetricsMiddleware, metrics=metrics, max_body_bytes=settings.max_body_bytes)
    for router in (
        sessions_router,
        environments_router,
        jobs_router,
        experiences_router,
        events_router,
        ops_router,
    ):
        app.include_router(router)
    return app
