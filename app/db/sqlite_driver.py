"""aiosqlite with fewer trips to the connection's thread, for SQLAlchemy's aiosqlite dialect.

SQLAlchemy's adapter asks aiosqlite for a cursor, executes, fetches and closes it: three or four hand-offs
between the event loop and aiosqlite's thread per statement, each 0.1 to 0.3 ms here, where SQLite itself
needs a few microseconds. A reflection-enabled R2R episode runs ~80 statements in ~20 transactions, so the
hand-offs were most of the service's SQL time (docs/benchmarks.md). Here:

- a cursor runs its statement and fetches all its rows in one hand-off;
- `BEGIN …` travels with the transaction's first statement (nothing else can run on the connection between
  them), so a failure to begin (a busy database) surfaces from that statement;
- commit and rollback with no transaction open (the pool's reset after a commit) cost no hand-off.

SQLite still runs only on aiosqlite's thread, never on the event loop.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import aiosqlite

_Result = tuple[Any, int, int | None, list[Any]]


def _is_begin(sql: str, parameters: Any) -> bool:
    return not parameters and sql.lstrip()[:5].upper() == "BEGIN"


def _run(conn: sqlite3.Connection, begin: str | None, sql: str, parameters: Any, many: bool) -> _Result:
    """On aiosqlite's thread: begin if asked, execute, read the description, counters and every row."""
    if begin is not None:
        conn.execute(begin)
    cursor = conn.cursor()
    try:
        if many:
            cursor.executemany(sql, parameters)
        elif parameters is None:
            cursor.execute(sql)
        else:
            cursor.execute(sql, parameters)
        rows = cursor.fetchall() if cursor.description else []
        return cursor.description, cursor.rowcount, cursor.lastrowid, rows
    finally:
        cursor.close()


class BufferedCursor:
    """The part of aiosqlite's cursor SQLAlchemy uses; `execute` buffers the statement's rows."""

    def __init__(self, connection: SingleHopConnection) -> None:
        self._connection = connection
        self.description: Any = None
        self.rowcount = -1
        self.lastrowid: int | None = None
        self.arraysize = 1
        self._rows: list[Any] = []

    async def __aenter__(self) -> BufferedCursor:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def _run(self, sql: str, parameters: Any, many: bool) -> BufferedCursor:
        connection = self._connection
        if not many and _is_begin(sql, parameters):
            connection.pending_begin = sql
            self.description, self.rowcount, self.lastrowid, self._rows = None, -1, None, []
            return self
        begin, connection.pending_begin = connection.pending_begin, None
        self.description, self.rowcount, self.lastrowid, self._rows = await connection._execute(
            _run, connection._conn, begin, sql, parameters, many
        )
        return self

    async def execute(self, sql: str, parameters: Any = None) -> BufferedCursor:
        return await self._run(sql, parameters, False)

    async def executemany(self, sql: str, parameters: Iterable[Any]) -> BufferedCursor:
        return await self._run(sql, parameters, True)

    async def fetchone(self) -> Any:
        return self._rows.pop(0) if self._rows else None

    async def fetchmany(self, size: int | None = None) -> Sequence[Any]:
        size = size or self.arraysize
        rows, self._rows = self._rows[:size], self._rows[size:]
        return rows

    async def fetchall(self) -> Sequence[Any]:
        rows, self._rows = self._rows, []
        return rows

    async def nextset(self) -> None:
        return None

    async def setinputsizes(self, *sizes: Any) -> None:
        return None

    async def close(self) -> None:
        self._rows = []


class SingleHopConnection(aiosqlite.Connection):
    """An aiosqlite connection whose cursors take one hand-off per statement."""

    def __init__(self, connector: Callable[[], sqlite3.Connection], iter_chunk_size: int) -> None:
        super().__init__(connector, iter_chunk_size)
        self.pending_begin: str | None = None

    def cursor(self) -> BufferedCursor:  # type: ignore[override]
        return BufferedCursor(self)

    def _nothing_to_end(self) -> bool:
        """True when no transaction is open (a BEGIN not sent yet is simply dropped)."""
        if self.pending_begin is not None:
            self.pending_begin = None
            return not self._conn.in_transaction
        return not self._conn.in_transaction

    async def commit(self) -> None:
        if not self._nothing_to_end():
            await super().commit()

    async def rollback(self) -> None:
        if not self._nothing_to_end():
            await super().rollback()


def connect(database: str, **kwargs: Any) -> SingleHopConnection:
    """`async_creator_fn` for SQLAlchemy's aiosqlite dialect (it passes the file and sqlite3.connect's options).
    The event loop reads `in_transaction` itself, so the sqlite3 connection must allow other threads."""
    kwargs["check_same_thread"] = False

    def connector() -> sqlite3.Connection:
        return sqlite3.connect(database, **kwargs)

    connection = SingleHopConnection(connector, 64)
    connection._thread.daemon = True  # as SQLAlchemy does for plain aiosqlite connections
    return connection
