"""The all-sessions stream over the tail: a replay (`after_id`) is read page by page, without a live
subscription during the bulk of it, and joins the live stream with no gap and no repeat."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.services.events import repository as events_repo
from app.services.events import service as events_service
from tests import house
from tests.service import AppFactory


def _session_with_steps(tc: TestClient, steps: int) -> str:
    resp = tc.post("/v1/sessions", json={"instruction": house.INSTRUCTION, "environment_id": "house"})
    assert resp.status_code == 201
    sid = resp.json()["id"]
    vp = "hall0"
    for i in range(steps):
        step = tc.post(
            f"/v1/sessions/{sid}/steps", json={"step_index": i, "observation": house.observation(vp)}
        )
        assert step.status_code == 200, step.text
        vp = step.json()["action"].get("viewpoint_id", vp)
    return sid


def _stored_ids(tc: TestClient) -> list[int]:
    resources: Any = tc.app.state.resources  # type: ignore[attr-defined]

    async def read() -> list[int]:
        async with resources.db() as db:
            return [row.id for row in await events_repo.after_id(db, 0, 100_000)]

    return tc.portal.call(read)  # type: ignore[union-attr]


def test_a_replay_of_every_session_is_paged_and_joins_the_live_stream(
    app_factory: AppFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(events_service, "REPLAY_BATCH", 3)
    pages: list[tuple[int, int]] = []  # (rows read, live subscribers at the time)
    real_after_id = events_repo.after_id

    with TestClient(app_factory(embedded_worker=False)) as tc:
        bus = tc.app.state.resources.bus  # type: ignore[attr-defined]

        async def counting_after_id(db: Any, event_id: int, limit: int = 1000, **kw: Any) -> Any:
            rows = await real_after_id(db, event_id, limit, **kw)
            if limit == events_service.REPLAY_BATCH:  # a replay's page (not this test's own reads)
                pages.append((len(rows), bus.subscriber_count))
            return rows

        monkeypatch.setattr(events_repo, "after_id", counting_after_id)
        tc.put("/v1/environments/house", json=house.environment())
        for steps in (2, 3, 1):
            _session_with_steps(tc, steps)
        history = _stored_ids(tc)
        assert len(history) >= 9
        with tc.websocket_connect("/v1/events?after_id=2") as ws:
            replayed = [ws.receive_json() for _ in range(len(history) - 2)]
            assert [m["id"] for m in replayed] == history[2:]  # every stored event after 2, in order
            assert all(n <= 3 for n, _ in pages) and len(pages) >= 3  # pages of REPLAY_BATCH rows
            assert pages[0][1] == 0  # the bulk of the replay holds no live subscription (no backlog)
            live_sid = _session_with_steps(tc, 1)
            live = [ws.receive_json() for _ in range(2)]
            assert [(m["session_id"], m["type"]) for m in live] == [
                (live_sid, "session.created"),
                (live_sid, "step.decided"),
            ]
            assert [m["id"] for m in replayed + live] == _stored_ids(tc)[2:]  # no gap, no repeat


def test_a_live_stream_starts_at_the_tail_and_a_reconnect_with_after_id_misses_nothing(
    app_factory: AppFactory,
) -> None:
    with TestClient(app_factory(embedded_worker=False)) as tc:
        tc.put("/v1/environments/house", json=house.environment())
        _session_with_steps(tc, 1)
        with tc.websocket_connect("/v1/events") as ws:
            sid = _session_with_steps(tc, 2)
            first = [ws.receive_json() for _ in range(3)]
        assert [(m["session_id"], m["type"]) for m in first] == [
            (sid, "session.created"),
            (sid, "step.decided"),
            (sid, "step.decided"),
        ]
        _session_with_steps(tc, 1)  # while disconnected
        with tc.websocket_connect(f"/v1/events?after_id={first[-1]['id']}") as ws:
            _session_with_steps(tc, 1)
            resumed = [ws.receive_json() for _ in range(4)]
        stored = _stored_ids(tc)
        assert [m["id"] for m in first + resumed] == stored[stored.index(first[0]["id"]) :]
