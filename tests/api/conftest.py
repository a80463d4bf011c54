"""Fixtures for driving the real app: a SQLite file and a Chroma store in tmp_path, the shared embedder."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi import FastAPI

from app.main import create_app
from app.settings import Settings

AppFactory = Callable[..., FastAPI]


def make_settings(var_dir: Path, **overrides: Any) -> Settings:
    """Settings isolated from the environment and any .env file."""
    values: dict[str, Any] = {"var_dir": var_dir, "worker_poll_s": 0.05, "job_lease_s": 30.0}
    values.update(overrides)
    return Settings(_env_file=None, **values)  # type: ignore[call-arg]


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    for name in list(os.environ):
        if name.startswith("SEVLN_") and name != "SEVLN_DATA_DIR":
            monkeypatch.delenv(name)


@pytest.fixture
def var_dir(tmp_path: Path) -> Path:
    return tmp_path / "var"


@pytest.fixture
def app_factory(embedder: Any, var_dir: Path) -> AppFactory:
    """create_app with the shared embedder; keyword arguments override settings."""

    def factory(**overrides: Any) -> FastAPI:
        overrides.setdefault("var_dir", var_dir)
        return create_app(make_settings(**overrides), embedder=embedder)

    return factory


@asynccontextmanager
async def running(app: FastAPI, headers: dict[str, str] | None = None) -> AsyncIterator[httpx.AsyncClient]:
    """The app with its lifespan started, and an httpx client talking to it in-process."""
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test", headers=headers) as client:
            yield client


@pytest.fixture
async def client(app_factory: AppFactory) -> AsyncIterator[httpx.AsyncClient]:
    async with running(app_factory()) as c:
        yield c


async def wait_job(client: httpx.AsyncClient, job_id: str, timeout: float = 20.0) -> dict[str, Any]:
    """Poll GET /v1/jobs/{id} until done or failed."""
    deadline = asyncio.get_running_loop().time() + timeout
    while True:
        job = (await client.get(f"/v1/jobs/{job_id}")).json()
        if job["status"] in ("done", "failed"):
            return job
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError(f"job {job_id} did not finish: {job}")
        await asyncio.sleep(0.05)


def error_of(response: httpx.Response) -> str:
    """The error code, after checking the body has exactly the contract's error shape."""
    body = response.json()
    assert set(body) == {"error", "detail"}, body
    assert body["detail"].endswith("."), body
    return body["error"]
