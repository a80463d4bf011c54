"""`sevln bench`: run (default), compare A B, verify REPORT, perf. Mounted by app.cli as `bench`."""

from __future__ import annotations

import asyncio
import json
import os
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Annotated, Literal

import typer

from app.bench.config import DATASETS, BenchConfig, LLMEndpoint

bench_app = typer.Typer(
    help="The benchmark: play R2R / MapGPT-72 / REVERIE / synthetic episodes through the service (or in-process).",
    add_completion=False,
)

Dataset = Annotated[str, typer.Option(help=" | ".join(DATASETS))]
FakeMode = Literal["fixed", "random"]


def default_out(dataset: str, mode: str) -> Path:
    return Path("bench-out") / f"{dataset.replace(':', '-')}-{mode}-{time.strftime('%Y%m%d-%H%M%S')}"


def fake_endpoint(base_url: str) -> LLMEndpoint:
    return LLMEndpoint(base_url=base_url, model="fake", timeout_s=60.0)


@bench_app.callback(invoke_without_command=True)
@bench_app.command("run")
def run(
    ctx: typer.Context,
    dataset: Dataset = "synthetic:test",
    limit: Annotated[
        int | None, typer.Option(min=1, help="first N episodes (default: the whole split)")
    ] = None,
    seed: Annotated[int, typer.Option(help="synthetic world seed; the --shuffle order")] = 0,
    shuffle: Annotated[bool, typer.Option(help="seeded shuffle before --limit (not dataset order)")] = False,
    concurrency: Annotated[int, typer.Option(min=1, max=256, help="robots in parallel")] = 1,
    policy: Annotated[str, typer.Option(help="builtin | llm")] = "builtin",
    shots: Annotated[int, typer.Option(min=0, max=10, help="experiences retrieved per episode")] = 2,
    cot: Annotated[bool, typer.Option(help="chain of thought (thinking/planning) in the decider")] = True,
    reflection: Annotated[
        bool, typer.Option(help="reflect after each episode and store the experience")
    ] = True,
    evaluator: Annotated[
        bool, typer.Option(help="finish with the reference path (metrics); --no-evaluator reflects without")
    ] = True,
    protocol: Annotated[
        str, typer.Option(help="dataset-order | other-paths | other-scans")
    ] = "dataset-order",
    fresh_store: Annotated[
        bool, typer.Option("--fresh-store/--keep-store", help="start from an empty experience store")
    ] = True,
    store_dir: Annotated[Path | None, typer.Option(help="where a kept store lives (--keep-store)")] = None,
    in_process: Annotated[
        bool, typer.Option("--in-process", help="drive the core directly, no HTTP")
    ] = False,
    server: Annotated[str | None, typer.Option(help="service URL (default: start the embedded one)")] = None,
    api_key: Annotated[
        str | None, typer.Option(envvar="SEVLN_BENCH_API_KEY", help="bearer key for --server")
    ] = None,
    max_steps: Annotated[int, typer.Option(min=1, max=100)] = 15,
    data_dir: Annotated[Path | None, typer.Option(help="default SEVLN_DATA_DIR or ../shared/data")] = None,
    llm_base_url: Annotated[str | None, typer.Option(envvar="SEVLN_LLM_BASE_URL")] = None,
    llm_model: Annotated[str | None, typer.Option(envvar="SEVLN_LLM_MODEL")] = None,
    llm_api_key: Annotated[str | None, typer.Option(envvar="SEVLN_LLM_API_KEY")] = None,
    fake_llm: Annotated[
        str | None, typer.Option(help="start the fake OpenAI-compatible server: fixed | random (random walk)")
    ] = None,
    fake_llm_delay_ms: Annotated[float, typer.Option(min=0)] = 500.0,
    job_timeout_s: Annotated[float, typer.Option(min=1)] = 300.0,
    torch_threads: Annotated[
        int, typer.Option(min=0, help="torch threads for the embedder (0 = torch default); server env too")
    ] = 1,
    label: Annotated[str | None, typer.Option(help="name of the run in reports")] = None,
    out: Annotated[
        Path | None, typer.Option(help="output folder (default bench-out/<dataset>-<mode>-<time>)")
    ] = None,
    quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
) -> None:
    """Run the benchmark and write report.json, summary.md, evolution.png and latency.png."""
    if ctx.invoked_subcommand is not None:
        return
    from rich.console import Console

    from app.bench.fake_llm import FakeLLMServer
    from app.bench.harness import run_bench
    from app.bench.report import write_outputs

    console = Console()
    with ExitStack() as stack:
        llm = None
        if fake_llm is not None:
            if fake_llm not in ("fixed", "random"):
                raise typer.BadParameter("--fake-llm is fixed or random")
            fake = stack.enter_context(FakeLLMServer(delay_ms=fake_llm_delay_ms, mode=fake_llm, seed=seed))
            llm = fake_endpoint(fake.base_url)
            policy = "llm"
        elif llm_base_url and llm_model:
            llm = LLMEndpoint(base_url=llm_base_url, model=llm_model, api_key=llm_api_key)
        try:
            cfg = BenchConfig.model_validate(
                {
                    "dataset": dataset,
                    "limit": limit,
                    "seed": seed,
                    "shuffle": shuffle,
                    "mode": "in-process" if in_process else "http",
                    "server": server,
                    "api_key": api_key,
                    "concurrency": concurrency,
                    "policy": policy,
                    "shots": shots,
                    "cot": cot,
                    "reflection": reflection,
                    "evaluator": evaluator,
                    "protocol": protocol,
                    "fresh_store": fresh_store,
                    "store_dir": store_dir,
                    "max_steps": max_steps,
                    "data_dir": data_dir,
                    "llm": llm,
                    "job_timeout_s": job_timeout_s,
                    "label": label,
                }
            )
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from exc
        problem = cfg.store_problem(external_server=cfg.server is not None)
        if problem:
            raise typer.BadParameter(problem)
        folder = out or default_out(dataset, cfg.mode)
        folder.mkdir(parents=True, exist_ok=True)
        result = asyncio.run(run_bench(cfg, log_dir=folder, show_progress=not quiet))
    report = write_outputs(result, folder)
    typer.echo(Path(folder / "summary.md").read_text())
    console.print(f"wrote {folder}/report.json, summary.md, {', '.join(report['plots'])}")
    if result.error:
        console.print(f"[red]the run stopped early: {result.error}[/red]")
        raise typer.Exit(code=1)


@bench_app.command("compare")
def compare_cmd(
    a: Annotated[Path, typer.Argument(help="report.json (or its folder) A")],
    b: Annotated[Path, typer.Argument(help="report.json (or its folder) B")],
    markdown: Annotated[bool, typer.Option(help="print a Markdown table instead")] = False,
) -> None:
    """Side-by-side table of two runs with deltas (B − A)."""
    from rich.console import Console
    from rich.table import Table

    from app.bench.report import compare, compare_markdown, load_report

    ra, rb = load_report(a), load_report(b)
    if markdown:
        typer.echo(compare_markdown(ra, rb), nl=False)
        return
    table = Table(title="sevln bench compare")
    table.add_column("")
    table.add_column(f"A: {ra['label']}", justify="right")
    table.add_column(f"B: {rb['label']}", justify="right")
    table.add_column("B − A", justify="right")
    for row in compare(ra, rb):
        table.add_row(*row)
    Console(width=160).print(table)


@bench_app.command("verify")
def verify_cmd(
    report_path: Annotated[Path, typer.Argument(help="report.json (or its folder)")],
    data_dir: Annotated[Path | None, typer.Option(help="default SEVLN_DATA_DIR or ../shared/data")] = None,
) -> None:
    """Recompute every metric from the report's trajectories (OutcomeEvaluator) and check they match."""
    from app.bench.harness import open_world
    from app.bench.report import load_report, recompute

    report = load_report(report_path)
    cfg = BenchConfig.model_validate(
        {**report["config"], "data_dir": data_dir or report["config"]["data_dir"]}
    )
    problems = recompute(report, open_world(cfg))
    if problems:
        for p in problems[:50]:
            typer.echo(p, err=True)
        typer.echo(f"{len(problems)} disagreements", err=True)
        raise typer.Exit(code=1)
    typer.echo(f"all metrics of {len(report['episodes'])} episodes and the summary recomputed identically")


@bench_app.command("perf")
def perf_cmd(
    out: Annotated[Path, typer.Option(help="folder for perf.json and perf.md")] = Path("bench-out/perf"),
    dataset: Dataset = "synthetic:test",
    data_dir: Annotated[Path | None, typer.Option()] = None,
    concurrency: Annotated[str, typer.Option(help="robot counts for the throughput figure")] = "1,8,32",
    episodes_per_robot: Annotated[int, typer.Option(min=1)] = 2,
    retrieval_sizes: Annotated[
        str, typer.Option(help="store sizes for retrieval latency")
    ] = "1000,10000,100000",
    llm_delay_ms: Annotated[float, typer.Option(min=0, help="fake LLM answer delay")] = 500.0,
    prompt_episodes: Annotated[int, typer.Option(min=1)] = 10,
    overhead_episodes: Annotated[int, typer.Option(min=1, help="episodes for HTTP vs in-process")] = 30,
    torch_threads: Annotated[int, typer.Option(min=0)] = 1,
    only: Annotated[str, typer.Option(help="comma list of: throughput, llm, retrieval, prompt, overhead")] = (
        "throughput,llm,retrieval,prompt,overhead"
    ),
) -> None:
    """Performance figures: steps/s at 1/8/32 robots (built-in and fake-LLM), retrieval latency, prompt size."""
    from rich.console import Console

    from app.bench.perf import PerfOptions, perf_markdown, run_perf

    opts = PerfOptions(
        dataset=dataset,
        data_dir=data_dir,
        concurrency=[int(x) for x in concurrency.split(",") if x.strip()],
        episodes_per_robot=episodes_per_robot,
        retrieval_sizes=[int(x) for x in retrieval_sizes.split(",") if x.strip()],
        llm_delay_ms=llm_delay_ms,
        prompt_episodes=prompt_episodes,
        overhead_episodes=overhead_episodes,
        torch_threads=torch_threads,
        parts={p.strip() for p in only.split(",") if p.strip()},
    )
    result = asyncio.run(run_perf(opts, log=Console(stderr=True).print))
    out.mkdir(parents=True, exist_ok=True)
    (out / "perf.json").write_text(json.dumps(result, indent=1) + "\n")
    text = perf_markdown(result)
    (out / "perf.md").write_text(text)
    typer.echo(text)
    typer.echo(f"wrote {out}/perf.json and perf.md (cpu_count {os.cpu_count()})")
