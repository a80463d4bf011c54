"""WebSocket streams: replay from SQL after `after_seq` (or `after_id`), then live from the bus."""

from __future__ import annotations

import asyncio
from typing import Annotated

from fastapi import APIRouter, Query, WebSocket
from starlette.websockets import WebSocketDisconnect, WebSocketState

from app.api.auth import authenticate, authorize, bearer_token
from app.api.deps import Resources
from app.api.errors import ServiceError
from app.api.events.bus import Subscription
from app.api.events.service import to_message
from app.db.repositories import events as events_repo
from app.db.repositories import sessions as sessions_repo

router = APIRouter(tags=["events"])
REPLAY_BATCH = 500
CLOSE_CODES = {401: 4401, 403: 4403, 404: 4404}
TOO_SLOW = 1013


async def _authorize(websocket: WebSocket, token: str | None) -> bool:
    resources: Resources = websocket.app.state.resources
    try:
        principal = authenticate(
            resources.settings, token or bearer_token(websocket.headers.get("authorization"))
        )
        authorize(principal, frozenset({"viewer"}))
    except ServiceError as exc:
        await websocket.close(code=CLOSE_CODES.get(exc.status_code, 4400), reason=exc.detail[:120])
        return False
    return True


async def _watch_disconnect(websocket: WebSocket, sub: Subscription, resources: Resources) -> None:
    """Read (and ignore) client frames until it goes away, then end the subscription."""
    try:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                break
    finally:
        resources.bus.unsubscribe(sub)


async def _pump(
    websocket: WebSocket, sub: Subscription, resources: Resources, *, session_id: str | None, last: int
) -> None:
    """Send live messages; fill gaps of a session stream from SQL; stop when the subscription ends."""
    while True:
        message = await sub.queue.get()
        if message is None or sub.overflowed or sub.closed.is_set():
            return
        if session_id is None:
            if message["id"] <= last:
                continue
            await websocket.send_json(message)
            continue
        if message["seq"] <= last:
            continue
        if message["seq"] > last + 1:
            last = await _replay_session(websocket, resources, session_id, last)
            if message["seq"] <= last:
                continue
        await websocket.send_json(message)
        last = message["seq"]


async def _replay_session(websocket: WebSocket, resources: Resources, session_id: str, last: int) -> int:
    while True:
        async with resources.db() as db:
            rows = await events_repo.after_seq(db, session_id, last, REPLAY_BATCH)
        for row in rows:
            await websocket.send_json(to_message(row))
            last = row.seq
        if len(rows) < REPLAY_BATCH:
            return last


async def _replay_all(websocket: WebSocket, resources: Resources, last: int) -> int:
    while True:
        async with resources.db() as db:
            rows = await events_repo.after_id(db, last, REPLAY_BATCH)
        for row in rows:
            await websocket.send_json(to_message(row))
            last = row.id
        if len(rows) < REPLAY_BATCH:
            return last


async def _serve(websocket: WebSocket, session_id: str | None, after: int | None) -> None:
    resources: Resources = websocket.app.state.resources
    sub = resources.bus.subscribe(session_id)
    resources.metrics.ws_subscribers.inc()
    watcher: asyncio.Task[None] | None = None
    try:
        await websocket.accept()
        watcher = asyncio.create_task(_watch_disconnect(websocket, sub, resources))
        if session_id is not None:
            last = await _replay_session(websocket, resources, session_id, after or 0)
        elif after is not None:
            last = await _replay_all(websocket, resources, after)
        else:
            async with resources.db() as db:
                last = await events_repo.max_id(db)
        await _pump(websocket, sub, resources, session_id=session_id, last=last)
        if sub.overflowed and websocket.client_state == WebSocketState.CONNECTED:
            await websocket.close(code=TOO_SLOW, reason="too slow: reconnect with after_seq to catch up")
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        resources.bus.unsubscribe(sub)
        resources.metrics.ws_subscribers.dec()
        if watcher is not None:
            watcher.cancel()


@router.websocket("/v1/sessions/{session_id}/events")
async def session_events(
    websocket: WebSocket,
    session_id: str,
    after_seq: Annotated[int, Query(ge=0)] = 0,
    token: str | None = None,
) -> None:
    """Events of one session with seq > after_seq, then live ones."""
    if not await _authorize(websocket, token):
        return
    resources: Resources = websocket.app.state.resources
    async with resources.db() as db:
        exists = await sessions_repo.get(db, session_id) is not None
    if not exists:
        await websocket.close(code=4404, reason=f"There is no session {session_id}.")
        return
    await _serve(websocket, session_id, after_seq)


@router.websocket("/v1/events")
async def all_events(
    websocket: WebSocket,
    after_id: Annotated[int | None, Query(ge=0)] = None,
    token: str | None = None,
) -> None:
    """Live events of all sessions; with `after_id` (an extension) first those with a larger global id."""
    if not await _authorize(websocket, token):
        return
    await _serve(websocket, None, after_id)
