"""Record first, index second: a real process killed between an experience's SQL commit and its index write
(create, patch, delete, import, the reflection job's write) leaves SQL and the index divergent — which
`sevln reindex --check` reports with exit 1 — and they are consistent again after the next start."""

from __future__ import annotations

import asyncio
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from app.bootstrap import close_resources, open_resources
from app.cli import cli
from app.observability import ServiceMetrics
from bench.processes import SOURCE_ROOT
from tests.service import make_settings

pytestmark = pytest.mark.slow  # slow: real processes, a browser or real stores, seconds each


async def _divergence(var_dir: Path, embedder: Any, *, restart: bool) -> Any:
    """SQL against the index as a restarted server (start-up sync) or as `reindex --check` (no sync) sees it."""
    settings = make_settings(var_dir, embedder_processes=0)
    resources = await open_resources(
        settings, ServiceMetrics(), embedder=embedder, follow_events=False, sync_index=restart
    )
    try:
        return await resources.experiences.divergence()
    finally:
        await close_resources(resources, owns_llm=True)


@pytest.mark.parametrize(
    ("op", "kind"),
    [
        ("create", "missing"),
        ("patch", "extra"),
        ("delete", "extra"),
        ("import", "missing"),
        ("reflection", "missing"),
    ],
)
async def test_a_kill_between_commit_and_index_write_is_repaired_at_the_next_start(
    tmp_path: Path, embedder: Any, monkeypatch: pytest.MonkeyPatch, op: str, kind: str
) -> None:
    var_dir = tmp_path / "var"
    proc = await asyncio.to_thread(
        subprocess.run,
        [sys.executable, "-m", "tests.workers.index_fault", str(var_dir), op],
        cwd=SOURCE_ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 137, proc.stdout + proc.stderr

    before = await _divergence(var_dir, embedder, restart=False)
    assert not before.consistent and before.pending_marks >= 1
    assert getattr(before, kind), before
    if op == "import":
        assert before.missing == ["exp_imp_0", "exp_imp_1", "exp_imp_2"]
    if op in ("patch", "delete"):
        assert before.extra == ["exp_base"]

    monkeypatch.setenv("SEVLN_VAR_DIR", str(var_dir))
    monkeypatch.setenv("SEVLN_EMBEDDER_PROCESSES", "0")
    check = await asyncio.to_thread(CliRunner().invoke, cli, ["reindex", "--check"])
    assert check.exit_code == 1 and "DIVERGENT" in check.output, check.output

    after = await _divergence(var_dir, embedder, restart=True)
    assert after.consistent and after.pending_marks == 0, after
    check = await asyncio.to_thread(CliRunner().invoke, cli, ["reindex", "--check"])
    assert check.exit_code == 0 and "consistent" in check.output, check.output
