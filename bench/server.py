"""The embedded service for a benchmark: what `sevln serve` runs (uvicorn, app.main:create_app) as a child process
on a free loopback port, with SQLite and Chroma in its own var dir."""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from types import TracebackType

import httpx

from bench.config import LLMEndpoint
from bench.processes import SOURCE_ROOT, free_port, uvicorn_command

# Settings that would point the embedded server at something other than its own fresh folder.
_SCALED = ("DATABASE_URL", "CHROMA_URL", "CHROMA_PATH", "QUEUE_URL", "EVENTS_URL", "API_KEYS", "VAR_DIR")
_LLM = ("LLM_BASE_URL", "LLM_MODEL", "LLM_API_KEY", "LLM_TIMEOUT_S", "LLM_VISION")


class EmbeddedServer:
    """A uvicorn subprocess with SQLite and Chroma under its own var dir (a temporary one unless given).

    `torch_threads` sets OMP_NUM_THREADS/MKL_NUM_THREADS for the child: on a small shared machine one thread
    per process embeds MiniLM's short batches several times faster than torch's default (measured here).
    `embedder_processes` sets SEVLN_EMBEDDER_PROCESSES (None: the server's default, worker processes).

    Every SEVLN_ setting that could reach another database, index, queue or key set is overridden with the
    embedded value, so a stray environment variable or .env file cannot send the benchmark elsewhere. The
    benchmark is the server's only, trusted client, so it admits every experience (SEVLN_EXPERIENCE_ADMISSION
    =open), as the in-process mode does: a --no-evaluator run then evolves the same way in both modes.
    """

    def __init__(
        self,
        *,
        var_dir: Path | None = None,
        llm: LLMEndpoint | None = None,
        log_path: Path | None = None,
        startup_timeout_s: float = 240.0,
        worker_poll_s: float = 0.2,
        torch_threads: int = 1,
        embedder_processes: int | None = None,
    ) -> None:
        self.var_dir = var_dir
        self.llm = llm
        self.log_path = log_path
        self.startup_timeout_s = startup_timeout_s
        self.worker_poll_s = worker_poll_s
        self.torch_threads = torch_threads
        self.embedder_processes = embedder_processes
        self.port = 0
        self._tmp: str | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._log: object | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def environment(self, var_dir: Path) -> dict[str, str]:
        """The child's environment: embedded defaults under var_dir, the LLM endpoint when given."""
        env = {k: v for k, v in os.environ.items() if not k.startswith("SEVLN_") or k == "SEVLN_DATA_DIR"}
        for name in _SCALED + _LLM:
            env[f"SEVLN_{name}"] = ""
        env.pop("SEVLN_LLM_TIMEOUT_S")
        env.pop("SEVLN_LLM_VISION")
        env["SEVLN_VAR_DIR"] = str(var_dir)
        env["SEVLN_CHROMA_PATH"] = str(var_dir / "chroma")
        env["SEVLN_WORKER_POLL_S"] = str(self.worker_poll_s)
        env["SEVLN_EMBEDDED_WORKER"] = "true"
        env["SEVLN_EXPERIENCE_ADMISSION"] = "open"
        env["SEVLN_RATE_LIMIT"] = "off"  # every robot of a run is one loopback client: never throttle it
        env.setdefault("TOKENIZERS_PARALLELISM", "false")
        if self.embedder_processes is not None:
            env["SEVLN_EMBEDDER_PROCESSES"] = str(self.embedder_processes)
        if self.torch_threads > 0:
            env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = str(self.torch_threads)
        if self.llm is not None:
            env["SEVLN_LLM_BASE_URL"] = self.llm.base_url
            env["SEVLN_LLM_MODEL"] = self.llm.model
            env["SEVLN_LLM_API_KEY"] = self.llm.api_key or ""
            env["SEVLN_LLM_TIMEOUT_S"] = str(self.llm.timeout_s)
        return env

    def start(self) -> EmbeddedServer:
        if self.var_dir is None:
            self._tmp = tempfile.mkdtemp(prefix="sevln-bench-var-")
            var_dir = Path(self._tmp)
        else:
            var_dir = self.var_dir.resolve()
            var_dir.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        cmd = uvicorn_command(self.port)
        log_path = self.log_path or var_dir / "server.log"
        log_path.parent.mkdir(parents=True, exist_ok=True)
        log = log_path.open("ab")
        self._log = log
        self.log_path = log_path
        self._proc = subprocess.Popen(
            cmd, cwd=SOURCE_ROOT, env=self.environment(var_dir), stdout=log, stderr=subprocess.STDOUT
        )
        try:
            self._wait_ready()
        except BaseException:
            self.stop()
            raise
        return self

    def _wait_ready(self) -> None:
        assert self._proc is not None
        deadline = time.monotonic() + self.startup_timeout_s
        with httpx.Client(base_url=self.url, timeout=10.0) as client:
            while time.monotonic() < deadline:
                code = self._proc.poll()
                if code is not None:
                    raise RuntimeError(f"the embedded server exited with code {code}:\n{self.log_tail()}")
                try:
                    if client.get("/readyz").status_code == 200:
                        return
                except httpx.TransportError:
                    pass
                time.sleep(0.25)
        raise RuntimeError(
            f"the embedded server was not ready in {self.startup_timeout_s:g} s:\n{self.log_tail()}"
        )

    def log_tail(self, chars: int = 4000) -> str:
        if self.log_path is None or not self.log_path.exists():
            return ""
        return self.log_path.read_text(errors="replace")[-chars:]

    def stop(self) -> None:
        proc, self._proc = self._proc, None
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
        log, self._log = self._log, None
        if log is not None:
            log.close()  # type: ignore[attr-defined]
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None

    def __enter__(self) -> EmbeddedServer:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()
