"""`sevln bench merge` (shards of one sample into one report), the paired SR of `compare`, and `sevln bench fig4`."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from app.sim.synthetic import SyntheticWorld
from bench.cli import bench_app
from bench.config import BenchConfig
from bench.harness import BenchResult, write_experiences
from bench.paper import entries_figure
from bench.report import METRIC_KEYS, compare, paired, recompute, write_outputs
from bench.shards import ShardError, merge
from tests.bench.benchkit import LIMIT, run_in_process

PNG = b"\x89PNG\r\n\x1a\n"


def _write(result: BenchResult, folder: Path) -> Path:
    write_outputs(result, folder)
    if result.experiences:
        write_experiences(folder / "experiences.jsonl", result.experiences)
    return folder


def _fill_shards(world: SyntheticWorld, embedder: Any, root: Path, size: int, seed: int) -> tuple[Path, Path]:
    """Two fill shards of `size` episodes each (reflection on) of one shuffled sample, with their experiences."""
    cfg = BenchConfig(limit=size, mode="in-process", shuffle=True, seed=seed)
    a = _write(run_in_process(cfg, world, embedder), root / "a")
    b = _write(run_in_process(cfg.model_copy(update={"offset": size}), world, embedder), root / "b")
    return a, b


@pytest.fixture(scope="module")
def frozen_runs(
    world: SyntheticWorld, embedder: Any, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Path]:
    """One frozen run (reflection off) of the first LIMIT episodes, and the same sample in two shards."""
    root = tmp_path_factory.mktemp("shards")
    cfg = BenchConfig(limit=LIMIT, mode="in-process", reflection=False)
    return {
        "whole": _write(run_in_process(cfg, world, embedder), root / "whole"),
        "a": _write(run_in_process(cfg.model_copy(update={"limit": 4}), world, embedder), root / "a"),
        "b": _write(
            run_in_process(cfg.model_copy(update={"offset": 4, "limit": LIMIT - 4}), world, embedder),
            root / "b",
        ),
    }


def test_merged_shards_are_the_run_one_process_makes(
    frozen_runs: dict[str, Path], world: SyntheticWorld
) -> None:
    whole = json.loads((frozen_runs["whole"] / "report.json").read_text())
    merged = merge(
        [frozen_runs["b"], frozen_runs["a"]]
    )  # any order: they are put in the order of their offsets
    assert [e["id"] for e in merged["episodes"]] == [e["id"] for e in whole["episodes"]]
    assert [e["index"] for e in merged["episodes"]] == list(range(LIMIT))
    assert [e["trajectory"] for e in merged["episodes"]] == [e["trajectory"] for e in whole["episodes"]]
    for key in METRIC_KEYS:
        assert math.isclose(merged["summary"][key], whole["summary"][key], abs_tol=1e-9), key
    assert merged["summary"]["episodes"] == LIMIT and merged["summary"]["complete"] is True
    assert merged["config"]["offset"] == 0 and merged["config"]["limit"] == LIMIT
    assert [m["offset"] for m in merged["merged_from"]] == [0, 4]
    assert merged["latency_ms"]["step_wall"]["n"] == whole["summary"]["steps"]
    assert recompute(merged, world) == []  # `sevln bench verify` accepts it


def test_merge_refuses_what_is_not_one_samples_shards(frozen_runs: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(ShardError, match="overlaps"):
        merge([frozen_runs["whole"], frozen_runs["b"]])
    other = json.loads((frozen_runs["b"] / "report.json").read_text())
    other["config"]["offset"] = 6
    (tmp_path / "report.json").write_text(json.dumps(other))
    with pytest.raises(ShardError, match="leaves episodes 4–5 out"):
        merge([frozen_runs["a"], tmp_path])
    other["config"]["offset"] = 4
    other["config"]["shots"] = 5
    (tmp_path / "report.json").write_text(json.dumps(other))
    with pytest.raises(ShardError, match="differ in shots"):
        merge([frozen_runs["a"], tmp_path])
    other["config"]["shots"] = json.loads((frozen_runs["a"] / "report.json").read_text())["config"]["shots"]
    other["summary"]["complete"] = False
    (tmp_path / "report.json").write_text(json.dumps(other))
    with pytest.raises(ShardError, match="stopped before its last episode"):
        merge([frozen_runs["a"], tmp_path])
    result = CliRunner().invoke(
        bench_app, ["merge", str(frozen_runs["whole"]), str(frozen_runs["b"]), "--out", str(tmp_path / "m")]
    )
    assert result.exit_code == 2 and "overlaps the one before" in result.output
    assert not (tmp_path / "m" / "report.json").exists()


def test_the_cli_merges_fill_shards_with_their_experiences(
    world: SyntheticWorld, embedder: Any, tmp_path: Path
) -> None:
    a, b = _fill_shards(world, embedder, tmp_path, 3, seed=1)
    result = CliRunner().invoke(bench_app, ["merge", str(a), str(b), "--out", str(tmp_path / "m")])
    assert result.exit_code == 0, result.output
    merged = json.loads((tmp_path / "m" / "report.json").read_text())
    assert merged["summary"]["experiences_start"] == 0
    assert merged["summary"]["experiences_end"] == 6  # each shard's store gained 3
    lines = (tmp_path / "m" / "experiences.jsonl").read_text().splitlines()
    expected = (a / "experiences.jsonl").read_text().splitlines() + (
        b / "experiences.jsonl"
    ).read_text().splitlines()
    assert lines == expected and len(lines) == 6
    assert (tmp_path / "m" / "summary.md").exists()
    assert (tmp_path / "m" / "evolution.png").read_bytes()[:8] == PNG


def _report(successes: list[int], trajectories: list[list[str]] | None = None) -> dict[str, Any]:
    trajectories = trajectories or [["a"] for _ in successes]
    return {
        "episodes": [
            {"id": f"e{i}", "metrics": {"sr": float(s)}, "trajectory": t}
            for i, (s, t) in enumerate(zip(successes, trajectories, strict=True))
        ]
    }


def test_paired_sr_counts_gains_and_losses_with_its_standard_error() -> None:
    a = _report([1, 0, 0, 1, 1], [["a"], ["a"], ["a"], ["a"], ["a", "b"]])
    b = _report([1, 1, 0, 0, 1])
    pair = paired(a, b)
    assert pair is not None
    # differences 0, +1, 0, -1, 0: mean 0, sample sd sqrt(2/4), se sqrt(0.5)/sqrt(5)
    assert pair["episodes"] == 5 and pair["gained"] == 1 and pair["lost"] == 1
    assert pair["sr_delta"] == 0.0
    assert math.isclose(pair["sr_delta_se"], 100.0 * math.sqrt(0.5) / math.sqrt(5))
    assert pair["identical_trajectories"] == 4
    b["episodes"] = b["episodes"][1:3] + [{"id": "other", "metrics": {"sr": 1.0}, "trajectory": []}]
    shared = paired(a, b)
    assert shared is not None and shared["episodes"] == 2 and shared["sr_delta"] == 50.0
    assert paired(a, {"episodes": []}) is None


def test_compare_adds_the_paired_rows_when_the_runs_share_episodes(frozen_runs: dict[str, Path]) -> None:
    whole = json.loads((frozen_runs["whole"] / "report.json").read_text())
    shard = json.loads((frozen_runs["a"] / "report.json").read_text())
    rows = {name: delta for name, _a, _b, delta in compare(whole, shard)}
    assert rows["SR paired over 4 shared episodes"].startswith("+0.00 ± ")
    assert rows["episodes B gained / lost"] == "0 / 0"
    assert rows["identical trajectories"] == "4 of 4"


def test_fig4_from_frozen_runs_at_two_store_sizes(
    frozen_runs: dict[str, Path],
    inproc_result: BenchResult,
    world: SyntheticWorld,
    embedder: Any,
    tmp_path: Path,
) -> None:
    store = tmp_path / "fill.jsonl"
    write_experiences(store, inproc_result.experiences)
    cfg = BenchConfig(limit=LIMIT, mode="in-process", reflection=False, store_from=store, store_size=5)
    five = _write(run_in_process(cfg, world, embedder), tmp_path / "five")
    path = entries_figure([five, frozen_runs["whole"]], tmp_path / "fig")
    doc = path.read_text()
    rows = [line for line in doc.splitlines() if line.startswith(("| 0 |", "| 5 |"))]
    assert rows[0].startswith("| 0 | +0.00 ± 0.00 | 0 / 0 |")  # the smallest store against itself
    assert rows[1].startswith("| 5 | ")
    assert "| 0 entries |" in doc and "| 5 entries |" in doc
    assert (tmp_path / "fig" / "fig4.png").read_bytes()[:8] == PNG
    with pytest.raises(ValueError, match="reflection was on"):
        fill = _write(inproc_result, tmp_path / "fill")
        entries_figure([frozen_runs["whole"], fill], tmp_path / "fig2")
    with pytest.raises(ValueError, match="not the same episodes"):
        entries_figure([frozen_runs["whole"], frozen_runs["a"]], tmp_path / "fig3")


def test_merge_refuses_a_fill_whose_shards_did_not_all_write_their_experiences(
    world: SyntheticWorld, embedder: Any, tmp_path: Path
) -> None:
    a, b = _fill_shards(world, embedder, tmp_path, 2, seed=2)
    (b / "experiences.jsonl").unlink()
    result = CliRunner().invoke(bench_app, ["merge", str(a), str(b), "--out", str(tmp_path / "m")])
    said = " ".join(result.output.replace("│", " ").split())  # rich wraps the sentence inside a box
    assert result.exit_code == 2 and "has no experiences.jsonl while other shards have one" in said
    assert not (tmp_path / "m" / "report.json").exists()
