"""Async engine and session factory; SQLite gets WAL, a busy timeout and BEGIN IMMEDIATE transactions."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import event
from sqlalchemy.engine import make_url
from sqlalchemy.ext.asyncio import AsyncEngine, AsyncSession, async_sessionmaker, create_async_engine

from app.db import sqlite_driver

WRITE_OPTION = "sevln_write"


def is_sqlite(url: str) -> bool:
    return make_url(url).get_backend_name() == "sqlite"


def create_engine(url: str) -> AsyncEngine:
    """An engine for `url`. For a SQLite file the parent folder is created and every transaction takes the
    write lock up front (BEGIN IMMEDIATE), so read-then-write transactions never fail on a stale snapshot."""
    if not is_sqlite(url):
        return create_async_engine(url, pool_pre_ping=True)
    parsed = make_url(url)
    if parsed.database and parsed.database != ":memory:":
        Path(parsed.database).parent.mkdir(parents=True, exist_ok=True)
    engine = create_async_engine(url, connect_args={"timeout": 30, "async_creator_fn": sqlite_driver.connect})
    sync_engine = engine.sync_engine

    @event.listens_for(sync_engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        dbapi_conn.isolation_level = None  # let us emit BEGIN ourselves
        cursor = dbapi_conn.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute("PRAGMA synchronous=NORMAL")
        cursor.execute("PRAGMA busy_timeout=30000")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.close()

    @event.listens_for(sync_engine, "begin")
    def _on_begin(conn: Any) -> None:
        write = conn.get_execution_options().get(WRITE_OPTION, False)
        conn.exec_driver_sql("BEGIN IMMEDIATE" if write else "BEGIN")

    return engine


class Database:
    """Two doors to one engine: `db()` opens a read session (a WAL snapshot that never waits for writers),
    `db.begin()` a write transaction (BEGIN IMMEDIATE on SQLite, so writers queue instead of failing).

    SQLite has one writer at a time. Within a process, writers take turns on an asyncio lock: a waiting
    writer is woken the moment the lock is free, where SQLite's own busy handler would sleep 1 to 100 ms
    between retries (under 8 concurrent robots that sleeping was most of a step's service time). Other
    processes sharing the file still queue on busy_timeout."""

    def __init__(self, engine: AsyncEngine) -> None:
        self.engine = engine
        self._read = async_sessionmaker(engine, expire_on_commit=False, autoflush=False)
        writer = engine.execution_options(**{WRITE_OPTION: True})
        self._write = async_sessionmaker(writer, expire_on_commit=False, autoflush=False)
        self._writer_turn = asyncio.Lock() if engine.dialect.name == "sqlite" else None

    def __call__(self) -> AsyncSession:
        return self._read()

    def begin(self) -> AbstractAsyncContextManager[AsyncSession]:
        if self._writer_turn is None:
            return self._write.begin()
        return self._serialised_begin(self._writer_turn)

    @asynccontextmanager
    async def _serialised_begin(self, turn: asyncio.Lock) -> AsyncIterator[AsyncSession]:
        async with turn, self._write.begin() as session:
            yield session
