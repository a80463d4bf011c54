"""SIGTERM on a real `sevln serve`: in-flight requests finish, one longer than SEVLN_SHUTDOWN_GRACE_S is cut off
so the process exits within the grace, and the embedded worker hands its running reflection back (queued, no
lease) so another worker takes it at once instead of after the lease expires."""

from __future__ import annotations

import asyncio
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from bench.fake_llm import FakeLLMServer
from bench.processes import SOURCE_ROOT, free_port
from tests import house

pytestmark = pytest.mark.slow  # slow: real processes, a browser or real stores, seconds each

GRACE_S = 4
LLM_DELAY_MS = 5000  # every LLM call: the decision of the one step, then the reflection SIGTERM interrupts


def _serve(var_dir: Path, llm: FakeLLMServer, port: int, log: Path) -> subprocess.Popen[bytes]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SEVLN_")}
    env.update(
        SEVLN_VAR_DIR=str(var_dir),
        SEVLN_EMBEDDER_PROCESSES="0",
        SEVLN_LLM_BASE_URL=llm.base_url,
        SEVLN_LLM_MODEL="fake",
        SEVLN_SHUTDOWN_GRACE_S=str(GRACE_S),
        SEVLN_WORKER_POLL_S="0.2",
        OMP_NUM_THREADS="1",
        MKL_NUM_THREADS="1",
        TOKENIZERS_PARALLELISM="false",
        PYTHONPATH=str(SOURCE_ROOT),
    )
    cmd = [sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--log-level", "warning"]
    with log.open("wb") as out:
        return subprocess.Popen(cmd, cwd=SOURCE_ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)


async def _wait_ready(url: str, proc: subprocess.Popen[bytes], log: Path) -> None:
    deadline = time.monotonic() + 180
    async with httpx.AsyncClient(base_url=url) as client:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise AssertionError(f"sevln serve exited:\n{log.read_text()[-3000:]}")
            try:
                if (await client.get("/healthz", timeout=2)).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            await asyncio.sleep(0.3)
    raise AssertionError(f"sevln serve did not start:\n{log.read_text()[-3000:]}")


async def test_sigterm_drains_requests_and_hands_the_running_job_back(tmp_path: Path) -> None:
    var_dir, port, log = tmp_path / "var", free_port(), tmp_path / "serve.log"
    with FakeLLMServer(delay_ms=LLM_DELAY_MS, stop_at=1) as llm:
        proc = _serve(var_dir, llm, port, log)
        try:
            url = f"http://127.0.0.1:{port}"
            await _wait_ready(url, proc, log)
            async with httpx.AsyncClient(base_url=url, timeout=60) as client:
                made = await client.post(
                    "/v1/sessions", json={"instruction": house.INSTRUCTION, "config": {"policy": "llm"}}
                )
                assert made.status_code == 201, made.text
                sid = made.json()["id"]
                step = {"step_index": 0, "observation": house.observation("hall0")}
                assert (await client.post(f"/v1/sessions/{sid}/steps", json=step)).status_code == 200
                finished = await client.post(f"/v1/sessions/{sid}/finish", json={})
                assert finished.status_code == 202, finished.text
                job_id = finished.json()["reflection_job"]["id"]
                for _ in range(100):  # the reflection is running: its LLM call takes LLM_DELAY_MS
                    if (await client.get(f"/v1/jobs/{job_id}")).json()["status"] == "running":
                        break
                    await asyncio.sleep(0.05)
                short = asyncio.create_task(client.get(f"/v1/jobs/{job_id}", params={"wait_s": 2}))
                long = asyncio.create_task(client.get(f"/v1/jobs/{job_id}", params={"wait_s": 30}))
                await asyncio.sleep(0.5)
                proc.send_signal(signal.SIGTERM)
                sent = time.monotonic()

                answered = await short  # in flight when SIGTERM came: it still gets its answer
                assert answered.status_code == 200 and answered.json()["status"] == "running"
                cut = await long  # would outlive the grace: cut off at SEVLN_SHUTDOWN_GRACE_S, and told so
                assert cut.status_code == 503 and cut.json()["error"] == "Unavailable", cut.text
                assert "shutting down" in cut.json()["detail"] and cut.headers["retry-after"] == "1"
            code = await asyncio.to_thread(proc.wait, 60)
            took = time.monotonic() - sent
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    # uvicorn re-raises the SIGTERM it handled once it is done, so the process ends "killed by SIGTERM"
    assert code in (0, -signal.SIGTERM), log.read_text()[-3000:]
    assert GRACE_S - 1 < took < GRACE_S + 6, f"exited {took:.1f} s after SIGTERM"
    with sqlite3.connect(var_dir / "sevln.db") as db:
        status, leased_by, lease_until, attempts = db.execute(
            "SELECT status, leased_by, lease_until, attempts FROM jobs WHERE id = ?", (job_id,)
        ).fetchone()
    # handed back: queued with no lease, so the next worker leases it at once (not after SEVLN_JOB_LEASE_S)
    assert (status, leased_by, lease_until, attempts) == ("queued", None, None, 1)


def _seconds(value: str) -> float:
    assert value.endswith("s") and value[:-1].isdigit(), value
    return float(value[:-1])


def test_compose_gives_every_service_more_than_its_drain_before_sigkill() -> None:
    """compose's default stop timeout (10 s) is shorter than the drain; each service of ours sets its own."""
    import yaml

    from app.bootstrap import WORKER_GRACE_S
    from app.settings import Settings

    services = yaml.safe_load((SOURCE_ROOT / "docker-compose.yml").read_text())["services"]
    drain = Settings(_env_file=None).shutdown_grace_s  # type: ignore[call-arg]
    assert _seconds(services["api"]["stop_grace_period"]) > drain + 5
    assert _seconds(services["worker"]["stop_grace_period"]) >= 20
    # the embedded default also stops its worker, which waits at most WORKER_GRACE_S for a write in flight
    assert _seconds(services["sevln"]["stop_grace_period"]) > drain + WORKER_GRACE_S
