"""The import's line splitter: lines cut anywhere by the transport come out whole, numbered as in the file."""

from __future__ import annotations

from app.services.experiences.imports import LineReader


def test_lines_split_across_chunks_come_out_whole_and_numbered() -> None:
    body = b'{"a": 1}\n\n{"b": 22}\r\n   \n{"c": 333}'
    for size in (1, 2, 3, 7, len(body)):
        reader = LineReader(100)
        got: list[tuple[int, bytes]] = []
        for start in range(0, len(body), size):
            lines, too_long = reader.feed(body[start : start + size])
            assert too_long is None
            got += lines
        got += reader.close()
        assert got == [(1, b'{"a": 1}'), (3, b'{"b": 22}\r'), (5, b'{"c": 333}')], size


def test_a_line_over_the_limit_is_named_and_the_lines_before_it_kept() -> None:
    reader = LineReader(10)
    lines, too_long = reader.feed(b"0123456789\n\n" + b"x" * 11 + b"\nnever read\n")
    assert lines == [(1, b"0123456789")] and too_long == 3


def test_an_unfinished_line_over_the_limit_is_caught_before_its_newline() -> None:
    reader = LineReader(10)
    assert reader.feed(b"short\n" + b"y" * 6) == ([(1, b"short")], None)
    assert reader.feed(b"y" * 6) == ([], 2)
