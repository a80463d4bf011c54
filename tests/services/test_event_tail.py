"""The tail that feeds a process's bus from the SQL event log: in global id order, each event once, also when ids
commit out of order (PostgreSQL) or never commit at all. Runs on SQLite and on PostgreSQL."""

from __future__ import annotations

import asyncio
import itertools
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import delete, select, text
from sqlalchemy.ext.asyncio import AsyncSession

from app.db.engine import Database, create_engine
from app.db.migrate import upgrade_head
from app.db.models import EventRow, utcnow
from app.services.events.service import to_message
from app.services.events.tail import EventTail
from tests.service import SqlUrlFor, make_settings

_seqs = itertools.count(1)


class Recorder:
    """What the tail delivered, and how often it read the log."""

    def __init__(self) -> None:
        self.delivered: list[dict[str, Any]] = []
        self.reads = 0
        self.gaps: list[str] = []

    def deliver(self, messages: list[dict[str, Any]]) -> None:
        self.delivered.extend(messages)

    def read(self, outcome: str) -> None:
        self.reads += 1

    @property
    def ids(self) -> list[int]:
        return [m["id"] for m in self.delivered]


@pytest.fixture
async def db(sql_url_for: SqlUrlFor, tmp_path: Path) -> AsyncIterator[Database]:
    settings = make_settings(tmp_path / "var", database_url=sql_url_for(tmp_path / "var"))
    engine = create_engine(settings.sql_url)
    await upgrade_head(engine)
    try:
        yield Database(engine)
    finally:
        await engine.dispose()


def _row(session_id: str = "ses_tail") -> EventRow:
    return EventRow(session_id=session_id, seq=next(_seqs), type="step.decided", ts=utcnow(), data={"n": 1})


async def _commit(db: Database, count: int = 1) -> list[dict[str, Any]]:
    """Commit `count` events in one transaction; their messages."""
    rows = [_row() for _ in range(count)]
    async with db.begin() as s:
        s.add_all(rows)
    return [to_message(r) for r in rows]


async def _open(db: Database) -> tuple[AsyncSession, int]:
    """A transaction that has inserted one event (its id allocated) and not committed."""
    session = AsyncSession(db.engine, expire_on_commit=False)
    await session.begin()
    row = _row()
    session.add(row)
    await session.flush()
    return session, row.id


async def _tail(db: Database, rec: Recorder, **kwargs: Any) -> EventTail:
    kwargs.setdefault("tick_s", 60.0)  # no safety tick unless a test asks for one
    tail = EventTail(db, rec.deliver, to_message, on_read=rec.read, on_gap=rec.gaps.append, **kwargs)
    await tail.start()
    return tail


async def _until(check: Callable[[], bool], timeout: float = 5.0) -> float:
    """Seconds until `check()` holds (fails after `timeout`)."""
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    while not check():
        if loop.time() - t0 > timeout:
            raise AssertionError("timed out")
        await asyncio.sleep(0.01)
    return loop.time() - t0


async def test_local_commits_reach_the_bus_at_once_without_a_read(db: Database) -> None:
    await _commit(db, 3)  # history before the start is not delivered (replays come from SQL)
    rec = Recorder()
    tail = await _tail(db, rec)
    try:
        reads = rec.reads
        first = await _commit(db, 2)
        tail.offer(first)
        second = await _commit(db)
        tail.offer(second)
        assert rec.ids == [m["id"] for m in first + second]  # synchronously, in order
        tail.offer(first)  # the same events again (a doorbell, a retry): not delivered twice
        tail.wake(first[-1]["id"])  # our own doorbell: nothing to read
        await asyncio.sleep(0.1)
        assert rec.reads == reads and rec.ids == [m["id"] for m in first + second]
    finally:
        await tail.close()


async def test_another_processs_events_arrive_on_the_doorbell_or_the_tick(db: Database) -> None:
    rec = Recorder()
    tail = await _tail(db, rec)  # no tick within the test: only the doorbell can deliver
    try:
        rung = await _commit(db, 2)
        tail.wake(rung[-1]["id"])
        await _until(lambda: len(rec.delivered) == 2, timeout=30.0)
        assert rec.ids == [m["id"] for m in rung]
    finally:
        await tail.close()
    rec = Recorder()
    tail = await _tail(db, rec, tick_s=0.3)
    try:
        silent = await _commit(db, 3)  # no doorbell at all (Redis away): only the tick can read it
        await _until(lambda: len(rec.delivered) == 3, timeout=30.0)
        assert rec.ids == [m["id"] for m in silent]
        assert rec.delivered[-1] == silent[-1]  # the message read from SQL is the one written
    finally:
        await tail.close()


async def test_a_gap_holds_later_events_back_until_it_fills(db: Database) -> None:
    """A local commit whose id is not the next: it waits for the missing one, then both go in id order."""
    rec = Recorder()
    tail = await _tail(db, rec)
    try:
        before = await _commit(db)
        later = await _commit(db)
        tail.offer(later)  # `before` was committed elsewhere and not seen yet
        assert rec.delivered == []
        await _until(lambda: len(rec.delivered) == 2)
        assert rec.ids == [before[0]["id"], later[0]["id"]]
    finally:
        await tail.close()


async def test_an_id_committed_after_a_higher_one_is_delivered_first(
    db: Database, sql_url_for: SqlUrlFor, tmp_path: Path
) -> None:
    if db.engine.dialect.name != "postgresql":
        pytest.skip("on SQLite writers are serialised: ids always commit in order")
    rec = Recorder()
    tail = await _tail(db, rec)
    try:
        slow, slow_id = await _open(db)  # id 10, not committed yet
        fast = await _commit(db)  # id 11 commits first
        assert fast[0]["id"] > slow_id
        tail.wake(fast[0]["id"])
        await asyncio.sleep(0.5)
        assert rec.delivered == [] and tail.holding == 1  # 11 waits for 10
        await slow.commit()
        await slow.close()
        tail.wake(slow_id)
        await _until(lambda: len(rec.delivered) == 2)
        assert rec.ids == [slow_id, fast[0]["id"]] and rec.gaps == []
    finally:
        await tail.close()


async def test_a_rolled_back_id_is_passed_as_soon_as_its_transaction_ends(db: Database) -> None:
    if db.engine.dialect.name != "postgresql":
        pytest.skip("on SQLite writers are serialised: a rolled-back id is reused, never a gap")
    rec = Recorder()
    tail = await _tail(db, rec, gap_max_hold_s=30.0)
    try:
        doomed, doomed_id = await _open(db)
        fast = await _commit(db)
        tail.wake(fast[0]["id"])
        await asyncio.sleep(0.3)
        assert rec.delivered == []
        await doomed.rollback()
        await doomed.close()
        # proven empty by the snapshot, not waited out: the hold is 30 s, the wait at most 15 s
        await _until(lambda: len(rec.delivered) == 1, timeout=15.0)
        assert rec.ids == [fast[0]["id"]] and rec.gaps == ["empty"]
        assert doomed_id in tail.position().late  # still looked for a while, should the proof be wrong
    finally:
        await tail.close()


async def test_a_gap_nobody_resolves_is_passed_in_time_and_its_id_still_delivered_late(db: Database) -> None:
    if db.engine.dialect.name != "postgresql":
        pytest.skip("needs a transaction that holds an id open, which SQLite's single writer cannot")
    rec = Recorder()
    tail = await _tail(db, rec, gap_max_hold_s=0.4)
    try:
        slow, slow_id = await _open(db)  # holds its id (and the snapshot xmin) for longer than the hold
        fast = await _commit(db)
        tail.wake(fast[0]["id"])
        await _until(lambda: len(rec.delivered) == 1, timeout=3.0)
        assert rec.ids == [fast[0]["id"]] and "skipped" in rec.gaps
        position = tail.position()
        assert position.watermark == fast[0]["id"] and slow_id in position.late
        assert tail.replay_bound() == slow_id - 1  # a replay stops short of an id that may still come
        await slow.commit()
        await slow.close()
        tail.wake()
        await _until(lambda: len(rec.delivered) == 2)
        assert rec.ids == [fast[0]["id"], slow_id] and rec.gaps[-1] == "late"
        assert tail.position().late == frozenset()
        tail.wake()
        await asyncio.sleep(0.2)
        assert len(rec.delivered) == 2  # once
    finally:
        await tail.close()


async def test_a_missing_id_on_sqlite_is_passed_by_the_next_read(db: Database) -> None:
    if db.engine.dialect.name != "sqlite":
        pytest.skip("SQLite only: PostgreSQL waits for the transactions that could hold the id")
    rec = Recorder()
    tail = await _tail(db, rec, gap_max_hold_s=30.0)
    try:
        gone, kept = await _commit(db), await _commit(db)
        async with db.begin() as s:
            await s.execute(delete(EventRow).where(EventRow.id == gone[0]["id"]))
        tail.wake(kept[0]["id"])
        await _until(lambda: len(rec.delivered) == 1, timeout=15.0)  # passed by the read, not the 30 s hold
        assert rec.ids == [kept[0]["id"]] and rec.gaps == ["empty"]
    finally:
        await tail.close()


async def test_many_writers_interleaved_arrive_once_each_in_id_order(db: Database) -> None:
    """Eight writers commit concurrently while the tail follows on a short tick and every commit is also
    offered locally (as a process's own commits are): the delivered ids are exactly the stored ones."""
    rec = Recorder()
    tail = await _tail(db, rec, tick_s=0.05)
    try:

        async def writer() -> None:
            for _ in range(15):
                tail.offer(await _commit(db, 2))
                await asyncio.sleep(0)

        await asyncio.gather(*(writer() for _ in range(8)))
        async with db() as s:
            stored = sorted((await s.execute(select(EventRow.id))).scalars().all())
        await _until(lambda: len(rec.delivered) >= len(stored))
        assert rec.ids == stored and len(set(rec.ids)) == len(rec.ids) == 240
    finally:
        await tail.close()


async def test_a_gap_whose_writer_got_its_transaction_id_late_is_not_taken_for_empty(db: Database) -> None:
    """The order of the lost event the Redis-restart test found: the fast writer takes its transaction id
    first, the slow one after it but the smaller event id; the fast one commits. A snapshot's xmax (one past the
    newest *completed* id) is then not above the slow writer's id, so "xmin has passed the xmax seen with the
    gap" held while the slow writer still ran: its event was skipped as never committed, then committed. The
    tail waits for it instead."""
    if db.engine.dialect.name != "postgresql":
        pytest.skip("PostgreSQL only: on SQLite writers are serialised")
    rec = Recorder()
    tail = await _tail(db, rec, gap_max_hold_s=30.0)
    fast = AsyncSession(db.engine, expire_on_commit=False)
    slow = AsyncSession(db.engine, expire_on_commit=False)
    try:
        await fast.begin()
        await fast.execute(text("SELECT pg_current_xact_id()"))  # e.g. the UPDATE a step starts with
        await slow.begin()
        await slow.execute(text("SELECT pg_current_xact_id()"))  # a larger transaction id ...
        slow_row, fast_row = _row(), _row()
        slow.add(slow_row)
        await slow.flush()  # ... but the smaller event id
        fast.add(fast_row)
        await fast.flush()
        await fast.commit()
        assert slow_row.id < fast_row.id
        tail.wake(fast_row.id)
        await asyncio.sleep(1.0)  # many polls while the slow writer runs
        assert rec.delivered == [] and rec.gaps == []
        await slow.commit()
        tail.wake(slow_row.id)
        await _until(lambda: len(rec.delivered) == 2)
        assert rec.ids == [slow_row.id, fast_row.id]
    finally:
        await fast.close()
        await slow.close()
        await tail.close()
