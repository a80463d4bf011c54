"""Schemathesis over the live contract: every operation of openapi/openapi.json, called with an admin key against
the real app behind uvicorn, never answers 5xx (`not_a_server_error`). The import endpoint gets JSON Lines
bodies: experiences near and far from the schema, other JSON values and lines that are not JSON."""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
import uvicorn
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from schemathesis.checks import not_a_server_error

from app.main import create_app
from bench.processes import SOURCE_ROOT, free_port
from tests import house
from tests.service import make_settings, strong_key

ADMIN_KEY = strong_key("admin-key")
ADMIN = {"Authorization": f"Bearer {ADMIN_KEY}"}
# Examples per operation; SCHEMATHESIS_EXAMPLES=200 SCHEMATHESIS_COVERAGE=1 makes a deeper (minutes-long) run.
EXAMPLES = int(os.environ.get("SCHEMATHESIS_EXAMPLES", "15"))

_json = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3),
    max_leaves=8,
)
_experience = st.fixed_dictionaries(
    {
        # empty ids included: the import validates each line with the public schema (a 422 naming the line)
        "id": st.text(min_size=0, max_size=80) | st.integers(),
        "landmarks": st.lists(st.text(max_size=30), max_size=4) | _json,
        "instruction": st.text(max_size=60) | _json,
    },
    optional={
        "version": st.integers(min_value=-5, max_value=2**40) | _json,
        "status": st.sampled_from(["active", "quarantined", "archived", "bogus"]),
        "environment_id": st.none() | st.text(max_size=300),
        "source_session_id": st.none() | st.text(max_size=80),
        "metadata": st.dictionaries(st.text(max_size=8), _json, max_size=3) | _json,
        "outcome": st.none() | st.dictionaries(st.sampled_from(["sr", "spl", "ne"]), st.floats()),
        "decisions": st.lists(_json, max_size=2),
        "lessons": st.lists(_json, max_size=2),
        "scenes": st.lists(_json, max_size=2),
        "revised": st.none() | _json,
        "created_at": st.sampled_from(["2026-12-15T04:31:28Z", "yesterday", ""]) | st.datetimes().map(str),
        "updated_at": st.sampled_from(["2026-12-15T04:31:28Z", "not a time"]),
    },
)
_line = (
    _experience.map(json.dumps)
    | _json.map(json.dumps)
    | st.text(max_size=40).map(lambda t: t.replace("\n", " "))
)
json_lines = st.lists(_line, max_size=4).map(lambda lines: "\n".join(lines).encode())
schemathesis.openapi.media_type("application/x-ndjson", json_lines)

# The coverage phase (boundary values of every field, hundreds of cases for the larger bodies) takes minutes
# on this machine; the fuzzing phase's examples keep the run under a minute.
COVERAGE = os.environ.get("SCHEMATHESIS_COVERAGE") == "1"
CONFIG = schemathesis.Config.from_dict({"phases": {"coverage": {"enabled": COVERAGE}}})
schema = schemathesis.openapi.from_path(SOURCE_ROOT / "openapi" / "openapi.json", config=CONFIG)


class ThreadedServer:
    """uvicorn in a thread of its own (Schemathesis' test functions are synchronous)."""

    def __init__(self, app: Any) -> None:
        self.port = free_port()
        self.server = uvicorn.Server(
            uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning", access_log=False)
        )
        self.thread = threading.Thread(target=self.server.run, name="schemathesis-server", daemon=True)

    def __enter__(self) -> str:
        self.thread.start()
        deadline = time.monotonic() + 120
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.05)
        return f"http://127.0.0.1:{self.port}"

    def __exit__(self, *_exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=60)


@pytest.fixture(scope="module")
def live_url(embedder: Any, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The real app (SQLite, Chroma, the embedded worker) with one admin key, and some data to find."""
    import httpx

    var_dir: Path = tmp_path_factory.mktemp("schemathesis") / "var"
    app = create_app(
        make_settings(var_dir, api_keys=f"{ADMIN_KEY}:admin", rate_limit="off"), embedder=embedder
    )
    with ThreadedServer(app) as url:
        with httpx.Client(base_url=url, headers=ADMIN) as client:
            client.put("/v1/environments/house", json=house.environment()).raise_for_status()
            made = client.post(
                "/v1/sessions", json={"instruction": house.INSTRUCTION, "environment_id": "house"}
            )
            made.raise_for_status()
            step = {"step_index": 0, "observation": house.observation("hall0")}
            client.post(f"/v1/sessions/{made.json()['id']}/steps", json=step).raise_for_status()
            body = {"landmarks": ["sofa"], "instruction": "walk to the sofa"}
            client.post("/v1/experiences", json=body).raise_for_status()
        yield url


@schema.parametrize()
@settings(
    max_examples=EXAMPLES,
    deadline=None,
    suppress_health_check=list(HealthCheck),
    derandomize=True,  # the same examples every run: a 5xx found is found again
)
def test_no_operation_answers_5xx(case: schemathesis.Case, live_url: str) -> None:
    case.call_and_validate(base_url=live_url, headers=ADMIN, checks=[not_a_server_error], timeout=30)
