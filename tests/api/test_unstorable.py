"""Values PostgreSQL refuses but the schema lets through (a NUL character in any text, an experience id over
its column's 64 characters) are the request's fault: 422 `ValidationError` with a sentence, not a 500. Found
by schemathesis and a probe of every text parameter on PostgreSQL; SQLite stores them, so this runs there only."""

from __future__ import annotations

import json
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests import house
from tests.servers import PostgresServer
from tests.service import AppFactory, SqlUrlFor, error_of, running

NUL_SENTENCE = "A text of the request holds a NUL character (\\u0000), which the database cannot store."


@pytest.fixture
def sql_url_for(postgres: PostgresServer) -> Iterator[SqlUrlFor]:
    """PostgreSQL only: SQLite stores NUL characters and long ids as they are."""
    schema = postgres.create_schema(f"t_{uuid.uuid4().hex[:16]}")
    yield lambda _var_dir: postgres.url_for_schema(schema)
    postgres.drop_schema(schema)


async def test_a_nul_character_anywhere_is_a_422(app_factory: AppFactory, var_dir: Path) -> None:
    async with running(app_factory()) as client:
        await client.put("/v1/environments/house", json=house.environment())
        for method, url, body in [
            ("GET", "/v1/sessions/ses_a%00b", None),
            ("GET", "/v1/sessions?environment_id=%00", None),
            ("GET", "/v1/experiences?landmark=so%00fa", None),
            ("GET", "/v1/jobs/job_%00", None),
            ("GET", "/v1/environments/house%00", None),
            ("PUT", "/v1/environments/ho%00use", house.environment()),
            ("POST", "/v1/sessions", {"instruction": "go to the\u0000 kitchen"}),
            ("POST", "/v1/experiences", {"landmarks": ["so\u0000fa"], "instruction": "walk to the sofa"}),
        ]:
            resp = await client.request(method, url, json=body)
            assert resp.status_code == 422, (method, url, resp.text)
            assert error_of(resp) == "ValidationError"
            assert resp.json()["detail"] == NUL_SENTENCE
        page = (await client.get("/v1/sessions")).json()
        assert page["items"] == []  # the refused session was not half-created


async def test_an_imported_id_over_64_characters_is_a_422(app_factory: AppFactory) -> None:
    line = json.dumps({"id": "x" * 65, "landmarks": ["sofa"], "instruction": "walk to the sofa"})
    async with running(app_factory()) as client:
        resp = await client.post(
            "/v1/experiences/import", content=line.encode(), headers={"content-type": "application/x-ndjson"}
        )
        assert resp.status_code == 422, resp.text
        assert error_of(resp) == "ValidationError"
        assert (await client.get("/v1/experiences")).json()["items"] == []
