"""What the dashboard's browser tests and the screenshot script share: a real server (uvicorn, embedded
SQLite + Chroma, optionally with keys), robots driving synthetic episodes over HTTP from a background event loop,
and headless Chromium driven by Playwright (Debian's /usr/bin/chromium; `playwright install` is never run)."""

from __future__ import annotations

import asyncio
import os
import shutil
import sqlite3
import threading
from collections.abc import Coroutine, Iterator
from concurrent.futures import Future
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import httpx

from app.sim.synthetic import SyntheticWorld
from app.sim.world import Episode
from bench.http_robot import HttpRobot
from bench.server import EmbeddedServer
from tests.robot import drive, register
from tests.service import KEY_PADDING

T = TypeVar("T")
CHROMIUM = Path(os.environ.get("SEVLN_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
AXE = Path(__file__).with_name("vendor") / "axe.min.js"
# SEVLN_API_KEYS refuses keys shorter than 32 characters
KEYS = {role: f"{role}-secret{KEY_PADDING}" for role in ("robot", "viewer", "admin")}
WORLD = SyntheticWorld(seed=5, houses=2)


def missing_browser() -> str | None:
    """Why the browser tests cannot run here (None when they can)."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "the playwright package is not installed (pip install -e '.[dev]')"
    if not (CHROMIUM.is_file() and os.access(CHROMIUM, os.X_OK)) and shutil.which("chromium") is None:
        return (
            f"Chromium is not installed at {CHROMIUM} (scripts/install.sh installs Debian's chromium package)"
        )
    return None


def chromium_path() -> str:
    return str(CHROMIUM if CHROMIUM.is_file() else shutil.which("chromium"))


class Server(EmbeddedServer):
    """`sevln serve`'s app as a uvicorn child on a free loopback port, with its own var dir, and with the keys
    of KEYS unless `open_mode` (then no keys: everyone is admin)."""

    def __init__(self, *, open_mode: bool = False, **kwargs: Any) -> None:
        kwargs.setdefault("embedder_processes", 0)
        super().__init__(**kwargs)
        self.open_mode = open_mode

    def environment(self, var_dir: Path) -> dict[str, str]:
        env = super().environment(var_dir)
        if not self.open_mode:
            env["SEVLN_API_KEYS"] = ",".join(f"{key}:{role}" for role, key in KEYS.items())
        self.sqlite_path = var_dir / "sevln.db"
        return env

    def sql(self, statement: str, *params: Any) -> list[tuple[Any, ...]]:
        """Rows of a query against the server's own SQLite file (read-only)."""
        with sqlite3.connect(f"file:{self.sqlite_path}?mode=ro", uri=True) as db:
            return db.execute(statement, params).fetchall()

    def client(self, role: str = "admin") -> httpx.Client:
        headers = {} if self.open_mode else {"Authorization": f"Bearer {KEYS[role]}"}
        return httpx.Client(base_url=self.url, headers=headers, timeout=30.0)


class Robots:
    """Robots on an event loop of their own (a thread), so a synchronous test can drive them step by step or
    run many at once while the browser looks on."""

    def __init__(self, base_url: str, api_key: str | None, world: SyntheticWorld = WORLD) -> None:
        self.world = world
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="robots", daemon=True)
        self.thread.start()
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.client: httpx.AsyncClient = self.run(self._client(base_url, headers))
        self.robot = HttpRobot(self.client, world)

    @staticmethod
    async def _client(base_url: str, headers: dict[str, str]) -> httpx.AsyncClient:
        limits = httpx.Limits(max_connections=128, max_keepalive_connections=128)
        return httpx.AsyncClient(base_url=base_url, headers=headers, timeout=120.0, limits=limits)

    def run(self, coro: Coroutine[Any, Any, T], timeout: float = 300.0) -> T:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def submit(self, coro: Coroutine[Any, Any, T]) -> Future[T]:
        return asyncio.run_coroutine_threadsafe(coro, self.loop)

    def episodes(self, n: int, split: str = "synthetic:test") -> list[Episode]:
        return self.world.episodes(split, limit=n)

    def register_all(self) -> None:
        for scan in self.world.scans():
            self.run(register(self.client, self.world, scan))

    def episode(self, episode: Episode, *, reflect: bool = True) -> tuple[dict[str, Any], dict[str, Any]]:
        """Drive a whole episode, finish it with its reference path and wait for the reflection job."""
        return self.run(self.episode_async(episode, reflect=reflect))

    async def episode_async(
        self, episode: Episode, *, reflect: bool = True
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        session, _steps, _trajectory = await drive(self.client, self.world, episode)
        finish = await self.robot.finish(session["id"], {"reference_path": episode.path})
        job: dict[str, Any] = {}
        if reflect and finish and finish.get("reflection_job"):
            job = await self.robot.wait_job(finish["reflection_job"]["id"], 60.0)
        return session, job

    def close(self) -> None:
        try:
            self.run(self.client.aclose(), timeout=10)
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(timeout=10)


class Stepper:
    """One robot stepping one episode when told to, so a test can look at the page between steps."""

    def __init__(self, robots: Robots, episode: Episode, metadata: dict[str, Any] | None = None) -> None:
        self.robots = robots
        self.episode = episode
        body = {
            "instruction": episode.instruction,
            "environment_id": episode.scan,
            "external_id": episode.id,
            "metadata": metadata or {},
        }
        self.session: dict[str, Any] = robots.run(robots.robot.create_session(body))
        self.here = episode.start
        self.heading = episode.heading
        self.steps: list[dict[str, Any]] = []
        self.trajectory = [self.here]
        self.done = False

    @property
    def id(self) -> str:
        return str(self.session["id"])

    def step(self) -> dict[str, Any]:
        assert not self.done, "the episode is over"
        obs = self.robots.robot.observations.encode(self.episode.scan, self.here, self.heading)
        step = self.robots.run(self.robots.robot.post_step(self.id, len(self.steps), obs))
        self.steps.append(step)
        if step["action"]["type"] == "move":
            nxt = str(step["action"]["viewpoint_id"])
            self.heading = self.robots.world.heading_after_move(self.episode.scan, self.here, nxt)
            self.here = nxt
            self.trajectory.append(nxt)
        self.done = bool(step["done"])
        return step

    def finish(self) -> dict[str, Any]:
        finish = self.robots.run(self.robots.robot.finish(self.id, {"reference_path": self.episode.path}))
        assert finish is not None
        return finish


@contextmanager
def chromium() -> Iterator[Any]:
    """A headless Chromium (Playwright's sync API)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()


def sign_in(page: Any, base_url: str, key: str | None, hash_: str = "#/sessions") -> None:
    """Open the dashboard; enter `key` in its form when it asks for one."""
    page.goto(f"{base_url}/dashboard/{hash_}")
    if key is not None:
        page.get_by_label("API key", exact=True).fill(key)
        page.get_by_role("button", name="Use this key").click()
    page.locator("#who .role").wait_for()


def run_axe(page: Any) -> list[dict[str, Any]]:
    """axe-core's violations of serious or critical impact on the page as it is now."""
    if not page.evaluate("() => typeof window.axe !== 'undefined'"):
        page.evaluate(AXE.read_text(encoding="utf-8"))  # evaluate is not bound by the page's CSP
    result = page.evaluate(
        "async () => (await axe.run(document, {resultTypes: ['violations']})).violations"
        ".map(v => ({id: v.id, impact: v.impact, help: v.help,"
        " nodes: v.nodes.slice(0, 5).map(n => n.target.join(' ') + ': ' + n.failureSummary)}))"
    )
    return [v for v in result if v["impact"] in ("serious", "critical")]
