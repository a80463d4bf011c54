"""WebSocket streams: replay from SQL after `after_seq` (or `after_id`), then live from the bus."""

from __future__ import annotations

import asyncio
from collections import Counter
from collections.abc import Collection
from typing import Annotated

from fastapi import APIRouter, Query, WebSocket
from starlette.websockets import WebSocketDisconnect, WebSocketState

from app.api.auth import authenticate, authenticated, authorize, bearer_token
from app.bootstrap import Resources
from app.services.errors import ServiceError
from app.services.events.bus import Subscription
from app.services.events.service import EventService
from app.services.principal import Principal

router = APIRouter(tags=["events"])
CLOSE_CODES = {401: 4401, 403: 4403, 404: 4404}
TOO_SLOW = 1013
TOO_MANY_STREAMS = 4429


class StreamCounts:
    """How many event streams each key (each client address in open mode) has open, against
    SEVLN_WS_MAX_PER_KEY: every subscriber holds a queue and a task, so one key cannot open them without end."""

    def __init__(self) -> None:
        self._open: Counter[str] = Counter()

    def acquire(self, who: str, cap: int) -> bool:
        if self._open[who] >= cap:
            return False
        self._open[who] += 1
        return True

    def open_for(self, who: str) -> int:
        return self._open[who]

    def release(self, who: str) -> None:
        self._open[who] -= 1
        if self._open[who] <= 0:
            del self._open[who]


async def _authorize(websocket: WebSocket, token: str | None) -> Principal | None:
    """The viewer (or the fleet's admin) asking for a stream; None once the socket is closed with the reason."""
    resources: Resources = websocket.app.state.resources
    try:
        principal = authenticated(websocket.scope) or await authenticate(
            resources.settings,
            resources.fleets,
            token or bearer_token(websocket.headers.get("authorization")),
        )
        return authorize(principal, frozenset({"viewer"}))
    except ServiceError as exc:
        await websocket.close(code=CLOSE_CODES.get(exc.status_code, 4400), reason=exc.detail[:120])
        return None


async def _serve_capped(
    websocket: WebSocket, principal: Principal, session_id: str | None, after: int | None
) -> None:
    """Serve the stream unless the caller already has SEVLN_WS_MAX_PER_KEY open: then accept and close it
    with 4429 and a reason (a close before accepting would reach a real client as a bare HTTP 403)."""
    resources: Resources = websocket.app.state.resources
    settings = resources.settings
    counts: StreamCounts = websocket.app.state.streams
    client = websocket.client.host if websocket.client else "unknown"
    who = f"addr:{client}" if settings.open_mode else f"key:{principal.key_id}"
    cap = settings.ws_max_per_key
    if not counts.acquire(who, cap):
        await websocket.accept()
        await websocket.close(
            code=TOO_MANY_STREAMS,
            reason=f"too many event streams for this key (at most {cap}); close one first",
        )
        return
    try:
        await _serve(websocket, principal.fleet, session_id, after)
    finally:
        counts.release(who)


async def _watch_disconnect(websocket: WebSocket, sub: Subscription, events: EventService) -> None:
    """Read (and ignore) client frames until it goes away, then end the subscription."""
    try:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                break
    finally:
        events.bus.unsubscribe(sub)


async def _replay_session(websocket: WebSocket, events: EventService, session_id: str, last: int) -> int:
    async for message in events.replay_session(session_id, last):
        await websocket.send_json(message)
        last = message["seq"]
    return last


async def _replay_all(
    websocket: WebSocket,
    events: EventService,
    last: int,
    *,
    fleet: str,
    upto: int | None = None,
    skip: Collection[int] = (),
) -> int:
    """Send the fleet's stored events with last < id <= upto (default: as far as the tail has delivered), a
    page at a time; returns the last id read."""
    async for message in events.replay_all(last, upto=upto, skip=skip, fleet=fleet):
        await websocket.send_json(message)
        last = message["id"]
    return max(last, upto) if upto is not None else last


async def _pump(
    websocket: WebSocket,
    sub: Subscription,
    events: EventService,
    *,
    session_id: str | None,
    last: int,
    late: set[int] | None = None,
) -> None:
    """Send live messages; fill gaps of a session stream from SQL; stop when the subscription ends.

    The bus brings every event once, in id order (the tail). A session stream sends the seqs after `last`
    (its replay) and fills a gap from SQL should one ever show; the all-sessions stream sends the ids after
    `last` (where it started: the tail's watermark) and the `late` ids it was told to expect."""
    late = late if late is not None else set()
    while True:
        message = await sub.queue.get()
        if message is None or sub.overflowed or sub.closed.is_set():
            return
        if session_id is None:
            if message["id"] > last or message["id"] in late:
                late.discard(message["id"])
                await websocket.send_json(message)
            continue
        if message["seq"] <= last:
            continue
        if message["seq"] > last + 1:
            last = await _replay_session(websocket, events, session_id, last)
            if message["seq"] <= last:
                continue
        await websocket.send_json(message)
        last = message["seq"]


async def _serve(websocket: WebSocket, fleet: str, session_id: str | None, after: int | None) -> None:
    """A session stream subscribes, replays from SQL after `after` and goes live. The all-sessions stream with
    `after` first replays, unsubscribed, page by page up to what the tail has delivered (so a long replay
    holds no live backlog), then subscribes, replays the few events delivered meanwhile, and goes live."""
    resources: Resources = websocket.app.state.resources
    events = resources.events
    sub: Subscription | None = None
    resources.metrics.ws_subscribers.inc()
    watcher: asyncio.Task[None] | None = None
    try:
        await websocket.accept()
        late: set[int] = set()
        if session_id is not None:
            sub = events.bus.subscribe(session_id, fleet=fleet)
            watcher = asyncio.create_task(_watch_disconnect(websocket, sub, events))
            last = await _replay_session(websocket, events, session_id, after or 0)
        else:
            caught_up = (
                await _replay_all(websocket, events, after, fleet=fleet) if after is not None else None
            )
            sub = events.bus.subscribe(None, fleet=fleet)
            position = await events.position()  # taken with the subscription: nothing falls in between
            watcher = asyncio.create_task(_watch_disconnect(websocket, sub, events))
            if caught_up is not None and caught_up < position.watermark:
                await _replay_all(
                    websocket, events, caught_up, fleet=fleet, upto=position.watermark, skip=position.late
                )
            last = position.watermark
            late = {i for i in position.late if after is None or i > after}
        await _pump(websocket, sub, events, session_id=session_id, last=last, late=late)
        if sub.overflowed and websocket.client_state == WebSocketState.CONNECTED:
            await websocket.close(code=TOO_SLOW, reason="too slow: reconnect with after_seq to catch up")
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        if sub is not None:
            events.bus.unsubscribe(sub)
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
    """Events of one session with seq > after_seq, then live ones (a session of another fleet does not exist)."""
    principal = await _authorize(websocket, token)
    if principal is None:
        return
    resources: Resources = websocket.app.state.resources
    if not await resources.events.session_exists(session_id, principal.fleet):
        await websocket.close(code=4404, reason=f"There is no session {session_id}.")
        return
    await _serve_capped(websocket, principal, session_id, after_seq)


@router.websocket("/v1/events")
async def all_events(
    websocket: WebSocket,
    after_id: Annotated[int | None, Query(ge=0)] = None,
    token: str | None = None,
) -> None:
    """Live events of all the fleet's sessions; with `after_id` (an extension) first those with a larger global
    id."""
    principal = await _authorize(websocket, token)
    if principal is None:
        return
    await _serve_capped(websocket, principal, None, after_id)
