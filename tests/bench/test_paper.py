"""bench/paper.py writes one results document whose rows are the runs' own report summaries."""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import json
from pathlib import Path

from app.bench.report import load_report

REPO = Path(__file__).resolve().parents[2]


def test_paper_script_writes_every_table(tmp_path: Path) -> None:
    spec = importlib.util.spec_from_file_location("sevln_paper", REPO / "bench" / "paper.py")
    assert spec is not None and spec.loader is not None
    paper = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(paper)
    args = argparse.Namespace(
        dataset="synthetic:test",
        limit=6,
        data_dir=None,
        http=False,
        policy="builtin",
        llm_base_url=None,
        llm_model=None,
        llm_api_key=None,
        seed=0,
        torch_threads=1,
        only="shots,entries,baseline",
        entries=[0, 4],
        out=tmp_path,
    )
    asyncio.run(paper.main_async(args))
    text = (tmp_path / "results.md").read_text()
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
