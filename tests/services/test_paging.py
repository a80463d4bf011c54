"""Keyset cursors: what the server issues round-trips; anything else is refused, never a 500."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest

from app.services.paging import BadCursor, decode_cursor, encode_cursor


def test_cursor_round_trips() -> None:
    stamp = datetime(2026, 12, 15, 4, 22, 16, 123456, tzinfo=UTC)
    assert decode_cursor(encode_cursor(stamp, "ses_abc")) == (stamp, "ses_abc")


@pytest.mark.parametrize("junk", ["", "not-base64!", "bm90IGpzb24", "WzFd", "eyJhIjogMX0"])
def test_foreign_cursors_are_refused(junk: str) -> None:
    with pytest.raises(BadCursor):
        decode_cursor(junk)
