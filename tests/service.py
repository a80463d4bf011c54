"""Running the real app in a test: settings isolated from the environment, the lifespan, an in-process client."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import httpx
from fastapi import FastAPI

from app.settings import Settings

AppFactory = Callable[..., FastAPI]
SqlUrlFor = Callable[[Path], "str | None"]


def make_settings(var_dir: Path, **overrides: Any) -> Settings:
    """Settings isolated from the environment and any .env file."""
    # Tests send many requests without a key on purpose (the access matrix): the limit on them per address is
    # off unless a test sets it (tests/api/test_limits.py).
    values: dict[str, Any] = {
        "var_dir": var_dir,
        "worker_poll_s": 0.05,
        "job_lease_s": 30.0,
        "auth_failure_limit": "off",
    }
    values.update(overrides)
    return Settings(_env_file=None, **values)  # type: ignore[call-arg]


@asynccontextmanager
async def running(app: FastAPI, headers: dict[str, str] | None = None) -> AsyncIterator[httpx.AsyncClient]:
    """The app with its lifespan started, and an httpx client talking to it in-process."""
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test", headers=headers) as client:
            yield client


async def wait_job(
    client: httpx.AsyncClient, job_id: str, timeout: float = 20.0, headers: dict[str, str] | None = None
) -> dict[str, Any]:
    """Poll GET /v1/jobs/{id} until done or failed."""
    deadline = asyncio.get_running_loop().time() + timeout
    while True:
        job = (await client.get(f"/v1/jobs/{job_id}", headers=headers)).json()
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


def resources_of(client: httpx.AsyncClient) -> Any:
    """The lifespan's resources of the app behind an in-process client (from `running`)."""
    return client._transport.app.state.resources  # type: ignore[attr-defined]


KEY_PADDING = "-padded-to-thirty-two-characters"


def strong_key(name: str) -> str:
    """A bootstrap key that reads as `name` and is long enough for SEVLN_API_KEYS (at least 32 characters)."""
    return name + KEY_PADDING


def bootstrap_keys(grants: str) -> str:
    """SEVLN_API_KEYS for `name:role[@fleet],...`, each key the `strong_key` of its name."""
    return ",".join(
        f"{strong_key(name)}:{grant}" for name, grant in (item.split(":", 1) for item in grants.split(","))
    )
