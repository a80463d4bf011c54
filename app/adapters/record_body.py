"""How a Chroma record carries a long JSON body: compressed (zlib, then base64) from COMPRESS_FROM characters on.

Chroma's local writer pays for a long string in a record by what it contains, not only its length: adding one
experience's 5 kB retrieval-view JSON to 3,600 of them took 27.8 ms p50 as a metadata string and 11.7 ms
compressed to 2 kB (8.1 with a 40-character digest in its place; benchmarks.md, "Session 18"). A lesson's
~300-character JSON gains nothing (12 option judgments: 16.3 against 16.2 ms), so short bodies stay plain and
readable. A stored body is JSON (it starts with `{` or `[`) or base64 of a zlib stream (it never does).
"""

from __future__ import annotations

import base64
import zlib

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
