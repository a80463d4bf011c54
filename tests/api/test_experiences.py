"""Experience curation: CRUD with history, statuses that hide from retrieval, search, export/import round trip.

Each test runs against a Chroma PersistentClient under var_dir and against a `chroma run` server (HttpClient)."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from bench.processes import chroma_executable
from tests.servers import ChromaServer, unavailable
from tests.service import AppFactory, error_of, resources_of, running


@pytest.fixture(scope="module")
def chroma_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ChromaServer]:
    if chroma_executable() is None:
        unavailable("the chroma CLI (from the chromadb package) is not installed")
    server = ChromaServer(tmp_path_factory.mktemp("chroma-server") / "data").start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(params=["persistent", "server"])
def chroma_url(request: pytest.FixtureRequest) -> str | None:
    """None: a PersistentClient under var_dir; else the URL of a `chroma run` server emptied for this test."""
    if request.param == "persistent":
        return None
    server: ChromaServer = request.getfixturevalue("chroma_server")
    server.reset()
    return server.url


def _body(i: int, landmarks: list[str], **extra: Any) -> dict[str, Any]:
    return {
        "landmarks": landmarks,
        "instruction": f"Instruction {i}: go past the {' and the '.join(landmarks)}.",
        "decisions": [
            {
                "step_index": 0,
                "viewpoint_id": "a",
                "thinking": "t",
                "planning": "p",
                "action": {"type": "move", "viewpoint_id": "b"},
            }
        ],
        "revised": {
            "step_index": 0,
            "thinking": "better",
            "planning": "plan",
            "action": {"type": "stop"},
            "reason": "the goal was already reached",
        },
        "outcome": {"ne": 4.2, "sr": 0.0},
        "environment_id": "envA" if i % 2 else "envB",
        **extra,
    }


async def _create(client: httpx.AsyncClient, i: int, landmarks: list[str], **extra: Any) -> dict[str, Any]:
    resp = await client.post("/v1/experiences", json=_body(i, landmarks, **extra))
    assert resp.status_code == 201, resp.text
    return resp.json()


async def _search(client: httpx.AsyncClient, landmarks: list[str], k: int = 5) -> list[dict[str, Any]]:
    resp = await client.post("/v1/experiences/search", json={"query": "", "landmarks": landmarks, "k": k})
    assert resp.status_code == 200, resp.text
    return resp.json()


async def test_create_get_patch_delete_with_history(client: httpx.AsyncClient) -> None:
    exp = await _create(client, 1, ["sofa", "stairs"], id="exp_manual_1")
    assert exp["id"] == "exp_manual_1" and exp["version"] == 1 and exp["status"] == "active"
    assert (await client.get("/v1/experiences/exp_manual_1")).json() == exp
    dup = await client.post("/v1/experiences", json=_body(1, ["sofa"], id="exp_manual_1"))
    assert dup.status_code == 409 and error_of(dup) == "Conflict"

    patched = await client.patch(
        "/v1/experiences/exp_manual_1", json={"landmarks": ["bathtub"], "version": 1}
    )
    assert patched.status_code == 200 and patched.json()["version"] == 2
    stale = await client.patch("/v1/experiences/exp_manual_1", json={"status": "archived", "version": 1})
    assert stale.status_code == 409 and error_of(stale) == "VersionMismatch"
    noop = await client.patch("/v1/experiences/exp_manual_1", json={"landmarks": ["bathtub"]})
    assert noop.json()["version"] == 2
    status = await client.patch("/v1/experiences/exp_manual_1", json={"status": "quarantined"})
    assert status.json()["status"] == "quarantined" and status.json()["version"] == 3

    assert (await client.delete("/v1/experiences/exp_manual_1")).status_code == 204
    assert (await client.get("/v1/experiences/exp_manual_1")).status_code == 404
    assert (await client.delete("/v1/experiences/exp_manual_1")).status_code == 404

    history = (await client.get("/v1/experiences/exp_manual_1/history")).json()
    assert [(h["action"], h["version"]) for h in history] == [
        ("created", 1),
        ("updated", 2),
        ("status", 3),
        ("deleted", 3),
    ]
    assert history[1]["changes"] == {"landmarks": {"from": ["sofa", "stairs"], "to": ["bathtub"]}}
    assert all(h["actor"] == "admin:open" and h["at"] for h in history)
    assert (await client.get("/v1/experiences/never/history")).status_code == 404


async def test_invalid_experiences_are_rejected(client: httpx.AsyncClient) -> None:
    body = _body(1, ["sofa"])
    body["revised"]["action"] = {"type": "move"}
    resp = await client.post("/v1/experiences", json=body)
    assert resp.status_code == 422 and "viewpoint_id" in resp.json()["detail"]
    resp = await client.post("/v1/experiences", json={**_body(1, ["sofa"]), "instruction": ""})
    assert resp.status_code == 422
    resp = await client.post("/v1/experiences", json={**_body(1, ["sofa"]), "status": "deleted"})
    assert resp.status_code == 422
    exp = await _create(client, 2, ["sofa"])
    resp = await client.patch(f"/v1/experiences/{exp['id']}", json={"status": None})
    assert resp.status_code == 422 and "null" in resp.json()["detail"]
    resp = await client.patch(f"/v1/experiences/{exp['id']}", json={"colour": "red"})
    assert resp.status_code == 422


async def test_quarantined_and_archived_are_never_retrieved(client: httpx.AsyncClient) -> None:
    kept = await _create(client, 1, ["fireplace", "piano"])
    hidden = await _create(client, 2, ["fireplace", "piano"])
    archived = await _create(client, 3, ["fireplace", "piano"])
    await client.patch(f"/v1/experiences/{hidden['id']}", json={"status": "quarantined"})
    await client.patch(f"/v1/experiences/{archived['id']}", json={"status": "archived"})

    hits = await _search(client, ["fireplace", "piano"])
    assert [h["experience"]["id"] for h in hits] == [kept["id"]]
    session = (
        await client.post(
            "/v1/sessions",
            json={"instruction": "Walk past the fireplace and stop at the piano.", "config": {"shots": 3}},
        )
    ).json()
    assert [e["id"] for e in session["experiences"]] == [kept["id"]]

    await client.patch(f"/v1/experiences/{hidden['id']}", json={"status": "active"})
    assert {h["experience"]["id"] for h in await _search(client, ["fireplace", "piano"])} == {
        kept["id"],
        hidden["id"],
    }


async def test_edit_re_embeds(client: httpx.AsyncClient) -> None:
    exp = await _create(client, 1, ["bathtub", "mirror"])
    await _create(client, 2, ["garage", "bicycle"])
    assert (await _search(client, ["garage", "bicycle"], k=1))[0]["experience"]["id"] != exp["id"]
    await client.patch(f"/v1/experiences/{exp['id']}", json={"landmarks": ["wine cellar", "barrel"]})
    top = (await _search(client, ["wine cellar", "barrel"], k=1))[0]
    assert top["experience"]["id"] == exp["id"] and top["similarity"] > 0.99
    assert top["experience"]["version"] == 2


async def test_list_filters_and_cursor(client: httpx.AsyncClient) -> None:
    made = [await _create(client, i, ["sofa"] if i < 3 else ["bed"]) for i in range(6)]
    await client.patch(f"/v1/experiences/{made[5]['id']}", json={"status": "archived"})
    sofa = (await client.get("/v1/experiences", params={"landmark": "Sofa"})).json()["items"]
    assert [e["id"] for e in sofa] == [e["id"] for e in made[:3]]
    env_a = (await client.get("/v1/experiences", params={"environment_id": "envA"})).json()["items"]
    assert [e["id"] for e in env_a] == [made[i]["id"] for i in (1, 3, 5)]
    archived = (await client.get("/v1/experiences", params={"status": "archived"})).json()["items"]
    assert [e["id"] for e in archived] == [made[5]["id"]]
    seen, cursor = [], None
    while True:
        page = (
            await client.get("/v1/experiences", params={"limit": 4, **({"cursor": cursor} if cursor else {})})
        ).json()
        seen += [e["id"] for e in page["items"]]
        cursor = page["next_cursor"]
        if not cursor:
            break
    assert seen == [e["id"] for e in made]
    assert (await client.get("/v1/experiences", params={"status": "deleted"})).status_code == 422


async def test_export_import_round_trip_is_lossless(
    client: httpx.AsyncClient, app_factory: AppFactory, tmp_path: Path
) -> None:
    for i in range(4):
        await _create(client, i, ["sofa", f"thing{i}"], metadata={"source": "hand", "i": i})
    one = (await client.get("/v1/experiences")).json()["items"][0]
    await client.patch(
        f"/v1/experiences/{one['id']}", json={"status": "quarantined", "instruction": "edited"}
    )
    exported = await client.get("/v1/experiences/export")
    assert exported.status_code == 200 and exported.headers["content-type"].startswith("application/x-ndjson")
    lines = exported.text.splitlines()
    assert len(lines) == 4
    original = {json.loads(line)["id"]: json.loads(line) for line in lines}

    async with running(app_factory(var_dir=tmp_path / "other")) as fresh:
        resp = await fresh.post(
            "/v1/experiences/import?keep_status=true",
            content=exported.content,
            headers={"content-type": "application/x-ndjson"},
        )
        assert resp.json() == {"created": 4, "updated": 0, "skipped": 0}
        again = await fresh.post("/v1/experiences/import?keep_status=true", content=exported.content)
        assert again.json() == {"created": 0, "updated": 0, "skipped": 4}
        copied = (await fresh.get("/v1/experiences/export")).text.splitlines()
        assert {json.loads(line)["id"]: json.loads(line) for line in copied} == original
        assert (await fresh.get(f"/v1/experiences/{one['id']}")).json()["version"] == 2
        hits = await _search(fresh, ["sofa", "thing0"], k=10)
        assert one["id"] not in {h["experience"]["id"] for h in hits} and len(hits) == 3

        newer = dict(original[one["id"]], version=3, instruction="newer text")
        resp = await fresh.post("/v1/experiences/import?keep_status=true", content=json.dumps(newer) + "\n")
        assert resp.json() == {"created": 0, "updated": 1, "skipped": 0}
        assert (await fresh.get(f"/v1/experiences/{one['id']}")).json()["instruction"] == "newer text"

        bad = await fresh.post("/v1/experiences/import?keep_status=true", content=lines[0] + "\n{not json\n")
        assert bad.status_code == 422 and bad.json()["detail"].startswith("Line 2:")
        twice = await fresh.post(
            "/v1/experiences/import?keep_status=true", content=lines[0] + "\n" + lines[0] + "\n"
        )
        assert twice.status_code == 422 and "twice" in twice.json()["detail"]


async def test_search_needs_something_to_search_for(client: httpx.AsyncClient) -> None:
    resp = await client.post("/v1/experiences/search", json={"query": " "})
    assert resp.status_code == 422 and error_of(resp) == "ValidationError"
    exp = await _create(client, 1, ["kitchen", "stove"])
    hits = (
        await client.post(
            "/v1/experiences/search", json={"query": "Go into the kitchen and stop by the stove.", "k": 3}
        )
    ).json()
    assert hits[0]["experience"]["id"] == exp["id"]


@pytest.mark.slow
async def test_reindex_rebuilds_the_vector_index_from_sql(
    app_factory: AppFactory, var_dir: Path, monkeypatch: Any
) -> None:
    from typer.testing import CliRunner

    from app.cli import cli

    async with running(app_factory()) as client:
        made = [await _create(client, i, ["sofa", f"item{i}"]) for i in range(3)]
        await client.patch(f"/v1/experiences/{made[2]['id']}", json={"status": "archived"})
        resources = resources_of(client)
        settings = resources.settings
        resources.index.clear()
        assert await _search(client, ["sofa", "item0"]) == []

    monkeypatch.setenv("SEVLN_VAR_DIR", str(var_dir))
    for name, value in (("DATABASE_URL", settings.database_url), ("CHROMA_URL", settings.chroma_url)):
        if value:
            monkeypatch.setenv(f"SEVLN_{name}", value)
    result = await asyncio.to_thread(CliRunner().invoke, cli, ["reindex"])  # the CLI runs its own event loop
    assert result.exit_code == 0, result.output
    assert "reindexed 3 experiences" in result.output

    async with running(app_factory()) as client:
        hits = await _search(client, ["sofa", "item0"], k=10)
        assert {h["experience"]["id"] for h in hits} == {made[0]["id"], made[1]["id"]}
        assert hits[0]["experience"]["id"] == made[0]["id"]
