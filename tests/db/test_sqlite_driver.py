"""The single-hop aiosqlite connection under SQLAlchemy: same results and transaction semantics as aiosqlite,
fewer hand-offs to its thread (counted), and a busy database still reported from the transaction."""

from __future__ import annotations

import sqlite3
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import aiosqlite
import pytest
from sqlalchemy import text
from sqlalchemy.exc import OperationalError
from sqlalchemy.ext.asyncio import AsyncEngine, create_async_engine

from app.db import sqlite_driver
from app.db.engine import Database, create_engine


class HandOffs:
    """Counts functions sent to aiosqlite connection threads."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.calls: list[str] = []
        original = aiosqlite.Connection._execute
        recorder = self

        async def counting(self: aiosqlite.Connection, fn: Any, *args: Any, **kwargs: Any) -> Any:
            recorder.calls.append(getattr(fn, "__name__", repr(fn)))
            return await original(self, fn, *args, **kwargs)

        monkeypatch.setattr(aiosqlite.Connection, "_execute", counting)

    def reset(self) -> None:
        self.calls.clear()


@pytest.fixture
async def engine(tmp_path: Path) -> AsyncIterator[AsyncEngine]:
    eng = create_engine(f"sqlite+aiosqlite:///{tmp_path / 'db.sqlite'}")
    async with eng.begin() as conn:
        await conn.execute(text("CREATE TABLE t (id INTEGER PRIMARY KEY, name TEXT NOT NULL)"))
    yield eng
    await eng.dispose()


async def test_the_service_engine_uses_single_hop_connections(engine: AsyncEngine) -> None:
    async with engine.connect() as conn:
        raw = await conn.get_raw_connection()
        assert isinstance(raw.driver_connection, sqlite_driver.SingleHopConnection)


async def test_rows_rowcount_lastrowid_and_executemany(engine: AsyncEngine) -> None:
    async with engine.begin() as conn:
        result = await conn.execute(text("INSERT INTO t (name) VALUES ('a')"))
        assert result.lastrowid == 1
        await conn.execute(text("INSERT INTO t (name) VALUES (:n)"), [{"n": "b"}, {"n": "c"}, {"n": "d"}])
        updated = await conn.execute(text("UPDATE t SET name = name || '!' WHERE id > 1"))
        assert updated.rowcount == 3
    async with engine.connect() as conn:
        rows = (await conn.execute(text("SELECT id, name FROM t ORDER BY id"))).all()
        assert [tuple(r) for r in rows] == [(1, "a"), (2, "b!"), (3, "c!"), (4, "d!")]
        first = (await conn.execute(text("SELECT name FROM t ORDER BY id"))).first()
        assert first is not None and first[0] == "a"
        assert (await conn.execute(text("SELECT name FROM t WHERE id = 99"))).first() is None


async def test_rollback_discards_and_commit_keeps(engine: AsyncEngine) -> None:
    db = Database(engine)
    with pytest.raises(RuntimeError):
        async with db.begin() as session:
            await session.execute(text("INSERT INTO t (name) VALUES ('gone')"))
            raise RuntimeError("abort")
    async with db.begin() as session:
        await session.execute(text("INSERT INTO t (name) VALUES ('kept')"))
    async with db() as session:
        names = (await session.execute(text("SELECT name FROM t"))).scalars().all()
    assert names == ["kept"]


async def test_one_hand_off_per_statement_and_none_for_begin_or_an_idle_reset(
    engine: AsyncEngine, monkeypatch: pytest.MonkeyPatch
) -> None:
    db = Database(engine)
    async with db() as session:  # warm the pool: a connection exists before counting
        await session.execute(text("SELECT 1"))
    hops = HandOffs(monkeypatch)
    async with db.begin() as session:
        await session.execute(text("SELECT count(*) FROM t"))
        await session.execute(text("INSERT INTO t (name) VALUES ('x')"))
    # BEGIN IMMEDIATE rides with the SELECT, then the INSERT, then COMMIT; the pool's reset after the commit
    # finds no transaction open and costs nothing
    assert hops.calls == ["_run", "_run", "commit"]
    hops.reset()
    async with db() as session:
        await session.execute(text("SELECT name FROM t"))
    assert hops.calls == ["_run", "rollback"]  # a read ends with a real rollback of its snapshot


async def test_a_transaction_with_no_statement_sends_nothing(
    engine: AsyncEngine, monkeypatch: pytest.MonkeyPatch
) -> None:
    async with engine.connect() as conn:
        await conn.execute(text("SELECT 1"))
        await conn.commit()
        hops = HandOffs(monkeypatch)
        await conn.exec_driver_sql("BEGIN IMMEDIATE")
        await conn.commit()
        raw = (await conn.get_raw_connection()).driver_connection
        assert hops.calls == []
        assert raw.pending_begin is None
        assert not raw._conn.in_transaction


async def test_begin_immediate_takes_the_write_lock_with_the_first_statement(
    engine: AsyncEngine, tmp_path: Path
) -> None:
    """A second writer (another process's connection) is refused while the first transaction is open."""
    db = Database(engine)
    async with db.begin() as session:
        await session.execute(text("SELECT 1"))
        other = sqlite3.connect(tmp_path / "db.sqlite", timeout=0.05, isolation_level=None)
        try:
            with pytest.raises(sqlite3.OperationalError, match="locked"):
                other.execute("BEGIN IMMEDIATE")
        finally:
            other.close()


async def test_a_busy_database_is_reported_by_the_transaction_that_cannot_begin(tmp_path: Path) -> None:
    path = tmp_path / "db.sqlite"
    holder = sqlite3.connect(path, isolation_level=None)
    holder.execute("CREATE TABLE t (id INTEGER PRIMARY KEY)")
    holder.execute("BEGIN IMMEDIATE")
    eng = create_async_engine(
        f"sqlite+aiosqlite:///{path}",
        connect_args={"timeout": 0.05, "async_creator_fn": sqlite_driver.connect},
    )
    try:
        async with eng.connect() as conn:
            await conn.exec_driver_sql("BEGIN IMMEDIATE")  # deferred: nothing sent yet
            with pytest.raises(OperationalError, match="locked"):
                await conn.execute(text("INSERT INTO t DEFAULT VALUES"))
            await conn.rollback()
        holder.execute("ROLLBACK")
        async with eng.begin() as conn:  # the connection is usable once the lock is free
            await conn.execute(text("INSERT INTO t DEFAULT VALUES"))
        async with eng.connect() as conn:
            assert (await conn.execute(text("SELECT count(*) FROM t"))).scalar_one() == 1
    finally:
        holder.close()
        await eng.dispose()
