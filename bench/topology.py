"""The scaled deployment as local processes, for benchmarks: two API processes (uvicorn), one `sevln worker`,
a `chroma run` server, a fresh database on a PostgreSQL server and one database number of a Redis server.

    with ScaledTopology(Path("out/topology")) as topo:
        ...  # topo.api_urls, topo.database_url, topo.conninfo

The first API migrates the fresh database, so the second starts only once the first answers /readyz; `start`
returns once the worker has polled the queue (arq's health-check key is in Redis), so a benchmark's first jobs
do not wait for the worker's start-up (tens of seconds on a small, busy machine). Everything
is stopped in reverse order on exit and the database is dropped (`DROP DATABASE ... WITH (FORCE)`); the logs of
every process stay in `<out>/logs`.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path
from types import TracebackType
from typing import IO

import httpx
from sqlalchemy.engine import URL, make_url

from bench.processes import SOURCE_ROOT, chroma_executable, free_port, uvicorn_command

LOCAL_POSTGRES = "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"
DEFAULT_REDIS = "redis://127.0.0.1:6379/12"


def conninfo_of(url: str | URL) -> str:
    """A psycopg connection string for a SQLAlchemy URL (postgresql+psycopg://... → postgresql://...)."""
    return (
        make_url(str(url) if isinstance(url, URL) else url)
        .set(drivername="postgresql")
        .render_as_string(hide_password=False)
    )


def missing_requirements(postgres_url: str = LOCAL_POSTGRES, redis_url: str = DEFAULT_REDIS) -> str | None:
    """Why the topology cannot start here (PostgreSQL, Redis or the chroma CLI missing), or None."""
    try:
        import psycopg
    except ImportError:
        return "psycopg is not installed (pip install 'psycopg[binary]')"
    try:
        with psycopg.connect(conninfo_of(postgres_url), connect_timeout=3) as conn:
            conn.execute("SELECT 1")
    except psycopg.Error as exc:
        where = make_url(postgres_url).render_as_string(hide_password=True)
        return f"PostgreSQL at {where} is unreachable ({type(exc).__name__})"
    if chroma_executable() is None:
        return "the chroma CLI (from the chromadb package) is not installed"
    try:
        import redis
    except ImportError:
        return "the redis package is not installed"
    client = redis.Redis.from_url(redis_url, socket_connect_timeout=2)
    try:
        client.ping()
    except redis.exceptions.RedisError as exc:
        return f"Redis at {redis_url} is unreachable ({exc})"
    finally:
        client.close()
    return None


class ScaledTopology:
    """Two APIs, one worker, Chroma, a fresh PostgreSQL database and a flushed Redis database, as processes.

    `embedder_processes` sets SEVLN_EMBEDDER_PROCESSES for the API and worker processes (None: the service's
    own default); `torch_threads` sets OMP_NUM_THREADS/MKL_NUM_THREADS for them (0: torch's default);
    `extra_env` is added last to every service process's environment.
    """

    def __init__(
        self,
        out_dir: Path,
        *,
        postgres_url: str = LOCAL_POSTGRES,
        redis_url: str = DEFAULT_REDIS,
        apis: int = 2,
        embedder_processes: int | None = None,
        torch_threads: int = 1,
        extra_env: dict[str, str] | None = None,
        startup_timeout_s: float = 240.0,
    ) -> None:
        if apis < 1:
            raise ValueError("the topology needs at least one API process")
        self.out_dir = out_dir.resolve()
        self.logs = self.out_dir / "logs"
        self.server_url = make_url(postgres_url)
        self.redis_url = redis_url
        self.apis = apis
        self.embedder_processes = embedder_processes
        self.torch_threads = torch_threads
        self.extra_env = dict(extra_env or {})
        self.startup_timeout_s = startup_timeout_s
        self.db_name = f"sevln_load_{uuid.uuid4().hex[:10]}"
        self.database_url = self.server_url.set(database=self.db_name).render_as_string(hide_password=False)
        self.api_urls: list[str] = []
        self.chroma_url = ""
        self.env: dict[str, str] = {}
        self._api_procs: list[subprocess.Popen[bytes]] = []
        self._chroma: subprocess.Popen[bytes] | None = None
        self._worker: subprocess.Popen[bytes] | None = None
        self._log_files: list[IO[bytes]] = []
        self._db_created = False

    @property
    def conninfo(self) -> str:
        """psycopg connection string of the benchmark's own database."""
        return conninfo_of(self.database_url)

    # -- pieces -------------------------------------------------------------------------------------------
    def _admin(self, sql: str) -> None:
        import psycopg

        with psycopg.connect(conninfo_of(self.server_url), autocommit=True, connect_timeout=5) as conn:
            conn.execute(sql)  # type: ignore[arg-type]  # built from our own identifiers only

    def _flush_redis(self) -> None:
        import redis

        client = redis.Redis.from_url(self.redis_url, socket_connect_timeout=2)
        try:
            client.flushdb()
        finally:
            client.close()

    def _spawn(self, name: str, cmd: list[str], env: dict[str, str] | None) -> subprocess.Popen[bytes]:
        log = (self.logs / f"{name}.log").open("ab")
        self._log_files.append(log)
        return subprocess.Popen(cmd, cwd=SOURCE_ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)

    def _log_tail(self, name: str, chars: int = 3000) -> str:
        path = self.logs / f"{name}.log"
        return path.read_text(errors="replace")[-chars:] if path.exists() else ""

    def _wait_http(self, name: str, url: str, proc: subprocess.Popen[bytes]) -> None:
        deadline = time.monotonic() + self.startup_timeout_s
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise RuntimeError(f"{name} exited with code {proc.returncode}:\n{self._log_tail(name)}")
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(url, timeout=2.0).status_code == 200:
                    return
            time.sleep(0.3)
        raise RuntimeError(
            f"{name} did not answer {url} within {self.startup_timeout_s:g} s:\n{self._log_tail(name)}"
        )

    def _service_env(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("SEVLN_") or k == "SEVLN_DATA_DIR"}
        env.update(
            SEVLN_DATABASE_URL=self.database_url,
            SEVLN_CHROMA_URL=self.chroma_url,
            SEVLN_QUEUE_URL=self.redis_url,
            SEVLN_EVENTS_URL=self.redis_url,
            SEVLN_EMBEDDED_WORKER="false",
            SEVLN_RATE_LIMIT="off",  # every robot of a run is one loopback client: never throttle it
            # the benchmark is the servers' only, trusted client, as for bench.server.EmbeddedServer: its robots'
            # reference paths are self_reported, and a run learns from them as the in-process mode does
            SEVLN_EXPERIENCE_ADMISSION="open",
            SEVLN_VAR_DIR=str(self.out_dir / "var"),
            HF_HUB_OFFLINE=env.get("HF_HUB_OFFLINE", "1"),
            TOKENIZERS_PARALLELISM="false",
        )
        if self.embedder_processes is not None:
            env["SEVLN_EMBEDDER_PROCESSES"] = str(self.embedder_processes)
        if self.torch_threads > 0:
            env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = str(self.torch_threads)
        env.update(self.extra_env)
        return env

    def start_worker(self, *, wait: bool = True) -> subprocess.Popen[bytes]:
        """Start (or restart, after it died) the worker process; with `wait`, until it polls the queue."""
        if self._worker is not None and self._worker.poll() is None:
            return self._worker
        self._clear_worker_health()
        self._worker = self._spawn("worker", [sys.executable, "-m", "app.cli", "worker"], self.env)
        if wait:
            self._wait_worker(self._worker)
        return self._worker

    def _health_key(self) -> str:
        from arq.constants import health_check_key_suffix

        from app.services.jobs.queues import QUEUE_NAME

        return QUEUE_NAME + health_check_key_suffix

    def _clear_worker_health(self) -> None:
        import redis

        client = redis.Redis.from_url(self.redis_url, socket_connect_timeout=2)
        try:
            client.delete(self._health_key())
        finally:
            client.close()

    def _wait_worker(self, proc: subprocess.Popen[bytes]) -> None:
        """Until arq's health-check key appears: the worker has opened its resources and polled the queue
        once (otherwise the first jobs of a benchmark would wait for the worker's start-up)."""
        import redis

        client = redis.Redis.from_url(self.redis_url, socket_connect_timeout=2)
        deadline = time.monotonic() + self.startup_timeout_s
        try:
            while time.monotonic() < deadline:
                if proc.poll() is not None:
                    raise RuntimeError(
                        f"the worker exited with code {proc.returncode}:\n{self._log_tail('worker')}"
                    )
                if client.exists(self._health_key()):
                    return
                time.sleep(0.3)
        finally:
            client.close()
        raise RuntimeError(
            f"the worker did not poll the queue within {self.startup_timeout_s:g} s:\n{self._log_tail('worker')}"
        )

    # -- lifecycle ----------------------------------------------------------------------------------------
    def start(self) -> ScaledTopology:
        self.logs.mkdir(parents=True, exist_ok=True)
        try:
            self._flush_redis()
            self._admin(f'CREATE DATABASE "{self.db_name}"')
            self._db_created = True
            exe = chroma_executable()
            if exe is None:
                raise RuntimeError("the chroma CLI (from the chromadb package) was not found")
            port = free_port()
            self.chroma_url = f"http://127.0.0.1:{port}"
            chroma_dir = self.out_dir / "chroma"
            chroma_dir.mkdir(parents=True, exist_ok=True)
            self._chroma = self._spawn(
                "chroma",
                [exe, "run", "--path", str(chroma_dir), "--host", "127.0.0.1", "--port", str(port)],
                None,
            )
            self._wait_http("chroma", f"{self.chroma_url}/api/v2/heartbeat", self._chroma)
            self.env = self._service_env()
            for i in range(1, self.apis + 1):  # API 1 migrates the fresh database before the next starts
                port = free_port()
                name = f"api{i}"
                proc = self._spawn(name, uvicorn_command(port), self.env)
                self._api_procs.append(proc)
                url = f"http://127.0.0.1:{port}"
                self._wait_http(name, f"{url}/readyz", proc)
                self.api_urls.append(url)
            self.start_worker()
        except BaseException:
            self.stop()
            raise
        return self

    def check_alive(self) -> list[str]:
        """The service processes that have exited, with their exit codes (empty while all run)."""
        dead = []
        named: list[tuple[str, subprocess.Popen[bytes] | None]] = [
            (f"api{i}", p) for i, p in enumerate(self._api_procs, 1)
        ]
        named += [("worker", self._worker), ("chroma", self._chroma)]
        for name, proc in named:
            if proc is not None and proc.poll() is not None:
                dead.append(f"{name} exited with code {proc.returncode}")
        return dead

    @staticmethod
    def _stop(proc: subprocess.Popen[bytes] | None) -> None:
        if proc is None or proc.poll() is not None:
            return
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)

    def stop(self) -> None:
        """Stop the worker, the APIs (last started first), Chroma; drop the database; flush Redis."""
        worker, self._worker = self._worker, None
        self._stop(worker)
        while self._api_procs:
            self._stop(self._api_procs.pop())
        chroma, self._chroma = self._chroma, None
        self._stop(chroma)
        try:
            if self._db_created:
                self._db_created = False
                self._admin(f'DROP DATABASE IF EXISTS "{self.db_name}" WITH (FORCE)')
        finally:
            with contextlib.suppress(Exception):
                self._flush_redis()
            while self._log_files:
                self._log_files.pop().close()

    def __enter__(self) -> ScaledTopology:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()
