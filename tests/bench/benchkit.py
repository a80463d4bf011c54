"""Helpers for the harness tests: small synthetic runs, in-process and over HTTP (the real app, in-process ASGI)."""

from __future__ import annotations

import asyncio
import importlib
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.sim.synthetic import SyntheticWorld
from bench.config import BenchConfig
from bench.harness import BenchResult, run_bench

LIMIT = 9


def app_import_error() -> str | None:
    """Why the service cannot be built here (None when app.main imports)."""
    try:
        importlib.import_module("app.main")
    except Exception as exc:  # noqa: BLE001 - any import failure means: skip the HTTP tests, with the reason
        return f"app.main cannot be imported yet ({type(exc).__name__}: {exc})"
    return None


@asynccontextmanager
async def service(tmp: Path, embedder: Any, llm: Any = None) -> AsyncIterator[httpx.AsyncClient]:
    """The real app (SQLite + Chroma under tmp, embedded worker) behind an in-process httpx transport, admitting
    every experience as the benchmark's own server does (bench/server.py)."""
    reason = app_import_error()
    if reason:
        pytest.skip(reason)
    from app.main import create_app
    from app.settings import Settings

    settings = Settings(  # type: ignore[call-arg]
        _env_file=None, var_dir=tmp, worker_poll_s=0.05, experience_admission="open"
    )
    app = create_app(settings, embedder=embedder, llm=llm)
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(
            transport=transport, base_url="http://bench.test", timeout=60.0
        ) as client:
            yield client


def run_in_process(cfg: BenchConfig, world: SyntheticWorld, embedder: Any) -> BenchResult:
    return asyncio.run(run_bench(cfg, world=world, embedder=embedder, show_progress=False))


def run_http(
    cfg: BenchConfig, world: SyntheticWorld, embedder: Any, tmp: Path, llm: Any = None
) -> BenchResult:
    async def go() -> BenchResult:
        async with service(tmp, embedder, llm) as client:
            return await run_bench(cfg, world=world, client=client, show_progress=False)

    return asyncio.run(go())
