"""Following the event log: every committed event reaches this process's bus exactly once, in global id order.

SQL is the log; Redis (SEVLN_EVENTS_URL) is only a doorbell. The tail keeps a watermark — every event with an id up
to it has been handed to the bus (or was proven never to exist) — and moves it forward from two sources:

- `offer`: events this process has just committed (the step path: no SQL read; when they continue the watermark
  they go to the bus at once, which is all the embedded default ever needs);
- `poll`: a read of `events.id > watermark` from SQL, on every wake-up — a doorbell rung by another process, a
  local commit that left a gap, a re-subscription to Redis — and at least every `tick_s` (the safety tick that
  makes delivery independent of Redis; None where no other process writes events, the embedded default).

Ids are allocated when rows are inserted but become visible when their transaction commits, so on PostgreSQL id
11 may be visible before id 10. The tail never skips an id it has not seen: it holds everything above a gap until
the gap is filled, or proven empty, and delivers in id order. A gap is proven empty on SQLite by the read itself
(writers are serialised, so a snapshot holds every id below its newest one or none); on PostgreSQL once every
transaction that was running when the gap was seen has ended (every transaction that writes events holds a
transaction id before it takes an event id; the tail takes a marker transaction id when it sees the gap, and the
gap is empty once the oldest running id has passed the marker); and, as a last resort, after `gap_max_hold_s`.
An id passed that way — or one that may still have been in flight when the tail started — is watched as *late*
for `LATE_WATCH_S` (should a proof ever be wrong): if it appears after all, it is delivered then, once.
Duplicates (a local offer and a read of the same row, two doorbells) are dropped by id.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from app.db.engine import Database
from app.services.events import repository as events_repo

log = logging.getLogger(__name__)
Message = dict[str, Any]

TICK_S = 1.0  # the safety tick: the log is read at least this often, Redis or not
HOLD_TICK_S = 0.05  # how often it is read while a gap holds delivery back
GAP_MAX_HOLD_S = 5.0  # a gap nothing else resolved is skipped after this long (and watched as late)
LATE_WATCH_S = 60.0  # how long a skipped (or possibly in-flight) id is still looked for
MAX_LATE = 1000  # ids watched as late at most (the newest are kept)
STARTUP_WINDOW = 200  # at start, ids missing this close below the newest may still be in flight
MAX_HELD = 20_000  # events held above a gap at most; beyond, the oldest gaps are skipped
BATCH = 500
READ_RETRY_CAP_S = 5.0


@dataclass(frozen=True)
class Position:
    """Where a live stream starts: every id up to `watermark` has been delivered, except the ids of `late`
    (not seen yet; they are delivered if they appear)."""

    watermark: int
    late: frozenset[int]


@dataclass
class _Gap:
    since: float
    marker: int | None = None  # PostgreSQL: a transaction id taken after the gap was seen


@dataclass
class _Late:
    until: float
    marker: int | None = None  # PostgreSQL: once the oldest running id passes it, the id can no longer appear


class EventTail:
    """Feeds `deliver` (the bus) from the event log; see the module docstring."""

    def __init__(
        self,
        db: Database,
        deliver: Callable[[list[Message]], None],
        to_message: Callable[[Any], Message],
        *,
        tick_s: float | None = TICK_S,
        gap_max_hold_s: float = GAP_MAX_HOLD_S,
        batch: int = BATCH,
        on_read: Callable[[str], None] | None = None,
        on_gap: Callable[[str], None] | None = None,
    ) -> None:
        self.db = db
        self.deliver = deliver
        self.to_message = to_message
        self.tick_s = tick_s
        self.gap_max_hold_s = gap_max_hold_s
        self.batch = batch
        self.on_read = on_read or (lambda _outcome: None)
        self.on_gap = on_gap or (lambda _resolution: None)
        self.watermark = 0
        self.started = False
        self._postgres = db.engine.dialect.name == "postgresql"
        self._held: dict[int, Message] = {}  # committed events above the watermark, waiting for a gap
        self._gaps: dict[int, _Gap] = {}  # ids between the watermark and the newest held event, not seen
        self._empty: set[int] = set()  # gaps proven (or taken to be) empty: skipped by the next drain
        self._late: dict[int, _Late] = {}
        self._wake = asyncio.Event()
        self._task: asyncio.Task[None] | None = None

    # -- lifecycle ------------------------------------------------------------------------------------------
    async def start(self) -> None:
        """Start at the newest event (a live stream starts now; replays come from SQL) and follow the log."""
        async with self.db() as db:
            top = await events_repo.max_id(db)
            present = await events_repo.ids_between(db, top - STARTUP_WINDOW, top) if self._postgres else None
            marker = await events_repo.xid_marker(db) if self._postgres else None
        self.watermark = top
        if present is not None and marker is not None:
            # On PostgreSQL an id below the newest may belong to a transaction still committing.
            until = time.monotonic() + LATE_WATCH_S
            for missing in range(max(top - STARTUP_WINDOW, 0) + 1, top):
                if missing not in present:
                    self._late[missing] = _Late(until, marker)
            self._trim_late()
        self.started = True
        self._task = asyncio.create_task(self._run(), name="events-tail")

    async def close(self) -> None:
        self.started = False
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task

    # -- inputs ---------------------------------------------------------------------------------------------
    def offer(self, messages: list[Message]) -> None:
        """Events this process has just committed: delivered at once when they continue the watermark."""
        if not self.started:
            self.deliver(messages)
            return
        late: list[Message] = []
        for message in messages:
            self._take(message, late)
        if late:
            self.deliver(late)
        self._drain()
        if self._held:
            self._wake.set()  # a gap below them: read the log

    def wake(self, last_id: int | None = None) -> None:
        """Read the log soon: another process committed up to `last_id` (None: unknown, e.g. a re-subscribe)."""
        if last_id is not None and last_id <= self.watermark and not self._held:
            return  # our own doorbell, or one whose events we already have
        self._wake.set()

    def position(self) -> Position:
        return Position(self.watermark, frozenset(self._late))

    def replay_bound(self) -> int:
        """How far a replay read from SQL may go before a stream subscribes: below any late id (which the
        tail may still deliver) and no further than the watermark (ids above may still be in flight)."""
        return min([self.watermark, *(i - 1 for i in self._late)])

    # -- the loop -------------------------------------------------------------------------------------------
    async def _run(self) -> None:
        pause = 0.1
        while True:
            timeout = HOLD_TICK_S if self._held else self.tick_s  # None: no other process writes events
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), timeout)
            self._wake.clear()
            try:
                while await self.poll():
                    pass
                pause = 0.1
            except asyncio.CancelledError:
                raise
            except Exception:  # noqa: BLE001 - the database is away: read again later
                self.on_read("error")
                log.warning("could not read the event log; retrying in %.1f s", pause, exc_info=True)
                await asyncio.sleep(pause)
                pause = min(pause * 2, READ_RETRY_CAP_S)

    async def poll(self) -> bool:
        """Read the log once and deliver what continues the watermark; True when a full batch came back (read
        again at once)."""
        now = time.monotonic()
        self._expire_late(now)
        self._note_gaps(now)  # offers may have left gaps since the last read
        pending_pg = self._postgres and (
            any(g.marker is not None for g in self._gaps.values())
            or any(entry.marker is not None for entry in self._late.values())
        )
        high = max(self._held, default=self.watermark)
        also = set(self._gaps) | set(self._late)
        async with self.db() as db:
            # The oldest running id first, so that what it proves ended is visible to the read that follows.
            oldest = await events_repo.oldest_running_xid(db) if pending_pg else None
            rows = await events_repo.tail(db, high, also, self.batch)
            new_rows = [row for row in rows if row.id > high]
            late: list[Message] = []
            newest_read = 0
            for row in rows:
                newest_read = max(newest_read, row.id)
                self._take(self.to_message(row), late)
            self._note_gaps(now)
            marker = None
            if self._postgres and any(g.marker is None for g in self._gaps.values()):
                marker = await events_repo.xid_marker(db)  # ends with this read's transaction, just below
        self.on_read("ok")
        if late:
            self.deliver(late)
        # SQLite: everything held when the read began was committed before its snapshot was taken.
        self._resolve(now, oldest, marker, max(high, newest_read))
        self._drain()
        return len(new_rows) >= self.batch

    # -- bookkeeping ----------------------------------------------------------------------------------------
    def _take(self, message: Message, late: list[Message]) -> None:
        event_id = int(message["id"])
        if event_id > self.watermark:
            if event_id not in self._held:
                self._held[event_id] = message
                self._gaps.pop(event_id, None)
                if event_id in self._empty:  # taken to be empty, but here it is: deliver it in order
                    self._empty.discard(event_id)
                    self.on_gap("filled_late")
            return
        if self._late.pop(event_id, None) is not None:
            late.append(message)
            self.on_gap("late")

    def _note_gaps(self, now: float) -> None:
        """Record the ids missing between the watermark and the newest held event."""
        if not self._held:
            return
        high = max(self._held)
        low = self.watermark + 1
        if high - low > MAX_HELD:  # far too wide to track one by one: skip the oldest part
            for event_id in range(low, high - MAX_HELD):
                if event_id not in self._held:
                    self._skip(event_id, now)
            low = high - MAX_HELD
        for event_id in range(low, high):
            if event_id not in self._held and event_id not in self._gaps and event_id not in self._empty:
                self._gaps[event_id] = _Gap(now)

    def _resolve(self, now: float, oldest: int | None, marker: int | None, seen_up_to: int) -> None:
        """Decide which gaps can no longer fill (see the module docstring)."""
        for event_id, gap in list(self._gaps.items()):
            if event_id in self._held:
                del self._gaps[event_id]
                continue
            proven = (
                (not self._postgres and event_id < seen_up_to)  # SQLite: a snapshot is a prefix of ids
                or (oldest is not None and gap.marker is not None and oldest > gap.marker)
            )
            if proven:
                del self._gaps[event_id]
                self._empty.add(event_id)
                self._late[event_id] = _Late(now + LATE_WATCH_S)  # should the proof ever be wrong
                self._trim_late()
                self.on_gap("empty")
            elif now - gap.since >= self.gap_max_hold_s or len(self._held) > MAX_HELD:
                self._skip(event_id, now)
            elif gap.marker is None and marker is not None:
                gap.marker = marker
        if oldest is not None:
            for event_id, entry in list(self._late.items()):
                if entry.marker is not None and oldest > entry.marker:
                    del self._late[event_id]  # it ended without writing the id

    def _skip(self, event_id: int, now: float) -> None:
        """Stop waiting for `event_id`: deliver past it, but watch for it as late."""
        self._gaps.pop(event_id, None)
        self._empty.add(event_id)
        self._late[event_id] = _Late(now + LATE_WATCH_S)
        self._trim_late()
        self.on_gap("skipped")
        log.warning("event id %d did not appear in %.1f s; delivering past it", event_id, self.gap_max_hold_s)

    def _drain(self) -> None:
        """Deliver every held event that continues the watermark, in id order."""
        out: list[Message] = []
        while self._held:
            following = self.watermark + 1
            message = self._held.pop(following, None)
            if message is not None:
                out.append(message)
            elif following in self._empty:
                self._empty.discard(following)
            else:
                break
            self.watermark = following
        if not self._held:
            self._empty = {i for i in self._empty if i > self.watermark}
        if out:
            self.deliver(out)

    def _expire_late(self, now: float) -> None:
        for event_id in [i for i, entry in self._late.items() if entry.until <= now]:
            del self._late[event_id]

    def _trim_late(self) -> None:
        if len(self._late) > MAX_LATE:
            for event_id in sorted(self._late)[: len(self._late) - MAX_LATE]:
                del self._late[event_id]

    # -- for tests and metrics ------------------------------------------------------------------------------
    @property
    def holding(self) -> int:
        """Events held above a gap right now."""
        return len(self._held)

    def watched_late(self) -> Iterable[int]:
        return sorted(self._late)
