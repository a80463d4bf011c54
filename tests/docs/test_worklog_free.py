"""The product speaks of itself alone: no tracked file numbers the work that made it.

Readers get the repository, not the work log behind it, so a numbered work session, stop or issue, or an issue's
targets, name things they cannot look up, and so does a design document kept outside the repository.
Navigation sessions are the product's own subject and stay ("a session's steps", "50 sessions"): only a number
right after the word is work numbering. History lives in CHANGELOG.md and docs/history/, its rounds named by
date and commit; the examples below are built from parts so that this file passes its own scan.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

from tests.docs.test_standalone import REPO, text_of, tracked_files

# Each pattern with what it catches. Built so that this file's own source holds none of the words it looks for.
_N = r"#?\d+\b(?![.,]\d)"  # a number (not a decimal such as 18.8 or 1,400)
PATTERNS: dict[str, re.Pattern[str]] = {
    "a numbered work session": re.compile(r"(?<![\w-])[Ss]essions?\s+" + _N),
    # a capitalised one always; a lower-case one unless it is a count ("stop 2 places"); never the option
    # `--look-past-stop 2` or a figure ("stop 18.8 ms")
    "a numbered work stop": re.compile(
        r"(?<![\w-])(?:Stops?\s+" + _N + r"|stops?\s+" + _N + r"(?!\s+[a-z(]))"
    ),
    "a numbered issue": re.compile(r"(?<![\w/-])[Ii]ssues?\s+" + _N),
    "the targets of an issue": re.compile(r"\b[Tt]he\s+issue['’]s\b"),
    "a design document outside the repository": re.compile(r"\bDESIGN\b(?:\.md)?(?=\s*§|\s+doc)"),
}


def offences(name: str, text: str) -> list[str]:
    """`name:line: text  [what]` for every line that numbers the work or cites the missing design document."""
    found: list[str] = []
    for number, line in enumerate(text.splitlines(), start=1):
        what = [label for label, pattern in PATTERNS.items() if pattern.search(line)]
        if what:
            found.append(f"{name}:{number}: {line.strip()[:160]}  [{', '.join(what)}]")
    return found


def test_the_scanner_finds_what_it_should() -> None:
    """The detector itself, on made-up lines (the words built from parts so this file holds none of them)."""
    s, st, i, d = "Sess" + "ion", "St" + "op", "Iss" + "ue", "DES" + "IGN"
    flagged = [
        f"{s} 19: 1.2 ms",
        f"measured in {s.lower()} 16, at e0f79a4",
        f"the same metrics as {s.lower()}s 10–14",
        f"({s.lower()}\t12)",
        f"{st} 3 of the plan",
        f"before {st.lower()} 2.",
        f"{i} 11's table",
        f"the poisoning guard ({i.lower()} #12, part 3)",
        f"the {i.lower()}'s targets (+4 frozen)",
        f"as {d} §1 quotes it",
        f"see the {d}.md §5 flags",
        f"the {d} document",
    ]
    for line in flagged:
        assert offences("x.md", line + "\n"), line
    kept = [
        "a session's steps, 50 sessions, session_id 7",
        "`--look-past-stop 2`, after each stop",
        "move 34.3, stop 18.8, option 54.6 ms p50",
        "stop 2 places early; stop (here, 23 %)",
        "[chroma-core/chroma#2675](https://github.com/chroma-core/chroma/issues/2675)",
        "a known issue, issues in general",
        "designed; a design document in docs/architecture.md",
    ]
    for line in kept:
        assert offences("x.md", line + "\n") == [], line


def test_no_tracked_file_numbers_the_work() -> None:
    if not (REPO / ".git").exists():
        pytest.skip("not a git checkout: `git ls-files` cannot list the tracked files")
    own = os.path.relpath(Path(__file__), REPO).replace(os.sep, "/")
    problems: list[str] = []
    for name in tracked_files():
        if name == own:
            continue
        text = text_of(REPO / name)
        if text is not None:
            problems += offences(name, text)
    assert not problems, (
        f"{len(problems)} line(s) number work sessions, stops or issues, or cite a design document the repository "
        "does not have; say what and why instead (history: CHANGELOG.md, docs/history/; figures: docs/results.md):\n"
        + "\n".join(problems)
    )


def test_this_file_is_clean() -> None:
    """The scanner's own source holds none of what it looks for (its examples are built from parts)."""
    own = Path(__file__)
    assert offences("self", own.read_text(encoding="utf-8")) == []
