"""Fixtures of the dashboard's browser tests: a real server with keys, robots, headless Chromium."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.dashboard.harness import KEYS, Robots, Server, chromium, missing_browser
from tests.servers import unavailable

# Test instrumentation only: remembers every WebSocket the page opens, so a test can drop them (a network
# failure that Chromium's offline emulation does not cause on loopback).
TRACK_SOCKETS = """
(() => {
  const Native = window.WebSocket;
  window.__sockets = [];
  window.WebSocket = class extends Native {
    constructor(...args) { super(...args); window.__sockets.push(this); }
  };
})();
"""


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    why = missing_browser()
    if why:
        unavailable(why)
    with chromium() as b:
        yield b


@pytest.fixture(scope="module")
def server(browser: Any, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    var = tmp_path_factory.mktemp("dashboard-var")
    with Server(var_dir=var, log_path=Path(var) / "server.log") as srv:
        yield srv


@pytest.fixture(scope="module")
def robots(server: Server) -> Iterator[Robots]:
    bots = Robots(server.url, KEYS["robot"])
    bots.register_all()
    yield bots
    bots.close()


@pytest.fixture
def page(browser: Any) -> Iterator[Any]:
    """A fresh browser context (empty cache and sessionStorage); fails the test on a script error."""
    context = browser.new_context(viewport={"width": 1300, "height": 900})
    context.add_init_script(TRACK_SOCKETS)
    pg = context.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    pg.set_default_timeout(15_000)
    yield pg
    context.close()
    assert not errors, f"script errors in the page: {errors}"
