"""How a Chroma record carries its JSON body: in its metadata, compressed (zlib, then base64) from COMPRESS_FROM
characters on.

Chroma's local writer pays for a long string in a record by what it contains, not only its length: adding one
experience's 5 kB retrieval-view JSON to a few thousand of them costs more than twice as much as a metadata string
as compressed to 2 kB (docs/history/benchmarks-2026-12.md). A lesson's
~300-character JSON gains nothing (12 option judgments: 16.3 against 16.2 ms), so short bodies stay plain and
readable. A stored body is JSON (it starts with `{` or `[`) or base64 of a zlib stream (it never does).
"""

from __future__ import annotations

import base64
import zlib
from typing import Any

# The metadata field a record keeps its body in (not the document, which Chroma's local store full-text indexes
# at a cost no query here uses). Records written before keep it in the document, and are read from there.
BODY_KEY = "body"
COMPRESS_FROM = 1024
LEVEL = 6


def pack_body(body: str) -> str:
    """What a record stores for `body`: itself when short, else its zlib stream in base64."""
    if len(body) < COMPRESS_FROM:
        return body
    return base64.b64encode(zlib.compress(body.encode("utf-8"), LEVEL)).decode("ascii")


def unpack_body(stored: str) -> str:
    """The body a record stored (`pack_body`), plain JSON as it is."""
    if stored[:1] in ("{", "["):
        return stored
    return zlib.decompress(base64.b64decode(stored)).decode("utf-8")


def stored_body(metadata: Any, document: str | None) -> str | None:
    """A stored record's body: its metadata's (`pack_body`), or, for a record written before, its document."""
    body = (metadata or {}).get(BODY_KEY)
    return unpack_body(body) if isinstance(body, str) else document
