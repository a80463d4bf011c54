"""Operations: probes, metrics, body limit, the schema file, and migrations matching the models."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import httpx
import pytest

from app.cli import OPENAPI_PATH, render_openapi
from tests import house
from tests.service import AppFactory, error_of, resources_of, running

REPO = Path(__file__).resolve().parents[2]


async def test_health_ready_and_metrics(client: httpx.AsyncClient) -> None:
    assert (await client.get("/healthz")).json() == {"status": "ok"}
    ready = await client.get("/readyz")
    assert ready.status_code == 200 and ready.json()["checks"]["worker"] == "ok"
    sid = (await client.post("/v1/sessions", json={"instruction": house.INSTRUCTION})).json()["id"]
    await client.post(
        f"/v1/sessions/{sid}/steps", json={"step_index": 0, "observation": house.observation("hall0")}
    )
    text = (await client.get("/metrics")).text
    assert 'sevln_steps_total{policy="builtin"} 1.0' in text
    assert (
        'sevln_http_requests_total{method="POST",route="/v1/sessions/{session_id}/steps",status="200"} 1.0'
        in text
    )
    assert "sevln_step_overhead_seconds_count 1.0" in text


async def test_readyz_reports_a_broken_index(
    client: httpx.AsyncClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    resources = resources_of(client)

    def broken() -> int:
        raise ConnectionError("chroma is down")

    monkeypatch.setattr(resources.index, "count", broken)
    resp = await client.get("/readyz")
    assert resp.status_code == 503 and resp.json()["error"] == "NotReady"
    # named by type only: the probe is unauthenticated, exception text can carry hosts and credentials
    assert resp.json()["checks"]["index"] == "unavailable (ConnectionError)"
    assert "chroma is down" not in resp.text


async def test_retrieval_failure_degrades_to_zero_shot(
    client: httpx.AsyncClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    resources = resources_of(client)

    def broken(*_a: Any) -> list[Any]:
        raise ConnectionError("chroma is down")

    monkeypatch.setattr(resources.index, "query", broken)
    resp = await client.post("/v1/sessions", json={"instruction": house.INSTRUCTION})
    assert resp.status_code == 201 and resp.json()["experiences"] == []
    assert "zero-shot" in resp.json()["retrieval_note"]
    search = await client.post("/v1/experiences/search", json={"query": "kitchen"})
    assert search.status_code == 503 and error_of(search) == "Unavailable"


async def test_oversized_body_is_413(app_factory: AppFactory) -> None:
    async with running(app_factory(max_small_body_bytes=4096)) as client:
        resp = await client.post("/v1/sessions", json={"instruction": "go " * 2000})
        assert resp.status_code == 413 and error_of(resp) == "PayloadTooLarge"


def test_openapi_file_is_current() -> None:
    committed = (REPO / OPENAPI_PATH).read_text()
    assert committed == render_openapi(), "openapi/openapi.json is stale: run `sevln export-openapi`"


def test_openapi_has_every_contract_route() -> None:
    import json

    paths = json.loads(render_openapi())["paths"]
    expected = {
        ("post", "/v1/sessions"),
        ("get", "/v1/sessions"),
        ("get", "/v1/sessions/{session_id}"),
        ("post", "/v1/sessions/{session_id}/steps"),
        ("post", "/v1/sessions/{session_id}/finish"),
        ("get", "/v1/sessions/{session_id}/map"),
        ("get", "/v1/jobs/{job_id}"),
        ("put", "/v1/environments/{environment_id}"),
        ("get", "/v1/environments/{environment_id}"),
        ("get", "/v1/experiences"),
        ("post", "/v1/experiences"),
        ("get", "/v1/experiences/{experience_id}"),
        ("patch", "/v1/experiences/{experience_id}"),
        ("delete", "/v1/experiences/{experience_id}"),
        ("get", "/v1/experiences/{experience_id}/history"),
        ("post", "/v1/experiences/search"),
        ("get", "/v1/experiences/export"),
        ("post", "/v1/experiences/import"),
        ("get", "/healthz"),
        ("get", "/readyz"),
        ("get", "/metrics"),
    }
    assert expected <= {(m, p) for p, ops in paths.items() for m in ops}


def test_a_token_is_redacted_by_its_decoded_name_in_any_case_and_position() -> None:
    """The server reads `token` after percent-decoding the query, so the log must too: `%74oken=` is `token=`."""
    from app.observability import redact

    assert redact("GET /v1/events?%74oken=s3cret HTTP/1.1") == "GET /v1/events?%74oken=[redacted] HTTP/1.1"
    assert redact("/v1/events?after_id=4&TOKEN=s3cret&x=1") == "/v1/events?after_id=4&TOKEN=[redacted]&x=1"
    assert redact("/v1/events?after_id=4&t%6Fk%65n=s3cret") == "/v1/events?after_id=4&t%6Fk%65n=[redacted]"
    assert redact("/v1/x?api_key=s3cret&key=s3cret") == "/v1/x?api_key=[redacted]&key=[redacted]"
    assert redact('"/v1/events?token=s3cret"') == '"/v1/events?token=[redacted]"'
    # the other parameters are kept as they are, even ones whose name merely contains a token's
    kept = "/v1/events?after_id=4&tokens=3&monkey=1&sort=token"
    assert redact(kept) == kept


def test_websocket_tokens_never_reach_the_server_log(app_factory: AppFactory, caplog: Any) -> None:
    """uvicorn logs a WebSocket handshake's path with its query; the `token=` value is redacted on the way."""
    import logging

    app_factory()  # creating an app attaches the filter to uvicorn's loggers
    with (
        caplog.at_level(logging.INFO, logger="uvicorn.error"),
        caplog.at_level(logging.INFO, "uvicorn.access"),
    ):
        logging.getLogger("uvicorn.error").info(
            '%s - "WebSocket %s" [accepted]', "127.0.0.1:5555", "/v1/events?token=s3cret-key&after_id=4"
        )
        logging.getLogger("uvicorn.access").info('"GET /dashboard?token=another HTTP/1.1" 200')
        logging.getLogger("uvicorn.access").info(
            '%s - "%s %s HTTP/%s" %d',
            "127.0.0.1:5555",
            "GET",
            "/v1/events?after_id=1&%74oken=encoded",
            "1.1",
            101,
        )
    text = caplog.text
    assert "s3cret-key" not in text and "another" not in text and "encoded" not in text
    assert "/v1/events?after_id=1&%74oken=[redacted]" in text
    assert "/v1/events?token=[redacted]&after_id=4" in text and "?token=[redacted] HTTP/1.1" in text
