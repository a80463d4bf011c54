"""Event streams over WebSockets (replay then live), and a slow subscriber never blocking a robot."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from tests import house
from tests.service import AppFactory, resources_of, running


def _step(index: int, vp: str = "hall0") -> dict[str, Any]:
    return {"step_index": index, "observation": house.observation(vp)}


def _session(tc: TestClient) -> str:
    tc.put("/v1/environments/house", json=house.environment())
    resp = tc.post("/v1/sessions", json={"instruction": house.INSTRUCTION, "environment_id": "house"})
    assert resp.status_code == 201
    return resp.json()["id"]


def _walk(tc: TestClient, sid: str, steps: int) -> None:
    vp = "hall0"
    for i in range(steps):
        resp = tc.post(f"/v1/sessions/{sid}/steps", json=_step(i, vp))
        assert resp.status_code == 200, resp.text
        action = resp.json()["action"]
        vp = action.get("viewpoint_id", vp)


def test_session_stream_replays_after_seq_then_goes_live(app_factory: AppFactory) -> None:
    with TestClient(app_factory()) as tc:
        sid = _session(tc)
        _walk(tc, sid, 2)
        with tc.websocket_connect(f"/v1/sessions/{sid}/events?after_seq=0") as ws:
            replay = [ws.receive_json() for _ in range(3)]
            assert [(m["seq"], m["type"]) for m in replay] == [
                (1, "session.created"),
                (2, "step.decided"),
                (3, "step.decided"),
            ]
            assert all(m["session_id"] == sid and m["ts"] for m in replay)
            assert replay[1]["data"]["step_index"] == 0 and "action" in replay[1]["data"]
            tc.post(f"/v1/sessions/{sid}/finish", json={"reference_path": house.REFERENCE})
            live = [ws.receive_json() for _ in range(2)]
            assert [(m["seq"], m["type"]) for m in live] == [(4, "session.stopped"), (5, "session.finished")]
            later = [ws.receive_json()["type"] for _ in range(3)]
            assert later[:2] == ["reflection.started", "reflection.done"]
        with tc.websocket_connect(f"/v1/sessions/{sid}/events?after_seq=3") as ws:
            assert ws.receive_json()["seq"] == 4


def test_global_stream_sees_every_session(app_factory: AppFactory) -> None:
    with TestClient(app_factory()) as tc:
        first = _session(tc)
        with tc.websocket_connect("/v1/events") as ws:
            second = _session(tc)
            tc.post(f"/v1/sessions/{first}/steps", json=_step(0))
            got = [ws.receive_json() for _ in range(2)]
            assert [(m["session_id"], m["type"]) for m in got] == [
                (second, "session.created"),
                (first, "step.decided"),
            ]
        with tc.websocket_connect("/v1/events?after_id=0") as ws:
            assert ws.receive_json()["session_id"] == first


def test_stream_of_unknown_session_is_closed(app_factory: AppFactory) -> None:
    with (
        TestClient(app_factory()) as tc,
        pytest.raises(WebSocketDisconnect) as info,
        tc.websocket_connect("/v1/sessions/nope/events") as ws,
    ):
        ws.receive_json()
    assert info.value.code == 4404


async def test_a_subscriber_that_never_reads_does_not_slow_steps(app_factory: AppFactory) -> None:
    async with running(app_factory(ws_queue_size=1)) as client:
        resources = resources_of(client)
        stuck = resources.bus.subscribe()
        await client.put("/v1/environments/house", json=house.environment())
        sid = (await client.post("/v1/sessions", json={"instruction": house.INSTRUCTION})).json()["id"]
        resp = await asyncio.wait_for(client.post(f"/v1/sessions/{sid}/steps", json=_step(0)), 10)
        assert resp.status_code == 200
        assert stuck.overflowed and resources.bus.subscriber_count == 0
        text = (await client.get("/metrics")).text
        assert "sevln_ws_dropped_total 1.0" in text
