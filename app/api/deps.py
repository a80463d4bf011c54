"""What the lifespan owns, and the Annotated dependency aliases routers use."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Annotated, Any

from fastapi import Depends, Request
from sqlalchemy.ext.asyncio import AsyncEngine

from app.api.environments.graphs import EnvironmentGraphs
from app.api.events.bus import EventBus
from app.api.events.service import EventService
from app.api.ops.metrics import ServiceMetrics
from app.core.agent import NavigationAgent
from app.core.ports import ChatModel, Embedder
from app.core.retrieval import ExperienceRetriever
from app.db.engine import Database
from app.settings import Settings

if TYPE_CHECKING:
    from app.adapters.chroma_index import ChromaExperienceIndex
    from app.adapters.redis_events import RedisEventFanout
    from app.api.environments.service import EnvironmentService
    from app.api.experiences.service import ExperienceService
    from app.api.jobs.service import JobService
    from app.api.sessions.service import SessionService
    from app.workers.queue import JobQueue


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
    agent: NavigationAgent
    llm: ChatModel | None
    bus: EventBus
    events: EventService
    metrics: ServiceMetrics
    sessions: SessionService
    experiences: ExperienceService
    environments: EnvironmentService
    jobs: JobService
    worker_wakeup: asyncio.Event = field(default_factory=asyncio.Event)
    worker_stop: asyncio.Event = field(default_factory=asyncio.Event)
    worker_task: asyncio.Task[None] | None = None
    queue: JobQueue | None = None
    graphs: EnvironmentGraphs = field(default_factory=EnvironmentGraphs)
    fanout: RedisEventFanout | None = None
    owns_embedder: bool = False


def get_resources(request: Request) -> Resources:
    return request.app.state.resources


ResourcesDep = Annotated[Resources, Depends(get_resources)]
