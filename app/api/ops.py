"""Liveness, readiness and Prometheus metrics (no auth: operators' probes)."""

from __future__ import annotations

import asyncio
import logging
from typing import Any

from fastapi import APIRouter
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST
from sqlalchemy import text

from app.api.deps import ResourcesDep

log = logging.getLogger(__name__)
router = APIRouter(tags=["operations"])


@router.get("/healthz")
async def healthz() -> dict[str, str]:
    """The process is alive."""
    return {"status": "ok"}


@router.get("/readyz", responses={503: {"description": "a dependency is not ready"}})
async def readyz(resources: ResourcesDep) -> JSONResponse:
    """SQL, the vector index and the embedder all answer. A failure is named by its type only (the probe is
    unauthenticated: exception text can carry hosts and credentials); the log has the whole of it."""
    checks: dict[str, Any] = {}

    def failed(what: str, exc: Exception) -> str:
        log.warning("readiness: %s failed", what, exc_info=exc)
        return f"unavailable ({type(exc).__name__})"

    try:
        async with resources.db() as db:
            await db.execute(text("SELECT 1"))
        checks["sql"] = "ok"
    except Exception as exc:  # noqa: BLE001 - readiness reports any failure
        checks["sql"] = failed("sql", exc)
    try:
        checks["index"] = "ok"
        checks["experiences_indexed"] = await asyncio.to_thread(resources.index.count)
    except Exception as exc:  # noqa: BLE001
        checks["index"] = failed("index", exc)
    try:
        # A cache hit after the first probe: cheap, and still proves the embedder object answers.
        vec = await asyncio.to_thread(resources.embedder.embed, ["ready"])
        checks["embedder"] = "ok" if vec.shape == (1, resources.embedder.dimension) else "bad dimension"
    except Exception as exc:  # noqa: BLE001
        checks["embedder"] = failed("embedder", exc)
    task = resources.worker_task
    checks["worker"] = "off" if task is None else ("ok" if not task.done() else "stopped")
    ready = all(checks[k] == "ok" for k in ("sql", "index", "embedder")) and checks["worker"] != "stopped"
    body = {"status": "ready" if ready else "not ready", "checks": checks}
    if not ready:
        body = {"error": "NotReady", "detail": "A dependency of the service is not ready.", **body}
    return JSONResponse(body, status_code=200 if ready else 503)


@router.get("/metrics", response_class=Response)
async def metrics(resources: ResourcesDep) -> Response:
    """Prometheus text exposition."""
    return Response(resources.metrics.render(), media_type=CONTENT_TYPE_LATEST)
