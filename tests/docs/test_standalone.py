"""The repository stands on its own: no tracked file points at a path outside it.

Users get this repository and nothing beside it, so a tracked file that names a sibling folder (a relative path
that climbs out of the repository with `..`) or an absolute path of the machine it was built on (under /work/)
refers to something they do not have. The one exception is the line of `.ci/run` that tells CI where its copy
of the data lives (`export SEVLN_DATA_DIR=...`): CI is the one place where such a folder exists.
"""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path, PurePosixPath

import pytest

REPO = Path(__file__).resolve().parents[2]

# The single allowed exception: in this file, one line of exactly this form (a second one is flagged).
CI_FILE = ".ci/run"
CI_DATA_LINE = re.compile(r"^\s*export\s+SEVLN_DATA_DIR=\S+\s*$")

# A relative path with a `..` segment: `..` not preceded by a word character or a dot (so `exp_.../history`
# and `1..10` are not paths), followed by `/` (or a backslash), with whatever path characters follow.
DOTDOT = re.compile(r"(?<![\w.~$-])(?:[\w.-]+/)*\.\.(?:[/\\][^\s'\"`)\]>,;|]*)")
# An absolute path on the build machine's work area.
WORK_AREA = re.compile(r"(?<![\w.-])/work/[\w.-]+")
# In Markdown and HTML a link target is relative to the file's own folder; any other mention (prose, code,
# scripts, configs) may be read from the repository root, where commands run, so it must stay inside from both.
FILE_RELATIVE = (".md", ".markdown", ".html", ".rst")
LINK_BEFORE = re.compile(r"(?:\]\(<?|href=[\"']|src=[\"'])$")


def tracked_files() -> list[str]:
    out = subprocess.run(
        ["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True, text=True
    ).stdout
    return [name for name in out.split("\0") if name]


def text_of(path: Path) -> str | None:
    """The file's text, or None for binary or unreadable files (and files deleted from the work tree)."""
    try:
        data = path.read_bytes()
    except OSError:
        return None
    if b"\0" in data[:8192]:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


def _climbs_out(base: PurePosixPath, token: str) -> bool:
    depth = len([p for p in base.parts if p not in ("", ".")])
    for part in re.split(r"[/\\]", token):
        if part == "..":
            depth -= 1
            if depth < 0:
                return True
        elif part not in ("", "."):
            depth += 1
    return False


def escapes(name: str, token: str, *, link: bool) -> bool:
    """True when the relative path `token`, written in tracked file `name`, leads outside the repository:
    from the file's folder for a Markdown/HTML link target, else from the root or from the file's folder."""
    here = PurePosixPath(name).parent
    if link and name.endswith(FILE_RELATIVE):
        return _climbs_out(here, token)
    return _climbs_out(PurePosixPath("."), token) or _climbs_out(here, token)


def offences(name: str, text: str) -> list[str]:
    """`name:line: text` for every reference to a path outside the repository (the CI exception applied)."""
    found: list[str] = []
    allowed_used = False
    for number, line in enumerate(text.splitlines(), start=1):
        hits = [m.group(0) for m in WORK_AREA.finditer(line)]
        hits += [
            m.group(0)
            for m in DOTDOT.finditer(line)
            if escapes(name, m.group(0), link=bool(LINK_BEFORE.search(line[: m.start()])))
        ]
        if not hits:
            continue
        if name == CI_FILE and CI_DATA_LINE.match(line) and not allowed_used:
            allowed_used = True
            continue
        found.append(f"{name}:{number}: {line.strip()[:160]}  [{', '.join(dict.fromkeys(hits))}]")
    return found


def test_the_scanner_finds_what_it_should() -> None:
    """The detector itself: what it flags, and what it leaves alone (paths built from parts so this file
    holds none of them)."""
    up = ".."
    sibling = f"{up}/shared/data"
    assert offences("README.md", f"run it with --data-dir {sibling}\n") != []
    assert offences("app/cli.py", f'DEFAULT = Path("{sibling}")\n') != []
    assert offences("docs/a.md", f"see [the design]({up}/{up}/shared/docs/DESIGN.md)\n") != []
    assert offences("docs/a.md", f"see `{up}/shared/docs/DESIGN.md`\n") != []
    assert offences("app/x.py", "data = '/" + "work/shared/data'\n") != []
    assert offences("scripts/a.sh", f"cd {up}\\other\n") != []
    # inside the repository, or not a path at all
    assert offences("docs/a.md", f"the [README]({up}/README.md), and [this](contract.md)\n") == []
    assert offences("README.md", 'curl "$S/v1/experiences/exp_.../history"\n') == []
    assert offences("app/x.py", "range 1..10 and so on..\n") == []
    assert offences("app/x.py", f"a/b/{up}/c\n") == []
    # the CI exception is exactly one line of one form in one file
    ci = f"set -e\nexport SEVLN_DATA_DIR={sibling}\n"
    assert offences(CI_FILE, ci) == []
    assert len(offences(CI_FILE, ci + f"export SEVLN_DATA_DIR={sibling}\n")) == 1
    assert len(offences(CI_FILE, f"cp -r {sibling} data\n")) == 1
    assert len(offences("scripts/ci.sh", ci)) == 1


def test_no_tracked_file_refers_outside_the_repository() -> None:
    if not (REPO / ".git").exists():
        pytest.skip("not a git checkout: `git ls-files` cannot list the tracked files")
    names = tracked_files()
    assert len(names) > 20, names
    problems: list[str] = []
    for name in names:
        text = text_of(REPO / name)
        if text is not None:
            problems += offences(name, text)
    assert not problems, (
        f"{len(problems)} line(s) in {len({p.split(':')[0] for p in problems})} tracked file(s) refer to paths "
        "outside the repository (users get only the repository; see docs/data.md for the data folder):\n"
        + "\n".join(problems)
    )


def test_this_file_is_clean() -> None:
    """The scanner's own source names no outside path (its examples are built from parts)."""
    own = Path(__file__)
    assert offences(os.path.relpath(own, REPO).replace(os.sep, "/"), own.read_text(encoding="utf-8")) == []
