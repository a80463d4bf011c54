"""The app factory: routers, error handlers and middleware; the lifespan opens the resources (app.bootstrap)
and runs the embedded reflection worker."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DataError

from app.api import dashboard, environments, events, experiences, fleets, jobs, ops, overview, sessions, tasks
from app.api.auth import document_roles
from app.api.authentication import AuthenticationMiddleware
from app.api.errors import error_response, install_error_handlers
from app.api.middleware import BodyLimitMiddleware, LoopbackOnlyMiddleware, RequestMetricsMiddleware
from app.api.rate_limits import RateLimitMiddleware, RequestRateLimit, parse_limits
from app.bootstrap import close_resources, freeze_startup_objects, open_resources
from app.core.ports import ChatModel, Embedder
from app.observability import ServiceMetrics, redact_tokens_in_server_logs
from app.services.sessions.retention import run_retention
from app.settings import Settings
from app.workers.embedded import embedded_worker

log = logging.getLogger(__name__)
API_VERSION = "1.0.0"
# the only routes whose bodies may be large (SEVLN_MAX_BODY_BYTES): a step's observation with its images and an
# environment's graph; every other body is held to SEVLN_MAX_SMALL_BODY_BYTES
LARGE_BODY_ROUTES = (
    ("POST", r"/v1/sessions/[^/]+/steps"),
    ("POST", r"/v1/sessions/[^/]+/walk-on"),
    ("PUT", r"/v1/environments/[^/]+"),
)


def create_app(
    settings: Settings | None = None, *, embedder: Embedder | None = None, llm: ChatModel | None = None
) -> FastAPI:
    """The SE-VLN service. `embedder`/`llm` may be injected (tests share one embedder across apps)."""
    settings = settings or Settings()
    metrics = ServiceMetrics()
    redact_tokens_in_server_logs()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        resources = await open_resources(settings, metrics, embedder=embedder, llm=llm)
        app.state.resources = resources
        if settings.embedded_worker:
            worker = embedded_worker(resources)
            if not settings.queue_url:  # no queue to deliver job ids: the idle worker takes them from finish
                resources.sessions.handoff = worker
            resources.worker_task = asyncio.create_task(
                worker.run_forever(resources.worker_wakeup), name="reflection-worker"
            )
        resources.retention_task = asyncio.create_task(
            run_retention(resources.db, settings, resources.worker_stop), name="retention-sweep"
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
    app.state.streams = events.StreamCounts()
    install_error_handlers(app)

    @app.exception_handler(DataError)
    async def _unstorable(_request: Request, exc: DataError) -> JSONResponse:
        # PostgreSQL refuses what SQLite stores (a NUL in a text, an id over its column's length): that is
        # the request's fault, a 422 with a sentence, not a 500 (found by tests/api/test_schemathesis.py)
        log.warning("the database refused a value of the request: %s", exc.orig)
        return error_response(422, "ValidationError", unstorable_sentence(exc))

    @app.exception_handler(Exception)
    async def _unexpected(_request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error", exc_info=exc)
        return JSONResponse(
            {"error": "InternalError", "detail": "The server failed to handle the request."}, status_code=500
        )

    # outermost last: metrics see every answer, then open mode's guard, authentication (before any body is
    # read), the per-key rate limit, the body limit
    app.add_middleware(
        BodyLimitMiddleware,
        max_body_bytes=settings.max_small_body_bytes,
        large=LARGE_BODY_ROUTES,
        max_large_body_bytes=settings.max_body_bytes,
        own_limit=frozenset({"/v1/experiences/import"}),  # SEVLN_MAX_IMPORT_BYTES, counted as it streams
    )
    shared = settings.events_url or settings.queue_url
    if limits := parse_limits(settings.rate_limit):
        rate = RequestRateLimit(limits, redis_url=shared)
        app.add_middleware(RateLimitMiddleware, limit=rate, open_mode=settings.open_mode)
    failures = parse_limits(settings.auth_failure_limit)
    app.add_middleware(
        AuthenticationMiddleware, failures=RequestRateLimit(failures, redis_url=shared) if failures else None
    )
    if settings.open_mode:
        app.add_middleware(LoopbackOnlyMiddleware)
    app.add_middleware(RequestMetricsMiddleware, metrics=metrics)
    modules = (sessions, environments, tasks, jobs, experiences, events, fleets, ops, overview, dashboard)
    for module in modules:
        app.include_router(module.router)
    document_roles(app, [module.router for module in modules])
    return app


def unstorable_sentence(exc: DataError) -> str:
    """What to tell the client whose value the database refused (never the SQL or the column)."""
    message = str(exc.orig)
    if "NUL" in message or "0x00" in message:
        return "A text of the request holds a NUL character (\\u0000), which the database cannot store."
    if "too long" in message:
        return "A value of the request is longer than the database stores for it."
    return "A value of the request cannot be stored by the database."
