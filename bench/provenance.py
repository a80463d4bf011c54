"""Which code a benchmark run ran: the commit of the checkout the `bench` package is imported from."""

from __future__ import annotations

import subprocess
from pathlib import Path


def code_commit() -> str | None:
    """The commit of the checkout this benchmark's code runs from (not of the working directory: runs are often
    started from a results folder), with "-dirty" when tracked files differ from it; None outside a checkout."""
    here = Path(__file__).resolve().parent

    def git(*args: str, timeout: float = 5) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            ["git", *args], cwd=here, capture_output=True, text=True, timeout=timeout, check=False
        )

    try:
        # Installed into some other repository's folder (site-packages of a venv inside it), this file is not
        # tracked there: say nothing rather than name that repository's commit.
        if git("ls-files", "--error-unmatch", Path(__file__).name).returncode != 0:
            return None
        head = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no", timeout=10)
    except OSError:
        return None
    commit = head.stdout.strip() if head.returncode == 0 else ""
    if not commit:
        return None
    return f"{commit}-dirty" if dirty.returncode == 0 and dirty.stdout.strip() else commit
