"""Real servers for the tests: the local PostgreSQL (a schema per test) and `chroma run` on a free loopback port;
`unavailable`, what a test does when its service is missing."""

from __future__ import annotations

import importlib
import os
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import NoReturn

import httpx
import pytest
from sqlalchemy.engine import URL, make_url

from bench.processes import chroma_executable, free_port

LOCAL_POSTGRES = "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"


def in_ci() -> bool:
    """CI=true (`.ci/run` sets it): every service-backed test must run."""
    return os.environ.get("CI", "").strip().lower() in {"true", "1"}


def unavailable(why: str) -> NoReturn:
    """A service the test needs (PostgreSQL, Redis, `chroma run`, the browser) is missing: skip with the reason,
    or with CI=true fail with it, so that CI cannot pass by skipping the tests that need a service."""
    if in_ci():
        pytest.fail(
            f"{why}; CI=true runs every service-backed test, so this one fails instead of skipping",
            pytrace=False,
        )
    pytest.skip(why, allow_module_level=True)


def import_or_unavailable(name: str, why: str) -> ModuleType:
    """`pytest.importorskip`, but failing under CI=true (see `unavailable`)."""
    try:
        return importlib.import_module(name)
    except ImportError:
        unavailable(why)


@dataclass(frozen=True)
class PostgresServer:
    """A reachable PostgreSQL server; tests get a fresh schema each (search_path set per connection)."""

    url: URL

    @property
    def conninfo(self) -> str:
        return self.url.set(drivername="postgresql").render_as_string(hide_password=False)

    def execute(self, sql: str) -> None:
        import psycopg

        with psycopg.connect(self.conninfo, autocommit=True, connect_timeout=5) as conn:
            conn.execute(sql)  # type: ignore[arg-type]  # built from our own identifiers only

    def create_schema(self, name: str) -> str:
        self.execute(f'CREATE SCHEMA "{name}"')
        return name

    def drop_schema(self, name: str) -> None:
        self.execute(f'DROP SCHEMA IF EXISTS "{name}" CASCADE')

    def create_database(self, name: str) -> str:
        """A fresh database on this server; returns its SQLAlchemy URL."""
        self.execute(f'CREATE DATABASE "{name}"')
        return self.url.set(database=name).render_as_string(hide_password=False)

    def drop_database(self, name: str) -> None:
        self.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')

    def url_for_schema(self, schema: str) -> str:
        url = self.url.update_query_dict({"options": f"-csearch_path={schema}"})
        return url.render_as_string(hide_password=False)


def postgres_server(url: str | None) -> tuple[PostgresServer | None, str]:
    """The server at `url` (default: the local one) when it answers, else None and why not."""
    target = make_url(url or LOCAL_POSTGRES)
    try:
        import psycopg
    except ImportError:
        return None, "psycopg is not installed (pip install 'psycopg[binary]')"
    server = PostgresServer(target)
    try:
        with psycopg.connect(server.conninfo, connect_timeout=3) as conn:
            conn.execute("SELECT 1")
    except psycopg.Error as exc:
        where = target.render_as_string(hide_password=True)
        return (
            None,
            f"PostgreSQL at {where} is unreachable ({type(exc).__name__}); set SEVLN_TEST_DATABASE_URL",
        )
    return server, ""


class ChromaServer:
    """`chroma run --path <dir>` on a free loopback port, for as long as the context lasts."""

    def __init__(self, path: Path, *, port: int | None = None) -> None:
        self.path = path
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.process: subprocess.Popen[bytes] | None = None
        self.log = path.parent / f"chroma-{self.port}.log"

    def start(self, timeout: float = 60.0) -> ChromaServer:
        exe = chroma_executable()
        if exe is None:
            raise RuntimeError("the chroma CLI (from the chromadb package) was not found")
        self.path.mkdir(parents=True, exist_ok=True)
        with self.log.open("ab") as log:
            self.process = subprocess.Popen(
                [exe, "run", "--path", str(self.path), "--host", "127.0.0.1", "--port", str(self.port)],
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(
                    f"chroma run exited with {self.process.returncode}: {self.log.read_text()}"
                )
            try:
                if httpx.get(f"{self.url}/api/v2/heartbeat", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        self.stop()
        raise RuntimeError(f"chroma run did not answer on {self.url} within {timeout:.0f} s")

    def stop(self) -> None:
        if self.process is None or self.process.poll() is not None:
            return
        self.process.terminate()
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(timeout=10)

    def reset(self) -> None:
        """Delete every collection (tests run one at a time against one server)."""
        import chromadb
        from chromadb.config import Settings as ChromaSettings

        client = chromadb.HttpClient(
            host="127.0.0.1", port=self.port, settings=ChromaSettings(anonymized_telemetry=False)
        )
        for collection in client.list_collections():
            client.delete_collection(collection.name)
