"""POST /v1/experiences/import: streamed, byte-counted (chunked bodies too), validated line by line with the
public schema, applied in batches under the index's write size, resumable by sending the file again."""

from __future__ import annotations

import json
from collections.abc import AsyncIterator
from typing import Any

import httpx
import pytest

from tests.service import AppFactory, error_of, resources_of, running

JSONL = {"content-type": "application/x-ndjson"}


def _line(i: int, **extra: Any) -> dict[str, Any]:
    return {
        "id": f"exp_imp_{i:05d}",
        "landmarks": ["sofa", f"lamp{i}"],
        "instruction": f"Walk past the sofa to lamp {i}.",
        "version": 1,
        "created_at": f"2026-12-01T00:00:{i % 60:02d}Z",
        "updated_at": f"2026-12-01T00:00:{i % 60:02d}Z",
        **extra,
    }


def _file(lines: list[dict[str, Any]]) -> bytes:
    return "".join(json.dumps(x) + "\n" for x in lines).encode()


async def _chunked(data: bytes, size: int = 1000) -> AsyncIterator[bytes]:
    """The body as a chunked upload (no Content-Length), cut in the middle of lines."""
    for start in range(0, len(data), size):
        yield data[start : start + size]


async def _count(client: httpx.AsyncClient) -> int:
    total, cursor = 0, None
    while True:
        params: dict[str, Any] = {"limit": 500, **({"cursor": cursor} if cursor else {})}
        page = (await client.get("/v1/experiences", params=params)).json()
        total += len(page["items"])
        cursor = page["next_cursor"]
        if not cursor:
            return total


async def test_a_chunked_import_is_applied_in_batches_each_index_write_bounded(
    app_factory: AppFactory,
) -> None:
    data = _file([_line(i) for i in range(23)])
    async with running(app_factory(import_batch=5)) as client:
        index = resources_of(client).index
        sizes: list[int] = []
        real = index.upsert

        def upsert(experiences: Any, vectors: Any) -> None:
            sizes.append(len(experiences))
            real(experiences, vectors)

        index.upsert = upsert
        resp = await client.post(
            "/v1/experiences/import?keep_status=true", content=_chunked(data, 97), headers=JSONL
        )
        assert resp.status_code == 200, resp.text
        assert resp.json() == {"created": 23, "updated": 0, "skipped": 0}
        assert sizes == [5, 5, 5, 5, 3]
        assert index.count() == 23 and await _count(client) == 23
        got = (await client.get("/v1/experiences/exp_imp_00007")).json()
        assert (
            got["instruction"] == "Walk past the sofa to lamp 7."
            and got["created_at"] == "2026-12-01T00:00:07Z"
        )
        history = (await client.get("/v1/experiences/exp_imp_00007/history")).json()
        assert [h["action"] for h in history] == ["imported"]


async def test_a_bad_line_stops_the_import_there_and_a_fixed_file_resumes(app_factory: AppFactory) -> None:
    lines = [_line(i) for i in range(12)]
    lines[8]["id"] = (
        "x" * 65
    )  # over the contract's 64 characters: a 422 naming the line, not a database error
    async with running(app_factory(import_batch=5)) as client:
        resp = await client.post(
            "/v1/experiences/import?keep_status=true", content=_chunked(_file(lines)), headers=JSONL
        )
        assert resp.status_code == 422 and error_of(resp) == "ValidationError"
        detail = resp.json()["detail"]
        assert detail.startswith("Line 9: id: String should have at most 64 characters.")
        assert "The 8 lines before it were applied (created 8, updated 0, skipped 0)." in detail
        assert await _count(client) == 8

        lines[8]["id"] = "exp_imp_00008"
        again = await client.post(
            "/v1/experiences/import?keep_status=true", content=_file(lines), headers=JSONL
        )
        assert again.json() == {"created": 4, "updated": 0, "skipped": 8}
        assert await _count(client) == 12 and resources_of(client).index.count() == 12


@pytest.mark.parametrize(
    ("line", "says"),
    [
        (b"{not json", "Line 3: not a JSON object."),
        (b"[1, 2]", "Line 3: not a JSON object."),
        (
            json.dumps({"id": "exp_a", "instruction": " "}).encode(),
            "Line 3: the instruction must not be empty",
        ),
        (
            json.dumps(_line(1, version=0)).encode(),
            "Line 3: version: Input should be greater than or equal to 1",
        ),
        (
            json.dumps(_line(1, landmarks=["x" * 201])).encode(),
            "Line 3: landmarks: each landmark must be 1 to 200",
        ),
        (
            json.dumps(_line(1, outcome={"sr": "NaN"})).encode(),
            "Line 3: outcome: outcome values must be finite",
        ),
        (json.dumps(_line(0)).encode(), "Line 3: experience exp_imp_00000 appears twice in the file."),
        (b"\xff\xfe not utf-8", "Line 3: not a JSON object."),
    ],
)
async def test_each_kind_of_bad_line_is_a_422_that_names_it(
    client: httpx.AsyncClient, line: bytes, says: str
) -> None:
    body = _file([_line(0)]) + b"\n" + line + b"\n" + _file([_line(2)])
    resp = await client.post("/v1/experiences/import?keep_status=true", content=body, headers=JSONL)
    assert resp.status_code == 422, resp.text
    assert resp.json()["detail"].startswith(says), resp.json()["detail"]
    assert await _count(client) == 1  # the line before the bad one, and nothing after it


async def test_a_line_longer_than_the_body_limit_is_named(app_factory: AppFactory) -> None:
    async with running(app_factory(max_body_bytes=2048)) as client:
        long = json.dumps(_line(1, metadata={"pad": "p" * 3000})).encode()
        resp = await client.post(
            "/v1/experiences/import?keep_status=true",
            content=_chunked(_file([_line(0)]) + long),
            headers=JSONL,
        )
        assert resp.status_code == 422
        assert resp.json()["detail"].startswith("Line 2 is longer than 2048 bytes. The 1 line before it was")


async def test_a_chunked_body_past_the_import_limit_is_413_and_resumes_under_a_larger_one(
    app_factory: AppFactory,
) -> None:
    data = _file([_line(i) for i in range(20)])
    limit = len(data) // 2
    async with running(app_factory(max_import_bytes=limit, import_batch=4)) as client:
        resp = await client.post(
            "/v1/experiences/import?keep_status=true", content=_chunked(data, 200), headers=JSONL
        )
        assert resp.status_code == 413 and error_of(resp) == "PayloadTooLarge"
        assert f"larger than {limit} bytes (SEVLN_MAX_IMPORT_BYTES)" in resp.json()["detail"]
        applied = await _count(client)
        assert 0 < applied < 20 and applied % 4 == 0  # whole batches only
        assert f"The {applied} lines before the import stopped were applied" in resp.json()["detail"]

        declared = await client.post(
            "/v1/experiences/import?keep_status=true", content=data, headers=JSONL
        )  # Content-Length
        assert declared.status_code == 413 and "nothing was applied" in declared.json()["detail"]
        assert await _count(client) == applied

    async with running(app_factory(import_batch=4)) as client:
        resp = await client.post(
            "/v1/experiences/import?keep_status=true", content=_chunked(data), headers=JSONL
        )
        assert resp.json() == {"created": 20 - applied, "updated": 0, "skipped": applied}
        assert resources_of(client).index.count() == 20


async def test_newer_versions_update_older_and_equal_are_skipped_in_one_file(
    client: httpx.AsyncClient,
) -> None:
    await client.post(
        "/v1/experiences/import?keep_status=true",
        content=_file([_line(i, version=2) for i in range(3)]),
        headers=JSONL,
    )
    mixed = [
        _line(0, version=1, instruction="older"),
        _line(1, version=2),
        _line(2, version=3, instruction="newer"),
    ]
    resp = await client.post(
        "/v1/experiences/import?keep_status=true", content=_chunked(_file(mixed), 50), headers=JSONL
    )
    assert resp.json() == {"created": 0, "updated": 1, "skipped": 2}
    assert (await client.get("/v1/experiences/exp_imp_00000")).json()[
        "instruction"
    ] == "Walk past the sofa to lamp 0."
    newer = (await client.get("/v1/experiences/exp_imp_00002")).json()
    assert newer["instruction"] == "newer" and newer["version"] == 3
    history = (await client.get("/v1/experiences/exp_imp_00002/history")).json()
    assert [(h["action"], h["version"]) for h in history] == [("imported", 2), ("imported", 3)]
    assert history[1]["changes"]["instruction"] == {"from": "Walk past the sofa to lamp 2.", "to": "newer"}


async def test_an_import_larger_than_the_request_body_limit_is_counted_by_its_own(
    app_factory: AppFactory,
) -> None:
    """SEVLN_MAX_BODY_BYTES and SEVLN_MAX_SMALL_BODY_BYTES bound every other body; the import streams past them,
    bounded by SEVLN_MAX_IMPORT_BYTES."""
    data = _file([_line(i) for i in range(30)])
    async with running(app_factory(max_body_bytes=1024, max_small_body_bytes=1024, import_batch=8)) as client:
        assert len(data) > 1024
        resp = await client.post(
            "/v1/experiences/import?keep_status=true", content=_chunked(data, 300), headers=JSONL
        )
        assert resp.status_code == 200 and resp.json()["created"] == 30
        other = await client.post("/v1/experiences/search", content=b'{"query": "' + b"x" * 2000 + b'"}')
        assert other.status_code == 413 and error_of(other) == "PayloadTooLarge"


async def test_an_export_filter_holding_a_nul_is_a_422_before_the_stream_starts(
    app_factory: AppFactory,
) -> None:
    async with running(app_factory()) as client:
        resp = await client.get("/v1/experiences/export", params={"environment_id": "scan\x00"})
        assert resp.status_code == 422 and error_of(resp) == "ValidationError"
        assert "NUL" in resp.json()["detail"]


async def test_an_import_is_admitted_by_the_fleet_unless_the_admin_keeps_the_files_status(
    app_factory: AppFactory,
) -> None:
    """A file's `status: active` and `server_scored` provenance are its sender's word: under `verified` every
    imported line lands quarantined with its provenance marked imported (so none is retrieved), unless the
    admin restores a file with ?keep_status=true; each history row says which."""
    claimed = {"outcome": "server_scored", "feedback_text": False}
    lines = [_line(i, status="active", metadata={"provenance": claimed}) for i in range(3)]
    async with running(app_factory()) as client:
        resp = await client.post("/v1/experiences/import", content=_file(lines[:2]), headers=JSONL)
        assert resp.status_code == 200 and resp.json()["created"] == 2
        kept = await client.post(
            "/v1/experiences/import?keep_status=true", content=_file(lines[2:]), headers=JSONL
        )
        assert kept.status_code == 200 and kept.json()["created"] == 1
        admitted = [(await client.get(f"/v1/experiences/exp_imp_{i:05d}")).json() for i in range(3)]
        assert [e["status"] for e in admitted] == ["quarantined", "quarantined", "active"]
        assert admitted[0]["metadata"]["provenance"] == {
            **claimed,
            "fleet": None,
            "key": None,
            "imported": True,
        }
        assert admitted[2]["metadata"]["provenance"] == claimed  # kept as the file gives it
        assert resources_of(client).index.count() == 1  # only the kept active one can be retrieved
        history = [(await client.get(f"/v1/experiences/exp_imp_{i:05d}/history")).json() for i in (0, 2)]
        assert [h[0]["changes"]["import"] for h in history] == [{"keep_status": False}, {"keep_status": True}]


async def test_an_import_past_the_fleets_experience_quota_is_refused_with_what_was_applied(
    app_factory: AppFactory,
) -> None:
    async with running(app_factory(quota_experiences=4, import_batch=3)) as client:
        resp = await client.post(
            "/v1/experiences/import", content=_file([_line(i) for i in range(6)]), headers=JSONL
        )
        assert resp.status_code == 409 and error_of(resp) == "QuotaExceeded", resp.text
        assert "experience quota" in resp.json()["detail"]
        assert "(created 3, updated 0, skipped 0)" in resp.json()["detail"]
        assert await _count(client) == 3
        one = {"landmarks": ["sofa"], "instruction": "Walk to the sofa."}
        assert (await client.post("/v1/experiences", json=one)).status_code == 201  # the fourth fits
        full = await client.post("/v1/experiences", json=one)
        assert full.status_code == 409 and error_of(full) == "QuotaExceeded"
        assert "holds 4 experiences, its quota of 4" in full.json()["detail"]
