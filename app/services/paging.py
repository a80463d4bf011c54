"""Pages of lists: opaque keyset cursors over (created_at, id), and the page every list answers with."""

from __future__ import annotations

import base64
import binascii
import json
from collections.abc import Sequence
from datetime import datetime
from typing import Any, Generic, Protocol, TypeVar

from pydantic import BaseModel
from sqlalchemy import Select, and_, or_

T = TypeVar("T")


class Keyed(Protocol):
    """A row a cursor can point at."""

    @property
    def created_at(self) -> datetime: ...

    @property
    def id(self) -> str: ...


R = TypeVar("R", bound=Keyed)


class Page(BaseModel, Generic[T]):
    """One page of a list; pass `next_cursor` as `cursor` to get the next (null at the end)."""

    items: list[T]
    next_cursor: str | None = None


class BadCursor(ValueError):
    """The cursor string was not produced by this server."""


def encode_cursor(created_at: datetime, row_id: str) -> str:
    raw = json.dumps([created_at.isoformat(), row_id]).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def decode_cursor(cursor: str) -> tuple[datetime, str]:
    try:
        padded = cursor + "=" * (-len(cursor) % 4)
        stamp, row_id = json.loads(base64.urlsafe_b64decode(padded.encode()))
        return datetime.fromisoformat(stamp), str(row_id)
    except (binascii.Error, ValueError, TypeError, UnicodeDecodeError) as exc:
        raise BadCursor("the cursor is not one this server issued") from exc


def split_page(rows: Sequence[R], limit: int) -> tuple[Sequence[R], str | None]:
    """A page's rows and the cursor to the next page, from the `limit + 1` rows a page query read (the extra
    row only says there is a next page)."""
    page = rows[:limit]
    more = len(rows) > limit
    return page, encode_cursor(page[-1].created_at, page[-1].id) if more and page else None


def after_cursor(stmt: Select[Any], created_col: Any, id_col: Any, cursor: str | None) -> Select[Any]:
    """Rows strictly after the cursor, oldest first."""
    if cursor:
        stamp, row_id = decode_cursor(cursor)
        stmt = stmt.where(or_(created_col > stamp, and_(created_col == stamp, id_col > row_id)))
    return stmt.order_by(created_col, id_col)
