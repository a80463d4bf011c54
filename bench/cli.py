"""`sevln bench`: run (the default), compare A B, verify REPORT, perf, load, paper, overhead, import-load.

app.cli mounts `bench_app` from the `sevln.commands` entry point; `python -m bench` runs it alone. Every command
imports what it runs when it runs, so `sevln` itself starts fast.
"""

from __future__ import annotations

import asyncio
import json
import os
import shlex
import time
from collections.abc import Callable
from contextlib import ExitStack
from pathlib import Path
from typing import Annotated, Any

import typer

from app.sim.data import exit_on_data_problems
from app.sim.worlds import open_world
from bench.config import DATASETS, BenchConfig, LLMEndpoint, parse_builtin_params

bench_app = typer.Typer(
    help="The benchmark: play R2R / MapGPT-72 / REVERIE / synthetic episodes through the service (or in-process).",
    add_completion=False,
)

Dataset = Annotated[str, typer.Option(help=" | ".join(DATASETS))]
DataDir = Annotated[Path | None, typer.Option(help="default SEVLN_DATA_DIR, else ./data")]


def default_out(dataset: str, mode: str) -> Path:
    return Path("bench-out") / f"{dataset.replace(':', '-')}-{mode}-{time.strftime('%Y%m%d-%H%M%S')}"


def fake_endpoint(base_url: str) -> LLMEndpoint:
    return LLMEndpoint(base_url=base_url, model="fake", timeout_s=60.0)


def write_result(
    ctx: typer.Context, stem: Path, result: dict[str, Any], markdown: Callable[[dict[str, Any], str], str]
) -> None:
    """A checking benchmark's result as STEM.json and STEM.md (with the command that ran it), the Markdown
    printed; exits 1 when the result is not `ok`."""
    result["command"] = command_line(ctx)
    stem.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    text = markdown(result, result["command"])
    stem.with_suffix(".md").write_text(text)
    typer.echo(text)
    if not result["ok"]:
        raise typer.Exit(code=1)


def command_line(ctx: typer.Context) -> str:
    """The command that was run, rebuilt from its parsed options (those at their default left out), for the
    results documents."""
    parts = ctx.command_path.split()
    for param in ctx.command.params:
        value = ctx.params.get(param.name or "")
        if param.param_type_name != "option" or value is None or value == param.default or value == []:
            continue
        opts = list(param.opts)
        if getattr(param, "is_flag", False):
            parts.append(opts[0] if value else list(param.secondary_opts)[0])
        elif isinstance(value, list | tuple):
            for item in value:
                parts += [opts[0], str(item)]
        else:
            parts += [opts[0], str(value)]
    return shlex.join(parts)


@bench_app.callback(invoke_without_command=True)
@bench_app.command("run")
def run(
    ctx: typer.Context,
    dataset: Dataset = "synthetic:test",
    limit: Annotated[
        int | None, typer.Option(min=1, help="first N episodes (default: the whole split)")
    ] = None,
    offset: Annotated[
        int,
        typer.Option(
            min=0, help="skip the first N episodes (after --shuffle): shards of one sample for parallel fills"
        ),
    ] = 0,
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
    store_from: Annotated[
        Path | None,
        typer.Option(help="fill the fresh store first from this JSON Lines file (a run's experiences.jsonl)"),
    ] = None,
    store_size: Annotated[
        int | None, typer.Option(min=0, help="with --store-from: its first N experiences (default: all)")
    ] = None,
    in_process: Annotated[
        bool, typer.Option("--in-process", help="drive the core directly, no HTTP")
    ] = False,
    server: Annotated[str | None, typer.Option(help="service URL (default: start the embedded one)")] = None,
    api_key: Annotated[
        str | None,
        typer.Option(
            envvar="SEVLN_BENCH_API_KEY",
            help="bearer key for --server (an admin key with the evaluator: it registers the episodes as tasks)",
        ),
    ] = None,
    max_steps: Annotated[int, typer.Option(min=1, max=100)] = 15,
    look_past_stop: Annotated[
        int,
        typer.Option(
            min=0,
            max=8,
            help="in-process fills: walk on N places past each stop so reflection judges them too",
        ),
    ] = 0,
    data_dir: DataDir = None,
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
    param: Annotated[
        list[str] | None,
        typer.Option(
            help="NAME=VALUE: override a built-in policy weight or threshold (BuiltinParams; tuning, with "
            "--in-process); repeatable"
        ),
    ] = None,
    label: Annotated[str | None, typer.Option(help="name of the run in reports")] = None,
    out: Annotated[
        Path | None, typer.Option(help="output folder (default bench-out/<dataset>-<mode>-<time>)")
    ] = None,
    quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
    price_prompt: Annotated[
        float,
        typer.Option(min=0, help="LLM cost estimate: price per million uncached prompt tokens (example)"),
    ] = 2.50,
    price_cached: Annotated[
        float, typer.Option(min=0, help="price per million cached prompt tokens (example)")
    ] = 1.25,
    price_completion: Annotated[
        float, typer.Option(min=0, help="price per million completion tokens (example)")
    ] = 10.00,
) -> None:
    """Run the benchmark and write report.json, summary.md, evolution.png and latency.png."""
    if ctx.invoked_subcommand is not None:
        return
    from rich.console import Console

    from bench.fake_llm import FakeLLMServer
    from bench.harness import run_bench, write_experiences
    from bench.report import write_outputs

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
            builtin_params = parse_builtin_params(param or [])
            cfg = BenchConfig.model_validate(
                {
                    "dataset": dataset,
                    "limit": limit,
                    "offset": offset,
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
                    "store_from": store_from,
                    "store_size": store_size,
                    "max_steps": max_steps,
                    "look_past_stop": look_past_stop,
                    "data_dir": data_dir,
                    "llm": llm,
                    "job_timeout_s": job_timeout_s,
                    "torch_threads": torch_threads,
                    "builtin_params": builtin_params,
                    "prices": {
                        "prompt": price_prompt,
                        "cached": price_cached,
                        "completion": price_completion,
                    },
                    "label": label,
                }
            )
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from exc
        problem = cfg.store_problem(external_server=cfg.server is not None)
        if problem:
            raise typer.BadParameter(problem)
        with exit_on_data_problems():
            world = open_world(cfg.dataset, cfg.data_dir, seed=cfg.seed)
        folder = out or default_out(dataset, cfg.mode)
        folder.mkdir(parents=True, exist_ok=True)
        result = asyncio.run(run_bench(cfg, world=world, log_dir=folder, show_progress=not quiet))
    report = write_outputs(result, folder)
    if result.experiences:
        write_experiences(folder / "experiences.jsonl", result.experiences)
    typer.echo(Path(folder / "summary.md").read_text())
    if report.get("plots_skipped"):
        console.print(f"wrote {folder}/report.json and summary.md; plots skipped: {report['plots_skipped']}")
    else:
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

    from bench.report import compare, compare_markdown, load_report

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
    data_dir: DataDir = None,
) -> None:
    """Recompute every metric from the report's trajectories (OutcomeEvaluator) and check they match."""
    from bench.report import load_report, recompute

    report = load_report(report_path)
    cfg = BenchConfig.model_validate(
        {**report["config"], "data_dir": data_dir or report["config"]["data_dir"]}
    )
    with exit_on_data_problems():
        world = open_world(cfg.dataset, cfg.data_dir, seed=cfg.seed)
    problems = recompute(report, world)
    if problems:
        for p in problems[:50]:
            typer.echo(p, err=True)
        typer.echo(f"{len(problems)} disagreements", err=True)
        raise typer.Exit(code=1)
    typer.echo(f"all metrics of {len(report['episodes'])} episodes and the summary recomputed identically")


@bench_app.command("merge")
def merge_cmd(
    shards: Annotated[list[Path], typer.Argument(help="the shards' report.json files (or their folders)")],
    out: Annotated[Path, typer.Option(help="folder for the merged report.json, summary.md and plots")] = Path(
        "bench-out/merged"
    ),
) -> None:
    """Merge the shards of one sample (the same run at several --offset/--limit) into one report, with their
    experiences.jsonl concatenated where they wrote one (a fill's)."""
    from bench.plots import PlotsUnavailable, write_plots
    from bench.report import markdown
    from bench.shards import ShardError, merge, merge_experiences

    try:
        report = merge(shards)
        out.mkdir(parents=True, exist_ok=True)
        fills = merge_experiences(
            [Path(m["report"]) for m in report["merged_from"]], out / "experiences.jsonl"
        )
    except (ShardError, ValueError, OSError) as exc:
        raise typer.BadParameter(str(exc), param_hint="SHARDS") from exc
    try:
        report["plots"] = write_plots(report, out)
    except PlotsUnavailable as exc:
        report["plots"], report["plots_skipped"] = [], str(exc)
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    (out / "summary.md").write_text(markdown(report))
    s = report["summary"]
    typer.echo(
        f"merged {len(shards)} shards, {s['episodes']} episodes: SR {s['sr']:.2f} OSR {s['osr']:.2f} "
        f"SPL {s['spl']:.2f} into {out}" + (f" (and the experiences of {fills})" if fills else "")
    )


@bench_app.command("fig4")
def fig4_cmd(
    reports: Annotated[list[Path], typer.Argument(help="frozen runs' report.json files (or their folders)")],
    out: Annotated[Path, typer.Option(help="folder for fig4.md and fig4.png")] = Path("bench-out/fig4"),
) -> None:
    """Fig. 4 from finished frozen runs at several store sizes (--store-from … --store-size N, reflection off):
    their metrics, each one's SR paired against the smallest store's, and the plot."""
    from bench.paper import entries_figure

    try:
        path = entries_figure(reports, out)
    except (ValueError, OSError) as exc:
        raise typer.BadParameter(str(exc), param_hint="REPORTS") from exc
    typer.echo(path.read_text())


@bench_app.command("perf")
def perf_cmd(
    out: Annotated[Path, typer.Option(help="folder for perf.json and perf.md")] = Path("bench-out/perf"),
    dataset: Dataset = "synthetic:test",
    data_dir: DataDir = None,
    concurrency: Annotated[str, typer.Option(help="robot counts for the throughput figure")] = "1,8,32",
    episodes_per_robot: Annotated[int, typer.Option(min=1)] = 2,
    retrieval_sizes: Annotated[
        str, typer.Option(help="store sizes for retrieval latency")
    ] = "1000,10000,100000",
    lesson_sizes: Annotated[
        str, typer.Option(help="lesson store sizes for the lesson cost figure")
    ] = "1000,10000,100000",
    lesson_store: Annotated[
        Path | None,
        typer.Option(
            help="a fill's experiences.jsonl: measure the lessons' cost on it (its own lessons) instead of "
            "synthetic stores of --lesson-sizes"
        ),
    ] = None,
    llm_delay_ms: Annotated[float, typer.Option(min=0, help="fake LLM answer delay")] = 500.0,
    prompt_episodes: Annotated[int, typer.Option(min=1)] = 10,
    overhead_episodes: Annotated[int, typer.Option(min=1, help="episodes for HTTP vs in-process")] = 30,
    torch_threads: Annotated[int, typer.Option(min=0)] = 1,
    only: Annotated[
        str, typer.Option(help="comma list of: throughput, llm, retrieval, prompt, overhead, lessons")
    ] = "throughput,llm,retrieval,prompt,overhead,lessons",
) -> None:
    """Performance figures: steps/s at 1/8/32 robots (built-in and fake-LLM), retrieval latency, prompt size."""
    from rich.console import Console

    from bench.perf import PerfOptions, perf_markdown, run_perf

    opts = PerfOptions(
        dataset=dataset,
        data_dir=data_dir,
        concurrency=[int(x) for x in concurrency.split(",") if x.strip()],
        episodes_per_robot=episodes_per_robot,
        retrieval_sizes=[int(x) for x in retrieval_sizes.split(",") if x.strip()],
        lesson_sizes=[int(x) for x in lesson_sizes.split(",") if x.strip()],
        lesson_store=lesson_store,
        llm_delay_ms=llm_delay_ms,
        prompt_episodes=prompt_episodes,
        overhead_episodes=overhead_episodes,
        torch_threads=torch_threads,
        parts={p.strip() for p in only.split(",") if p.strip()},
    )
    if lesson_store is not None:  # refused before the other parts run, with a sentence
        from bench.perf import split_lesson_store

        try:
            split_lesson_store(lesson_store)
        except (ValueError, OSError) as exc:
            raise typer.BadParameter(str(exc), param_hint="--lesson-store") from exc
    with exit_on_data_problems():
        world = open_world(dataset, data_dir)
    result = asyncio.run(run_perf(opts, world=world, log=Console(stderr=True).print))
    out.mkdir(parents=True, exist_ok=True)
    (out / "perf.json").write_text(json.dumps(result, indent=1) + "\n")
    text = perf_markdown(result)
    (out / "perf.md").write_text(text)
    typer.echo(text)
    typer.echo(f"wrote {out}/perf.json and perf.md (cpu_count {os.cpu_count()})")


@bench_app.command("load")
def load_cmd(
    ctx: typer.Context,
    out: Annotated[Path, typer.Option(help="folder for load.json, load.md and the logs")],
    robots: Annotated[int, typer.Option(min=1)] = 50,
    duration: Annotated[float, typer.Option(help="seconds during which episodes start")] = 120.0,
    dataset: Dataset = "synthetic:test",
    data_dir: DataDir = None,
    seed: int = 0,
    api: Annotated[
        list[str] | None,
        typer.Option(metavar="URL", help="a running API (give two); omit to start the topology"),
    ] = None,
    database_url: Annotated[
        str | None,
        typer.Option(help="with --api: the servers' database (SQLAlchemy URL; default SEVLN_DATABASE_URL)"),
    ] = None,
    postgres_url: Annotated[
        str | None,
        typer.Option(help="server on which the topology's database is made (default: the local PostgreSQL)"),
    ] = None,
    redis_url: Annotated[
        str | None,
        typer.Option(
            help="Redis database for the topology, flushed (default: database 12 of the local Redis)"
        ),
    ] = None,
    embedder_processes: Annotated[
        int | None, typer.Option(help="SEVLN_EMBEDDER_PROCESSES of the topology's processes")
    ] = None,
    reflection_timeout: float = 120.0,
    request_timeout: float = 60.0,
    fleets: Annotated[
        int,
        typer.Option(
            min=1,
            help="robots split over this many fleets, checked for anything that crossed (with --api the servers "
            "need the keys printed at start; 1: no key, open mode)",
        ),
    ] = 2,
) -> None:
    """Load benchmark of the scaled deployment, checked in PostgreSQL afterwards.

    N concurrent robots across two API processes for a while: zero 5xx, zero lost or duplicated steps, every
    finished session reflected. Without --api it starts the scaled topology as processes (two uvicorn APIs, one `sevln worker`, `chroma
    run`, a fresh database on the local PostgreSQL, a flushed database of the local Redis) and stops it
    afterwards. Writes OUT/load.json and OUT/load.md and prints the Markdown; exits 1 when any check fails."""
    from bench.load import LoadConfig, bootstrap_keys, run_load, write_report
    from bench.topology import (
        DEFAULT_REDIS,
        LOCAL_POSTGRES,
        ScaledTopology,
        conninfo_of,
        missing_requirements,
    )

    if duration <= 0:
        raise typer.BadParameter("--duration must be positive", param_hint="--duration")
    apis = list(api or [])
    if apis and len(apis) < 2:
        raise typer.BadParameter("give --api twice (robot i uses API i % 2)", param_hint="--api")
    with exit_on_data_problems():
        open_world(dataset, data_dir, seed=seed)
    cfg = LoadConfig(
        robots=robots,
        duration_s=duration,
        dataset=dataset,
        data_dir=data_dir,
        seed=seed,
        reflection_timeout_s=reflection_timeout,
        request_timeout_s=request_timeout,
        fleets=fleets,
    )

    def say(line: str) -> None:
        typer.echo(line, err=True)

    if apis:
        database = database_url or os.environ.get("SEVLN_DATABASE_URL")
        if not database:
            say("with --api, give --database-url (or SEVLN_DATABASE_URL) to check the database")
            raise typer.Exit(code=2)
        if fleets > 1:
            say(f"[load] the servers need SEVLN_API_KEYS={bootstrap_keys(cfg)}")
        report = asyncio.run(run_load(cfg, apis, conninfo_of(database)))
    else:
        postgres, redis = postgres_url or LOCAL_POSTGRES, redis_url or DEFAULT_REDIS
        why = missing_requirements(postgres, redis)
        if why:
            say(f"cannot start the scaled topology: {why}")
            raise typer.Exit(code=2)
        topo = ScaledTopology(
            out / "topology",
            postgres_url=postgres,
            redis_url=redis,
            embedder_processes=embedder_processes,
            extra_env={"SEVLN_API_KEYS": bootstrap_keys(cfg)} if fleets > 1 else None,
        )
        say("[load] starting the scaled topology ...")
        with topo:
            say(f"[load] APIs {', '.join(topo.api_urls)}; database {topo.db_name}")
            report = asyncio.run(run_load(cfg, topo.api_urls, topo.conninfo, alive=topo.check_alive))
    typer.echo(write_report(report, out, command_line(ctx)))
    if not report["ok"]:
        say("FAILED:\n" + "\n".join(f"  - {f}" for f in report["failures"]))
        for line in (report["details"]["check_failures"] + report["details"]["robot_errors"])[:20]:
            say(f"    {line}")
        raise typer.Exit(code=1)


@bench_app.command("paper")
def paper_cmd(
    ctx: typer.Context,
    dataset: Dataset = "synthetic:test",
    limit: Annotated[int, typer.Option(min=1)] = 24,
    data_dir: DataDir = None,
    http: Annotated[bool, typer.Option("--http", help="every run through a fresh embedded server")] = False,
    policy: Annotated[str, typer.Option(help="builtin | llm")] = "builtin",
    llm_base_url: str | None = None,
    llm_model: str | None = None,
    llm_api_key: str | None = None,
    seed: Annotated[int, typer.Option(help="the random-walk baseline's seed")] = 0,
    torch_threads: Annotated[int, typer.Option(min=0)] = 1,
    only: Annotated[str, typer.Option(help="comma list of: table1, shots, entries, baseline")] = (
        "table1,shots,entries,baseline"
    ),
    entries: Annotated[str, typer.Option(help="store sizes for the Fig. 4 sweep")] = "0,100,1000,10000",
    store_from: Annotated[
        Path | None,
        typer.Option(
            help="Fig. 4's stores: the first N experiences of this experiences.jsonl (a fill run's)"
        ),
    ] = None,
    out: Annotated[Path, typer.Option(help="folder for results.md, results.json and runs/")] = Path(
        "bench-out/paper"
    ),
) -> None:
    """The paper's experiments in shape (Table 1, Fig. 2, Fig. 4, random walk) into OUT/results.md.

    Every row is one `sevln bench` run with its own report under OUT/runs/."""
    from bench.paper import PARTS, PaperOptions, run_paper

    if policy not in ("builtin", "llm"):
        raise typer.BadParameter("--policy is builtin or llm", param_hint="--policy")
    parts = {p.strip() for p in only.split(",") if p.strip()}
    if parts - set(PARTS):
        raise typer.BadParameter(f"--only takes {', '.join(PARTS)}", param_hint="--only")
    llm = None
    if llm_base_url and llm_model:
        llm = LLMEndpoint(base_url=llm_base_url, model=llm_model, api_key=llm_api_key)
    opts = PaperOptions(
        dataset=dataset,
        limit=limit,
        data_dir=data_dir,
        http=http,
        policy=policy,
        llm=llm,
        seed=seed,
        torch_threads=torch_threads,
        parts=parts,
        entries=[int(x) for x in entries.split(",") if x.strip()],
        store_from=store_from,
        out=out,
        command=command_line(ctx),
    )
    try:
        opts.base_config()
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    with exit_on_data_problems():
        results = asyncio.run(run_paper(opts))
    typer.echo(f"wrote {results}")


@bench_app.command("overhead")
def overhead_cmd(
    episodes: Annotated[int, typer.Option(min=1)] = 40,
    experiences: Annotated[int, typer.Option(min=0)] = 1000,
    shots: Annotated[int, typer.Option(min=0, max=10)] = 2,
    seed: int = 0,
    out: Annotated[Path, typer.Option(help="where the JSON report goes")] = Path(
        "bench-out/service_overhead.json"
    ),
) -> None:
    """Service overhead per step over HTTP (server total − the agent's own time) with a filled store.

    Against the embedded server with N imported experiences; prints the JSON report and writes it to --out."""
    from bench.overhead import OverheadOptions, measure_overhead

    opts = OverheadOptions(episodes=episodes, experiences=experiences, shots=shots, seed=seed)
    report = asyncio.run(measure_overhead(opts))
    out.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(report, indent=2) + "\n"
    out.write_text(text)
    typer.echo(text, nl=False)


# import-load's robots: seconds between an answer and the next step (what moving to the next viewpoint takes).
ROBOT_PACE_S = 0.0


@bench_app.command("import-load")
def import_load_cmd(
    ctx: typer.Context,
    out: Annotated[
        Path, typer.Option(help="folder for import-load.json, import-load.md and the server log")
    ] = Path("bench-out/import-load"),
    lines: Annotated[int, typer.Option(min=1)] = 100_000,
    robots: Annotated[int, typer.Option(min=1)] = 8,
    seed_lines: Annotated[
        int, typer.Option(min=0, help="experiences imported before the robots start")
    ] = 1000,
    baseline: Annotated[float, typer.Option(min=1, help="seconds of steps before the import")] = 60.0,
    after: Annotated[float, typer.Option(min=1, help="seconds of steps after the import")] = 30.0,
    batch: Annotated[int, typer.Option(min=1, max=5000, help="SEVLN_IMPORT_BATCH of the server")] = 256,
    pause: Annotated[float, typer.Option(min=0, max=10, help="SEVLN_IMPORT_PAUSE_S of the server")] = 0.0,
    embedder_processes: Annotated[int | None, typer.Option(help="SEVLN_EMBEDDER_PROCESSES")] = None,
    robot_pace: Annotated[
        float,
        typer.Option(
            min=0,
            max=60,
            help="seconds each robot spends moving between an answer and its next step; 0: as fast as answered",
        ),
    ] = ROBOT_PACE_S,
    seed: int = 0,
) -> None:
    """A large import into the embedded default while robots keep stepping over HTTP.

    Step latency before, during and after a chunked POST /v1/experiences/import of N lines; the import's time and
    rate. Writes OUT/import-load.json and OUT/import-load.md, prints the Markdown; exits 1 when the import did
    not create every line or the step p99 during it is over 250 ms."""
    from bench.import_load import ImportLoadOptions, import_load_markdown, run_import_load

    opts = ImportLoadOptions(
        lines=lines,
        robots=robots,
        seed_lines=seed_lines,
        baseline_s=baseline,
        after_s=after,
        batch=batch,
        pause_s=pause,
        embedder_processes=embedder_processes,
        robot_pace_s=robot_pace,
        seed=seed,
    )
    out.mkdir(parents=True, exist_ok=True)
    result = asyncio.run(run_import_load(opts, out=out, log=lambda line: typer.echo(line, err=True)))
    write_result(ctx, out / "import-load", result, import_load_markdown)


@bench_app.command("abuse")
def abuse_cmd(
    ctx: typer.Context,
    out: Annotated[Path, typer.Option(help="folder for abuse.json, abuse.md and the server log")] = Path(
        "bench-out/abuse"
    ),
    robots: Annotated[int, typer.Option(min=1, help="fleet A's robots")] = 8,
    before: Annotated[float, typer.Option(min=1, help="seconds of fleet A alone first")] = 45.0,
    abuse: Annotated[float, typer.Option(min=1, help="seconds of fleet B at the caps")] = 45.0,
    after: Annotated[float, typer.Option(min=1, help="seconds of fleet A alone after")] = 20.0,
    ws_guesses: Annotated[int, typer.Option(min=0, help="WebSocket handshakes with bad tokens")] = 100,
    loops: Annotated[
        str, typer.Option(help="fleet B's loops, comma-separated: finish, keyless, guesses, metadata")
    ] = "finish,keyless,guesses,metadata",
    seed: int = 0,
) -> None:
    """One fleet at every cap while another fleet's robots step: heavy finishes, keyless 29 MB bodies, key
    guesses, metadata and quota at their caps.

    Writes OUT/abuse.json and OUT/abuse.md, prints the Markdown; exits 1 when fleet A's step or create p99
    during the abuse is over 1.5 times its p99 before, or any of A's requests failed."""
    from bench.abuse import AbuseOptions, abuse_markdown, run_abuse

    chosen = tuple(name.strip() for name in loops.split(",") if name.strip())
    unknown = sorted(set(chosen) - {"finish", "keyless", "guesses", "metadata"})
    if unknown or not chosen:
        raise typer.BadParameter(f"unknown loops {unknown}; choose from finish, keyless, guesses, metadata")
    opts = AbuseOptions(
        robots=robots,
        before_s=before,
        abuse_s=abuse,
        after_s=after,
        ws_guesses=ws_guesses,
        loops=chosen,
        seed=seed,
    )
    out.mkdir(parents=True, exist_ok=True)
    result = asyncio.run(run_abuse(opts, out=out, log=lambda line: typer.echo(line, err=True)))
    write_result(ctx, out / "abuse", result, abuse_markdown)
