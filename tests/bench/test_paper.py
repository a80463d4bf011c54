"""`sevln bench paper` writes one results document whose rows are the runs' own report summaries."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from bench.cli import bench_app
from bench.report import load_report


@pytest.mark.slow
def test_paper_writes_every_table(tmp_path: Path) -> None:
    args = [
        "paper",
        "--limit",
        "6",
        "--only",
        "shots,entries,baseline",
        "--entries",
        "0,4",
        "--out",
        str(tmp_path),
    ]
    result = CliRunner().invoke(bench_app, args)
    assert result.exit_code == 0, result.output
    assert f"wrote {tmp_path / 'results.md'}" in result.output
    text = (tmp_path / "results.md").read_text()
    assert (
        "paper --limit 6 --only shots,entries,baseline --entries 0,4 --out" in text
    )  # the command, in the doc
    assert "## Fig. 2: number of retrieved experiences" in text
    assert "## Fig. 4: experience entries in the store" in text
    assert "## Baseline: random walk through the same harness" in text
    results = json.loads((tmp_path / "results.json").read_text())
    for (label, row), n in zip(results["shots"], (0, 2, 5), strict=True):
        assert label == f"{n} shots"
        report = load_report(tmp_path / "runs" / f"shots-{n}")
        assert report["config"]["shots"] == n and row["sr"] == report["summary"]["sr"]
        assert f"| {label} | 6 | {report['summary']['ne']:.2f} |" in text
    # the store-size sweep really starts each evaluation from N frozen experiences of the warm-up split
    assert [row["experiences_start"] for _label, row in results["entries"]] == [0, 4]
    assert all(row["experiences_end"] == row["experiences_start"] for _label, row in results["entries"])
    walk = load_report(tmp_path / "runs" / "baseline-random")
    assert walk["config"]["policy"] == "llm" and walk["summary"]["fallback_steps"] == 0
    assert (tmp_path / "fig4.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and "![Fig. 4](fig4.png)" in text


def test_fig4_sizes_are_prefixes_of_one_filled_store(tmp_path: Path) -> None:
    """With --store-from every size N is the first N experiences of one fill run's file, frozen."""
    fill = tmp_path / "fill"
    done = CliRunner().invoke(
        bench_app, ["run", "--dataset", "synthetic:train", "--limit", "5", "--in-process", "--out", str(fill)]
    )
    assert done.exit_code == 0, done.output
    stored = (fill / "experiences.jsonl").read_text().splitlines()
    assert len(stored) == 5
    out = tmp_path / "paper"
    args = ["paper", "--limit", "4", "--only", "entries", "--entries", "0,2,5", "--out", str(out)]
    result = CliRunner().invoke(bench_app, [*args, "--store-from", str(fill / "experiences.jsonl")])
    assert result.exit_code == 0, result.output
    results = json.loads((out / "results.json").read_text())
    assert [row["experiences_start"] for _label, row in results["entries"]] == [0, 2, 5]
    assert all(row["experiences_end"] == row["experiences_start"] for _label, row in results["entries"])
    assert "frozen, from experiences.jsonl" in (out / "results.md").read_text()
    assert load_report(out / "runs" / "entries-2")["config"]["store_size"] == 2
