"""Opening and closing what the service runs on (SQL, Chroma, the embedder, the LLM client, events, the queue)
and building the agent and the services over them: used by the app factory and by `sevln worker`."""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy.ext.asyncio import AsyncEngine

from app.adapters.chroma_index import ChromaExperienceIndex, make_client
from app.adapters.chroma_lessons import ChromaLessonIndex
from app.core.agent import NavigationAgent
from app.core.builtin_policy import BuiltinPolicy
from app.core.corrector import ExperienceCorrector
from app.core.landmarks import LandmarkMatcher
from app.core.policy import Policy
from app.core.ports import ChatModel, Embedder
from app.core.retrieval import ExperienceRetriever, FleetRetrievers
from app.core.scene import SceneDescriber
from app.db.engine import Database, create_engine
from app.db.migrate import upgrade_head
from app.observability import ServiceMetrics
from app.services.environments.graphs import EnvironmentGraphs
from app.services.environments.service import EnvironmentService
from app.services.events.bus import EventBus
from app.services.events.service import EventFanout, EventService
from app.services.events.tail import TICK_S
from app.services.experiences.service import ExperienceService
from app.services.fleets.quotas import FleetQuotaCheck
from app.services.fleets.service import FleetService
from app.services.jobs.queue import JobQueue
from app.services.jobs.queues import LocalJobQueue
from app.services.jobs.service import JobService
from app.services.sessions.service import SessionService
from app.services.tasks.service import TaskService
from app.settings import OPEN_MODE_WARNING, Settings

log = logging.getLogger(__name__)
WORKER_GRACE_S = 30.0


@dataclass
class Resources:
    """Everything created at startup and closed at shutdown."""

    settings: Settings
    engine: AsyncEngine
    db: Database
    embedder: Embedder
    chroma: Any
    index: ChromaExperienceIndex
    retriever: ExperienceRetriever
    retrievers: FleetRetrievers
    agent: NavigationAgent
    llm: ChatModel | None
    bus: EventBus
    events: EventService
    metrics: ServiceMetrics
    sessions: SessionService
    experiences: ExperienceService
    environments: EnvironmentService
    jobs: JobService
    fleets: FleetService
    tasks: TaskService
    worker_wakeup: asyncio.Event = field(default_factory=asyncio.Event)
    worker_stop: asyncio.Event = field(default_factory=asyncio.Event)
    worker_task: asyncio.Task[None] | None = None
    retention_task: asyncio.Task[None] | None = None
    queue: JobQueue | None = None
    graphs: EnvironmentGraphs = field(default_factory=EnvironmentGraphs)
    fanout: Any = None
    owns_embedder: bool = False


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
    builtin = BuiltinPolicy(embedder)
    policies: dict[str, Policy] = {"builtin": builtin}
    if llm is not None:
        from app.core.decider import MultiStepDecider
        from app.core.prompting import PromptGenerator

        # The built-in policy's stop model reads the store's stop-state judgments for the LLM too (a hint).
        policies["llm"] = MultiStepDecider(llm, PromptGenerator(), advisor=builtin)
    return NavigationAgent(
        retriever=retriever,
        policies=policies,
        landmarks=LandmarkMatcher(),
        corrector=ExperienceCorrector(llm),
        describer=SceneDescriber(llm),
    )


def warm_in_background(lessons: ChromaLessonIndex) -> None:
    """Start copying the store's option judgments into the process (ChromaLessonIndex.warm) in a thread of its
    own, off the startup path: until it is done, steps ask Chroma for the judgments they meet."""

    def run() -> None:
        try:
            t0 = time.perf_counter()
            read = lessons.warm("option")
            log.info("option judgments copied into the process: %d in %.1f s", read, time.perf_counter() - t0)
        except Exception:  # noqa: BLE001 - a store closed or unreachable meanwhile: steps fetch as they go
            log.warning(
                "copying the option judgments into the process failed; steps ask Chroma", exc_info=True
            )

    threading.Thread(target=run, name="sevln-warm-options", daemon=True).start()


def fleet_retriever_opener(
    chroma: Any, embedder: Embedder, *, warm: bool = True
) -> Callable[[str], ExperienceRetriever]:
    """Opens a fleet's own Chroma collections (experiences and lessons) and a retriever over them (`warm`: and
    starts keeping its option judgments fetched, for a process that serves steps)."""

    def open_fleet(fleet: str) -> ExperienceRetriever:
        index = ChromaExperienceIndex(
            chroma, model_name=embedder.model_name, dimension=embedder.dimension, fleet=fleet
        )
        lessons = ChromaLessonIndex(
            chroma, model_name=embedder.model_name, dimension=embedder.dimension, fleet=fleet
        )
        if warm:
            warm_in_background(lessons)
        return ExperienceRetriever(embedder, index, lessons)

    return open_fleet


async def open_resources(
    settings: Settings,
    metrics: ServiceMetrics,
    *,
    embedder: Embedder | None = None,
    llm: ChatModel | None = None,
    follow_events: bool = True,
    sync_index: bool = True,
    warm_options: bool = True,
) -> Resources:
    """Create and connect everything the service needs (migrating SQL to head first). `follow_events=False`
    (`sevln worker`, which serves no stream) writes and rings events but does not tail the log;
    `sync_index=False` leaves the experience outbox as it is (`sevln reindex`); `warm_options=False` (the
    worker, the CLI's index commands: no step to serve) leaves the option judgments to be fetched as met."""
    if settings.open_mode:
        log.warning(OPEN_MODE_WARNING)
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
    lessons = await asyncio.to_thread(
        ChromaLessonIndex, chroma, model_name=embedder.model_name, dimension=embedder.dimension
    )
    if warm_options:
        warm_in_background(lessons)
    llm = llm if llm is not None else build_llm(settings)
    retriever = ExperienceRetriever(embedder, index, lessons)
    retrievers = FleetRetrievers(retriever, fleet_retriever_opener(chroma, embedder, warm=warm_options))
    agent = build_agent(retriever, embedder, llm)
    bus = EventBus(settings.ws_queue_size)
    events = EventService(bus, metrics, db)
    fanout = await open_fanout(settings, bus, events, follow=follow_events)
    wakeup = asyncio.Event()
    queue = await open_queue(settings, wakeup)
    graphs = EnvironmentGraphs()
    fleets = FleetService(db=db, bootstrap=settings.keys, cache_s=settings.key_cache_s)
    await fleets.ensure_bootstrap_fleets()
    quotas = FleetQuotaCheck(db, settings)
    experiences = ExperienceService(db=db, retrievers=retrievers, agent=agent, quotas=quotas)
    if sync_index:  # what a crash left between an SQL commit and its index write (docs/service.md)
        await experiences.sync_index()
    return Resources(
        settings=settings,
        engine=engine,
        db=db,
        embedder=embedder,
        chroma=chroma,
        index=index,
        retriever=retriever,
        retrievers=retrievers,
        agent=agent,
        llm=llm,
        bus=bus,
        events=events,
        metrics=metrics,
        sessions=SessionService(
            db=db,
            agent=agent,
            retrievers=retrievers,
            events=events,
            metrics=metrics,
            settings=settings,
            wakeup=wakeup,
            queue=queue,
            graphs=graphs,
            quotas=quotas,
        ),
        experiences=experiences,
        environments=EnvironmentService(db=db, graphs=graphs, quotas=quotas),
        jobs=JobService(db=db, bus=bus),
        fleets=fleets,
        tasks=TaskService(db=db, graphs=graphs),
        worker_wakeup=wakeup,
        queue=queue,
        graphs=graphs,
        fanout=fanout,
        owns_embedder=owns_embedder,
    )


async def open_fanout(
    settings: Settings, bus: EventBus, events: EventService, *, follow: bool = True
) -> EventFanout | None:
    """Start the tail that feeds this process's bus from the SQL event log (`follow`), and, when
    SEVLN_EVENTS_URL is set, the Redis doorbell between processes (rung after every commit; a ring makes the
    tail read the log at once, else it reads it every second)."""
    if follow:
        # Other processes write events when a queue worker runs the jobs (or another API does); on the embedded
        # default nobody does, and the log is read only when a local commit leaves a gap.
        shared = bool(settings.events_url or settings.queue_url)
        await events.follow(tick_s=TICK_S if shared else None)
    if not settings.events_url:
        return None
    from app.adapters.redis_events import RedisEventFanout

    fanout = RedisEventFanout(settings.events_url, events.wake if follow else None)
    try:
        await fanout.start()
    except BaseException:
        await fanout.close()
        await events.close()
        raise
    events.fanout = fanout
    return fanout


async def open_queue(settings: Settings, wakeup: asyncio.Event) -> JobQueue:
    """arq on Redis when SEVLN_QUEUE_URL is set, else the embedded worker's wake-up."""
    if settings.queue_url:
        from app.services.jobs.queues import ArqJobQueue

        return await ArqJobQueue.connect(settings.queue_url)
    return LocalJobQueue(wakeup)


def freeze_startup_objects() -> None:
    """Everything loaded at startup (~570k objects in the service) lives as long as the process: keep it out
    of the cyclic collector's full passes, which would otherwise walk all of it every time."""
    gc.collect()
    gc.freeze()


async def close_resources(resources: Resources, *, owns_llm: bool) -> None:
    """Stop the embedded worker and the retention sweep (cooperatively, then by cancelling), then close
    everything opened."""
    resources.worker_stop.set()  # the sweep's stop too
    for task in (resources.worker_task, resources.retention_task):
        if task is None:
            continue
        try:
            await asyncio.wait_for(asyncio.shield(task), timeout=WORKER_GRACE_S)
        except TimeoutError:
            log.warning("%s did not stop in %.0f s; cancelling it", task.get_name(), WORKER_GRACE_S)
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
    if resources.fanout is not None:
        with contextlib.suppress(Exception):
            await resources.fanout.close()
    with contextlib.suppress(Exception):
        await resources.events.close()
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
