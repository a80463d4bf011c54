"""Fixtures for driving the real app: SQL (a SQLite file in tmp_path, or a fresh PostgreSQL schema per test),
a Chroma store in tmp_path (or a `chroma run` server), and the shared embedder.

Every test that uses `app_factory` runs twice: on SQLite and on PostgreSQL. The PostgreSQL server is
`SEVLN_TEST_DATABASE_URL`, else the local one at 127.0.0.1:5432; when it cannot be reached that variant is
skipped with the reason."""

from __future__ import annotations

import asyncio
import os
import uuid
from collections.abc import AsyncIterator, Callable, Iterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi import FastAPI

from app.main import create_app
from app.settings import Settings

from .servers import PostgresServer, postgres_server

AppFactory = Callable[..., FastAPI]
SqlUrlFor = Callable[[Path], "str | None"]
TEST_DATABASE_URL = os.environ.get("SEVLN_TEST_DATABASE_URL")  # read before _clean_env removes SEVLN_*


def make_settings(var_dir: Path, **overrides: Any) -> Settings:
    """Settings isolated from the environment and any .env file."""
    values: dict[str, Any] = {"var_dir": var_dir, "worker_poll_s": 0.05, "job_lease_s": 30.0}
    values.update(overrides)
    return Settings(_env_file=None, **values)  # type: ignore[call-arg]


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(os.environ):
        if name.startswith("SEVLN_") and name != "SEVLN_DATA_DIR":
            monkeypatch.delenv(name)


@pytest.fixture
def var_dir(tmp_path: Path) -> Path:
    return tmp_path / "var"


@pytest.fixture(scope="session")
def postgres() -> PostgresServer:
    """The PostgreSQL server for the `postgresql` variant (skips it, with the reason, when unreachable)."""
    server, why = postgres_server(TEST_DATABASE_URL)
    if server is None:
        pytest.skip(why)
    return server


@pytest.fixture(params=["sqlite", "postgresql"])
def sql_url_for(request: pytest.FixtureRequest) -> Iterator[SqlUrlFor]:
    """var_dir → the SQL URL of the app using it: None (SQLite under var_dir) or a fresh PostgreSQL schema,
    one per var_dir, dropped after the test."""
    if request.param == "sqlite":
        yield lambda _var_dir: None
        return
    server: PostgresServer = request.getfixturevalue("postgres")
    schemas: dict[Path, str] = {}

    def url_for(var_dir: Path) -> str:
        if var_dir not in schemas:
            schemas[var_dir] = server.create_schema(f"t_{uuid.uuid4().hex[:16]}")
        return server.url_for_schema(schemas[var_dir])

    yield url_for
    for schema in schemas.values():
        server.drop_schema(schema)


@pytest.fixture
def chroma_url() -> str | None:
    """The Chroma server of the app (None: a PersistentClient under var_dir); test modules may override it."""
    return None


@pytest.fixture
def app_factory(embedder: Any, var_dir: Path, sql_url_for: SqlUrlFor, chroma_url: str | None) -> AppFactory:
    """create_app with the shared embedder; keyword arguments override settings."""

    def factory(**overrides: Any) -> FastAPI:
        overrides.setdefault("var_dir", var_dir)
        overrides.setdefault("database_url", sql_url_for(overrides["var_dir"]))
        overrides.setdefault("chroma_url", chroma_url)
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
