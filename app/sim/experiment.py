"""`sevln run`: the built-in policy in-process on a text world, with a progress bar and a metrics table."""

from __future__ import annotations

import asyncio
import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Annotated

import typer

from app.core.agent import NavigationAgent
from app.core.episode import AgentConfig
from app.sim.data import DataDirError, exit_on_data_problems
from app.sim.runner import EpisodeReport, EpisodeRunner, summary
from app.sim.world import NavigationWorld
from app.sim.worlds import open_world


def in_process_agent() -> NavigationAgent:
    """The embedded default: real MiniLM embedder, in-memory experience and lesson indexes, built-in policy."""
    from app.adapters.embedder import SentenceTransformerEmbedder
    from app.adapters.memory_index import InMemoryExperienceIndex
    from app.adapters.memory_lessons import InMemoryLessonIndex
    from app.core.builtin_policy import BuiltinPolicy
    from app.core.retrieval import ExperienceRetriever

    embedder = SentenceTransformerEmbedder()
    return NavigationAgent(
        retriever=ExperienceRetriever(
            embedder, InMemoryExperienceIndex(), InMemoryLessonIndex(embedder.dimension)
        ),
        policies={"builtin": BuiltinPolicy(embedder)},
    )


async def run_in_process(
    world: NavigationWorld,
    dataset: str,
    *,
    limit: int | None,
    config: AgentConfig,
    show_progress: bool = True,
) -> list[EpisodeReport]:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    episodes = world.episodes(dataset, limit)
    runner = EpisodeRunner(world, in_process_agent(), config)
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        TextColumn("SR {task.fields[sr]:.1f}%  OSR {task.fields[osr]:.1f}%"),
        disable=not show_progress,
    ) as bar:
        task = bar.add_task(dataset, total=len(episodes), sr=0.0, osr=0.0)
        done: list[EpisodeReport] = []

        def tick(report: EpisodeReport) -> None:
            done.append(report)
            n = len(done)
            bar.update(
                task,
                advance=1,
                sr=100.0 * sum(r.metrics["sr"] for r in done) / n,
                osr=100.0 * sum(r.metrics["osr"] for r in done) / n,
            )

        return await runner.run(episodes, progress=tick)


def run_command(
    dataset: Annotated[
        str,
        typer.Option(
            help="r2r:val_unseen | r2r:val_seen | r2r:train | mapgpt72 | reverie:val_unseen | synthetic:test"
        ),
    ] = "synthetic:test",
    limit: Annotated[int | None, typer.Option(help="first N episodes (default: all)")] = None,
    reflection: Annotated[
        bool, typer.Option(help="reflect after each episode and store the experience")
    ] = True,
    shots: Annotated[int, typer.Option(min=0, max=10, help="experiences retrieved per episode (N-shot)")] = 2,
    data_dir: Annotated[
        Path | None, typer.Option(help="data directory (default SEVLN_DATA_DIR, else ./data)")
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="write report.json (per-episode trajectories) here")
    ] = None,
) -> None:
    """Run the built-in policy in-process on a text world and print NE/OSR/SR/SPL/nDTW."""
    from rich.console import Console
    from rich.table import Table

    with exit_on_data_problems():
        try:
            world = open_world(dataset, data_dir)
        except DataDirError:
            raise
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--dataset") from exc
    config = AgentConfig(shots=shots if reflection else 0, reflection=reflection)
    t0 = time.perf_counter()
    reports = asyncio.run(run_in_process(world, dataset, limit=limit, config=config))
    wall = time.perf_counter() - t0
    result = summary(reports)
    table = Table(title=f"built-in policy on {dataset} ({'with' if reflection else 'without'} reflection)")
    for col in ("episodes", "ne", "osr", "sr", "spl", "ndtw", "sdtw", "cls", "tl"):
        table.add_column(col.upper() if col != "episodes" else "episodes", justify="right")
    table.add_row(
        *(
            f"{result[c]:.0f}" if c == "episodes" else f"{result[c]:.2f}"
            for c in ("episodes", "ne", "osr", "sr", "spl", "ndtw", "sdtw", "cls", "tl")
        )
    )
    console = Console()
    console.print(table)
    console.print(
        f"{wall:.1f} s wall, {1000 * wall / max(len(reports), 1):.0f} ms per episode; "
        f"experiences in store at the end: {reports[-1].experiences_in_store if reports else 0}"
    )
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        payload = {
            "dataset": dataset,
            "config": config.model_dump(),
            "summary": result,
            "wall_s": wall,
            "episodes": [asdict(r) for r in reports],
        }
        (out / "report.json").write_text(json.dumps(payload, indent=1))
        console.print(f"wrote {out / 'report.json'}")
