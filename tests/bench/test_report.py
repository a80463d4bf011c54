"""report.json structure, metrics recomputed from the trajectories, summary.md, plots and `compare`."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from app.core.metrics import OutcomeEvaluator, summarize
from app.sim.synthetic import SyntheticWorld
from bench.cli import bench_app
from bench.config import BenchConfig
from bench.distribution import distribution
from bench.harness import BenchResult
from bench.plots import rolling
from bench.report import compare, load_report, recompute, write_outputs
from tests.bench.benchkit import LIMIT, run_in_process

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def written(
    inproc_result: BenchResult, tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("report")
    write_outputs(inproc_result, out)
    return out, json.loads((out / "report.json").read_text())


def test_report_json_structure(written: tuple[Path, dict[str, Any]]) -> None:
    out, report = written
    assert report["schema"] == "sevln-bench/1"
    assert report["config"]["dataset"] == "synthetic:test" and report["config"]["limit"] == LIMIT
    assert report["error"] is None
    summary = report["summary"]
    assert summary["episodes"] == LIMIT and summary["complete"] is True
    for key in ("ne", "sr", "osr", "spl", "ndtw", "sdtw", "cls", "tl", "steps_per_s", "experiences_end"):
        assert isinstance(summary[key], int | float), key
    assert summary["experiences_end"] == LIMIT  # one experience per episode with reflection on
    for name in ("step_wall", "step_http", "step_service", "step_policy", "step_llm", "retrieval"):
        assert set(report["latency_ms"][name]) == {"n", "p50", "p90", "p99", "mean", "max"}
    assert report["latency_ms"]["step_wall"]["n"] == summary["steps"]
    episodes = report["episodes"]
    assert [e["index"] for e in episodes] == list(range(LIMIT))
    for ep in episodes:
        assert ep["trajectory"][0] == ep["reference_path"][0]
        assert ep["steps"] == len(ep["step_timings"]) >= len(ep["trajectory"]) - 1
        assert set(ep["metrics"]) == {"ne", "sr", "osr", "spl", "tl", "ndtw", "sdtw", "cls"}
        timing = ep["step_timings"][0]
        assert {"wall_ms", "server_ms", "agent_ms", "llm_ms", "http_ms", "service_ms", "policy_ms"} <= set(
            timing
        )
    # dataset order: each episode saw the experiences of all earlier ones
    assert [e["experiences_before"] for e in episodes] == list(range(LIMIT))


def test_trajectories_are_walks_on_the_graph(
    written: tuple[Path, dict[str, Any]], world: SyntheticWorld
) -> None:
    for ep in written[1]["episodes"]:
        graph = world.graph(ep["scan"])
        for a, b in zip(ep["trajectory"], ep["trajectory"][1:], strict=False):
            assert math.isclose(graph.distance(a, b), math.dist(graph.position(a), graph.position(b)))


def test_every_metric_recomputes_from_report_json(
    written: tuple[Path, dict[str, Any]], world: SyntheticWorld
) -> None:
    report = json.loads((written[0] / "report.json").read_text())
    recomputed = []
    for ep in report["episodes"]:
        m = OutcomeEvaluator(world.graph(ep["scan"])).evaluate(ep["trajectory"], ep["reference_path"])
        recomputed.append(m)
        for key, value in m.as_dict().items():
            assert value == pytest.approx(ep["metrics"][key], abs=1e-12), (ep["id"], key)
    for key, value in summarize(recomputed).items():
        assert report["summary"][key] == pytest.approx(value, abs=1e-9), key
    assert recompute(report, world) == []


def test_recompute_catches_a_tampered_trajectory(
    written: tuple[Path, dict[str, Any]], world: SyntheticWorld
) -> None:
    report = json.loads((written[0] / "report.json").read_text())
    ep = next(e for e in report["episodes"] if e["metrics"]["sr"] == 1.0)
    ep["trajectory"] = ep["trajectory"][:1]
    problems = recompute(report, world)
    assert any(p.startswith(f"episode {ep['id']}: ") for p in problems)
    assert any(p.startswith("summary: ") for p in problems)


def test_summary_markdown_and_plots(written: tuple[Path, dict[str, Any]]) -> None:
    out, report = written
    text = (out / "summary.md").read_text()
    assert "| run | episodes | NE | OSR | SR | SPL |" in text
    assert f"| this run | {LIMIT} | {report['summary']['ne']:.2f} |" in text
    assert report["plots"] == ["evolution.png", "latency.png"]
    for name in report["plots"]:
        data = (out / name).read_bytes()
        assert data.startswith(PNG) and len(data) > 5000


def test_without_matplotlib_a_run_writes_its_report_and_says_the_plots_were_skipped(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # `import matplotlib` now raises ImportError
    out = tmp_path / "no-plots"
    result = CliRunner().invoke(bench_app, ["--in-process", "--limit", "2", "--quiet", "--out", str(out)])
    assert result.exit_code == 0, result.output
    report = json.loads((out / "report.json").read_text())
    assert report["summary"]["episodes"] == 2 and (out / "summary.md").exists()
    assert report["plots"] == [] and "matplotlib is not installed" in report["plots_skipped"]
    assert "plots skipped: matplotlib is not installed" in result.output
    assert not (out / "evolution.png").exists()


def test_compare_shows_deltas(
    written: tuple[Path, dict[str, Any]], world: SyntheticWorld, embedder: Any, tmp_path: Path
) -> None:
    other = run_in_process(BenchConfig(limit=LIMIT, mode="in-process", reflection=False), world, embedder)
    b_dir = tmp_path / "b"
    b = write_outputs(other, b_dir)
    a = load_report(written[0])
    rows = {name: (x, y, d) for name, x, y, d in compare(a, b)}
    assert rows["SR"][2] == f"{b['summary']['sr'] - a['summary']['sr']:+.2f}"
    assert rows["experiences at end"] == (str(LIMIT), "0", f"{-LIMIT:+.2f}")
    assert rows["config.reflection"] == ("yes", "no", "differs")
    result = CliRunner().invoke(bench_app, ["compare", str(written[0]), str(b_dir), "--markdown"])
    assert result.exit_code == 0, result.output
    assert "| SR |" in result.output and "| config.reflection | yes | no | differs |" in result.output


def test_cli_run_default_and_run_subcommand(tmp_path: Path) -> None:
    runner = CliRunner()
    for args in (["--in-process"], ["run", "--in-process"]):
        out = tmp_path / args[0]
        result = runner.invoke(bench_app, [*args, "--limit", "3", "--quiet", "--out", str(out)])
        assert result.exit_code == 0, result.output
        report = json.loads((out / "report.json").read_text())
        assert report["summary"]["episodes"] == 3 and (out / "summary.md").exists()
    verify = runner.invoke(bench_app, ["verify", str(tmp_path / "run")])
    assert verify.exit_code == 0 and "recomputed identically" in verify.output


def test_cli_rejects_bad_switches(tmp_path: Path) -> None:
    result = CliRunner().invoke(bench_app, ["--in-process", "--dataset", "r2r:nope", "--out", str(tmp_path)])
    assert result.exit_code != 0 and "unknown dataset" in result.output
    result = CliRunner().invoke(bench_app, ["--policy", "llm", "--in-process", "--out", str(tmp_path)])
    assert result.exit_code != 0 and "OpenAI-compatible endpoint" in result.output
    for switches in (
        ["--look-past-stop", "2", "--no-evaluator"],
        ["--look-past-stop", "2", "--in-process", "--no-reflection"],
    ):
        result = CliRunner().invoke(bench_app, [*switches, "--out", str(tmp_path)])
        assert result.exit_code != 0 and "--look-past-stop walks on past each stop" in result.output


def test_distribution_is_numpys_linear_percentile_and_rolling() -> None:
    values = [5.0, 1.0, 3.0, 2.0, 4.0]
    stats = distribution(values)
    assert (stats["n"], stats["p50"], stats["max"], stats["mean"]) == (5, 3.0, 5.0, 3.0)
    assert stats["p90"] == round(float(np.percentile(values, 90)), 3) == 4.6  # linear, not nearest rank
    assert distribution([])["n"] == 0
    assert rolling(np.array([1.0, 0.0, 1.0, 1.0]), 2).tolist() == [1.0, 0.5, 0.5, 1.0]


def test_the_report_names_the_checkouts_commit_even_when_run_from_another_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import shutil
    import subprocess

    from bench.provenance import code_commit

    repo = Path(__file__).resolve().parents[2]
    if shutil.which("git") is None or not (repo / ".git").exists():
        pytest.skip("needs git and a git checkout of this repository (the commit is read from it)")
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, check=False)
    if head.returncode != 0:
        pytest.skip(f"git cannot read this checkout here: {head.stderr.strip()}")
    monkeypatch.chdir(tmp_path)  # a results folder outside the checkout, as in `cd runs && sevln bench run`
    commit = code_commit()
    assert commit is not None and commit.removesuffix("-dirty") == head.stdout.strip()
    tracked_clean = not subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=no"], cwd=repo, capture_output=True, text=True
    ).stdout.strip()
    assert commit.endswith("-dirty") is not tracked_clean


def test_the_report_names_the_commit_its_run_started_on_not_the_one_it_ended_on(
    inproc_result: BenchResult, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import dataclasses

    import bench.provenance

    # a commit that lands while a long run goes on must not be named as the code the run ran
    monkeypatch.setattr(bench.provenance, "code_commit", lambda: "landed-meanwhile")
    started = dataclasses.replace(inproc_result, git_commit="started-on")
    assert write_outputs(started, tmp_path)["host"]["git_commit"] == "started-on"


def test_a_copy_of_the_benchmark_inside_another_repository_names_no_commit(tmp_path: Path) -> None:
    import importlib.util
    import shutil
    import subprocess

    if shutil.which("git") is None:
        pytest.skip("needs git (the commit is read with it)")
    other = tmp_path / "someone-elses-repo"
    other.mkdir()
    subprocess.run(["git", "init", "-q"], cwd=other, check=True)
    subprocess.run(  # a repository with a commit of its own, which the copy must not claim
        [
            "git",
            "-c",
            "user.name=t",
            "-c",
            "user.email=t@example.org",
            "commit",
            "-q",
            "--allow-empty",
            "-m",
            "x",
        ],
        cwd=other,
        check=True,
    )
    copy = other / "provenance.py"  # as if installed into a venv inside that repository: not tracked there
    shutil.copy(Path(__file__).resolve().parents[2] / "bench" / "provenance.py", copy)
    spec = importlib.util.spec_from_file_location("provenance_copy", copy)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.code_commit() is None
