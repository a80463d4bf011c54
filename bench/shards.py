"""Shards of one sample (`--offset` / `--limit` runs of the same configuration) merged into one report.

A full split is run in shards side by side on a small machine; merged, the shards are one report that `sevln
bench verify` recomputes and `sevln bench compare` pairs episode by episode, as if one process had run them."""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bench.config import BenchConfig
from bench.harness import BenchResult
from bench.report import build_report, load_report, records_of

# Settings that differ between the shards of one sample; everything else must be equal.
SHARD_KEYS = frozenset({"offset", "limit", "label"})


class ShardError(ValueError):
    """The reports are not the shards of one sample: the message says which and why."""


def _check(shards: Sequence[tuple[Path, dict[str, Any]]]) -> None:
    first_path, first = shards[0]
    base = {k: v for k, v in first["config"].items() if k not in SHARD_KEYS}
    seen: set[str] = set()
    expected = first["config"]["offset"]
    for path, report in shards:
        if report.get("error") or not report["summary"].get("complete", False):
            raise ShardError(
                f"{path} stopped before its last episode ({report.get('error')}): rerun that shard"
            )
        config = {k: v for k, v in report["config"].items() if k not in SHARD_KEYS}
        for key in sorted(set(base) | set(config)):
            if base.get(key) != config.get(key):
                raise ShardError(
                    f"{path} and {first_path} differ in {key} ({config.get(key)!r} vs {base.get(key)!r}): "
                    "only --offset and --limit may differ between shards"
                )
        offset = report["config"]["offset"]
        if offset != expected:
            gap = (
                "overlaps the one before"
                if offset < expected
                else f"leaves episodes {expected}–{offset - 1} out"
            )
            raise ShardError(f"{path} starts at episode {offset}: it {gap}")
        expected = offset + len(report["episodes"])
        ids = {e["id"] for e in report["episodes"]}
        if ids & seen:
            raise ShardError(f"{path} repeats episode {sorted(ids & seen)[0]} of an earlier shard")
        seen |= ids


def merge(paths: Sequence[Path]) -> dict[str, Any]:
    """One report of the shards at `paths` (report.json files or their folders), in the order of their offsets:
    episodes in sample order, every metric, latency and counter recomputed over all of them; `wall_s` is the sum
    of the shards' (they may have shared a machine). Raises ShardError where they are not one sample's shards."""
    if not paths:
        raise ShardError("name at least one shard")
    loaded = sorted(((p, load_report(p)) for p in paths), key=lambda pr: int(pr[1]["config"]["offset"]))
    _check(loaded)
    reports = [r for _p, r in loaded]
    first = reports[0]
    records = []
    for report in reports:  # indexes count from the merged run's first episode, as in one run
        shift = int(report["config"]["offset"]) - int(first["config"]["offset"])
        records += [rec.model_copy(update={"index": shift + rec.index}) for rec in records_of(report)]
    config = BenchConfig.model_validate({**first["config"], "limit": len(records), "label": None})
    starts = {r["summary"]["experiences_start"] for r in reports}
    ends = [r["summary"]["experiences_end"] for r in reports]
    store_start = min(starts)
    # each shard filled (or only read) its own store: the experiences the merged run ends with are the
    # starting store plus what every shard added
    store_end = (
        None
        if any(e is None for e in ends)
        else store_start + sum(int(r["summary"]["experiences_end"]) - store_start for r in reports)
    )
    commits = {r["host"].get("git_commit") for r in reports}
    result = BenchResult(
        config=config,
        records=records,
        wall_s=sum(float(r["summary"]["wall_s"]) for r in reports),
        started_at=min(float(r["started_at"]) for r in reports),
        store_start=store_start,
        store_end=store_end,
        backend=first["backend"],
        planned=len(records),
        git_commit=commits.pop() if len(commits) == 1 else None,
    )
    merged = build_report(result)
    merged["merged_from"] = [
        {
            "report": str(path),
            "offset": report["config"]["offset"],
            "episodes": len(report["episodes"]),
            "git_commit": report["host"].get("git_commit"),
            "wall_s": report["summary"]["wall_s"],
            "experiences_start": report["summary"]["experiences_start"],
        }
        for path, report in loaded
    ]
    if len(starts) > 1:
        merged["merged_from_note"] = "the shards started from stores of different sizes"
    return merged


def merge_experiences(shards: Sequence[Path], out: Path) -> int:
    """The shards' experiences.jsonl (a fill's), concatenated in the given order (the merged report's
    `merged_from`, by offset) into `out`; returns how many were written (0: no shard wrote one). Raises
    ShardError where only some shards have one: their concatenation would be a store with a hole."""
    folders = [p if p.is_dir() else p.parent for p in shards]
    files = [f / "experiences.jsonl" for f in folders if (f / "experiences.jsonl").exists()]
    if not files:
        return 0
    if len(files) < len(folders):
        missing = next(f for f in folders if not (f / "experiences.jsonl").exists())
        raise ShardError(f"{missing} has no experiences.jsonl while other shards have one")
    with out.open("wb") as sink:
        for file in files:
            with file.open("rb") as source:
                shutil.copyfileobj(source, sink)
    return len(files)
