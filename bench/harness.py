"""Run a benchmark: open the world and a backend (HTTP service or in-process), play episodes, collect records."""

from __future__ import annotations

import asyncio
import random
import time
from collections.abc import AsyncIterator, Callable, Sequence
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import httpx

from app.core.experience import Experience
from app.core.ports import Embedder
from app.sim.world import Episode, NavigationWorld
from app.sim.worlds import open_world
from bench.config import BenchConfig
from bench.http_backend import HttpBackend
from bench.http_robot import http_client
from bench.provenance import code_commit
from bench.records import EpisodeRecord


class Backend(Protocol):
    """What the harness needs from a backend: play one episode, and say how big the store is."""

    mode: str

    async def prepare(self, cfg: BenchConfig) -> None: ...

    async def store_size(self) -> int: ...

    async def indexed_count(self) -> int | None: ...

    async def run_episode(
        self, index: int, episode: Episode, cfg: BenchConfig, before: int
    ) -> EpisodeRecord: ...

    async def aclose(self) -> None: ...

    async def load(self, experiences: list[Experience]) -> int:
        """Put experiences into the store before the run (a frozen store built from a fill); how many went in."""
        ...

    async def created(self) -> list[Experience]:
        """The experiences reflection wrote during the run, in the order they were written."""
        ...


@dataclass
class BenchResult:
    """A finished (or failed part-way) run."""

    config: BenchConfig
    records: list[EpisodeRecord]
    wall_s: float
    started_at: float
    store_start: int
    store_end: int | None
    backend: dict[str, Any] = field(default_factory=dict)
    error: str | None = None
    planned: int = 0
    experiences: list[Experience] = field(default_factory=list)
    # read when the run starts: the code a long run ran, whatever lands meanwhile
    git_commit: str | None = None


def select_episodes(world: NavigationWorld, cfg: BenchConfig) -> list[Episode]:
    """Dataset order (the paper's protocol), or a seeded shuffle with --shuffle; then, past --offset, the first
    --limit."""
    episodes = world.episodes(cfg.dataset)
    if cfg.shuffle:
        random.Random(cfg.seed).shuffle(episodes)
    episodes = episodes[cfg.offset :]
    return episodes[: cfg.limit] if cfg.limit is not None else episodes


def load_embedder() -> Embedder:
    from app.adapters.embedder import SentenceTransformerEmbedder

    return SentenceTransformerEmbedder()


def set_torch_threads(threads: int) -> None:
    """torch.set_num_threads for this process (0 leaves torch's default)."""
    if threads > 0:
        import torch

        torch.set_num_threads(threads)


@asynccontextmanager
async def open_backend(
    cfg: BenchConfig,
    world: NavigationWorld,
    *,
    embedder: Embedder | None = None,
    client: httpx.AsyncClient | None = None,
    log_dir: Path | None = None,
) -> AsyncIterator[tuple[Backend, dict[str, Any]]]:
    """The backend for cfg.mode, started and checked; yields it with a description for the report."""
    problem = cfg.store_problem(external_server=client is not None or cfg.server is not None)
    if problem:
        raise ValueError(problem)
    if cfg.mode == "in-process":
        from bench.inprocess import InProcessBackend

        set_torch_threads(cfg.torch_threads)
        model = embedder if embedder is not None else await asyncio.to_thread(load_embedder)
        backend_ip = InProcessBackend.create(world, cfg, model)
        inner = backend_ip.agent.retriever.index
        try:
            await backend_ip.prepare(cfg)
            yield backend_ip, {"mode": "in-process", "index": type(inner).__name__}
        finally:
            await backend_ip.aclose()
        return
    if client is not None:
        backend = HttpBackend(client, world)
        await backend.prepare(cfg)
        yield backend, {"mode": "http", "server": str(client.base_url), "embedded": False}
        return
    if cfg.server is not None:
        async with http_client(cfg.server, api_key=cfg.api_key, concurrency=cfg.concurrency) as remote:
            backend = HttpBackend(remote, world)
            await backend.prepare(cfg)
            yield backend, {"mode": "http", "server": cfg.server, "embedded": False}
        return
    from bench.server import EmbeddedServer

    var_dir = None if cfg.fresh_store else cfg.store_dir
    log_path = log_dir / "server.log" if log_dir is not None else None
    # One robot: the model in the server process, as in-process runs it (its worker processes cost ~1 ms per
    # uncached embedding in hand-offs and pay off only when robots run concurrently; docs/benchmarks.md).
    embedder_processes = cfg.server_embedder_processes()
    server = EmbeddedServer(
        var_dir=var_dir,
        llm=cfg.llm,
        log_path=log_path,
        torch_threads=cfg.torch_threads,
        embedder_processes=embedder_processes,
    )
    t0 = time.perf_counter()
    await asyncio.to_thread(server.start)
    startup_s = time.perf_counter() - t0
    try:
        async with http_client(server.url, api_key=None, concurrency=cfg.concurrency) as local:
            backend = HttpBackend(local, world)
            await backend.prepare(cfg)
            info = {
                "mode": "http",
                "server": server.url,
                "embedded": True,
                "startup_s": round(startup_s, 2),
                "embedder_processes": "server default" if embedder_processes is None else embedder_processes,
            }
            if var_dir is not None:
                info["store_dir"] = str(var_dir)
            yield backend, info
    finally:
        await asyncio.to_thread(server.stop)


ProgressFn = Callable[[EpisodeRecord, Sequence[EpisodeRecord]], None]


async def play(
    backend: Backend,
    episodes: Sequence[Episode],
    cfg: BenchConfig,
    *,
    on_episode: ProgressFn | None = None,
    first_index: int = 0,
) -> tuple[list[EpisodeRecord], str | None]:
    """N robots (cfg.concurrency) take episodes in dataset order; the first failure stops new episodes."""
    queue: asyncio.Queue[tuple[int, Episode]] = asyncio.Queue()
    for i, ep in enumerate(episodes):
        queue.put_nowait((first_index + i, ep))
    done: list[EpisodeRecord] = []
    errors: list[str] = []

    async def robot() -> None:
        while not errors:
            try:
                index, episode = queue.get_nowait()
            except asyncio.QueueEmpty:
                return
            try:
                before = await backend.store_size()
                record = await backend.run_episode(index, episode, cfg, before)
            except Exception as exc:  # noqa: BLE001 - reported with the episode, the run stops
                errors.append(f"episode {episode.id} ({episode.scan}): {type(exc).__name__}: {exc}")
                return
            done.append(record)
            if on_episode is not None:
                on_episode(record, done)

    await asyncio.gather(*(robot() for _ in range(min(cfg.concurrency, max(len(episodes), 1)))))
    done.sort(key=lambda r: r.index)
    return done, (errors[0] if errors else None)


def _live(records: Sequence[EpisodeRecord], key: str) -> float:
    return 100.0 * sum(r.metrics[key] for r in records) / len(records) if records else 0.0


async def run_bench(
    cfg: BenchConfig,
    *,
    world: NavigationWorld | None = None,
    embedder: Embedder | None = None,
    client: httpx.AsyncClient | None = None,
    log_dir: Path | None = None,
    show_progress: bool = True,
    warmup: BenchConfig | None = None,
) -> BenchResult:
    """One benchmark run end to end, with a rich progress bar showing the live SR/OSR/SPL.

    With `warmup`, its episodes are played first on the same backend (filling the store, e.g. for the paper's
    experience-size sweep); the run's figures start after them."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    world = world or open_world(cfg.dataset, cfg.data_dir, seed=cfg.seed)
    episodes = select_episodes(world, cfg)
    started_at = time.time()
    commit = code_commit()
    async with open_backend(cfg, world, embedder=embedder, client=client, log_dir=log_dir) as (backend, info):
        if cfg.store_from is not None:
            await backend.load(read_experiences(cfg.store_from, cfg.store_size))
        if warmup is not None:
            _warm, warm_error = await play(backend, select_episodes(world, warmup), warmup)
            if warm_error:
                raise RuntimeError(f"the warm-up stopped: {warm_error}")
        store_start = await backend.store_size()
        columns = (
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TextColumn("SR {task.fields[sr]:.1f}  OSR {task.fields[osr]:.1f}  SPL {task.fields[spl]:.1f}"),
            TextColumn("store {task.fields[store]}  {task.fields[sps]:.1f} steps/s"),
        )
        t0 = time.perf_counter()
        with Progress(*columns, disable=not show_progress) as bar:
            task = bar.add_task(
                cfg.describe(), total=len(episodes), sr=0.0, osr=0.0, spl=0.0, store=store_start, sps=0.0
            )

            def tick(record: EpisodeRecord, done: Sequence[EpisodeRecord]) -> None:
                elapsed = max(time.perf_counter() - t0, 1e-9)
                bar.update(
                    task,
                    advance=1,
                    sr=_live(done, "sr"),
                    osr=_live(done, "osr"),
                    spl=_live(done, "spl"),
                    store=record.experiences_before + len(record.experience_ids),
                    sps=sum(r.steps for r in done) / elapsed,
                )

            records, error = await play(backend, episodes, cfg, on_episode=tick)
        wall = time.perf_counter() - t0
        store_end = await backend.indexed_count()
        created = await backend.created()
    return BenchResult(
        config=cfg,
        records=records,
        wall_s=wall,
        started_at=started_at,
        store_start=store_start,
        store_end=store_end,
        backend=info,
        error=error,
        git_commit=commit,
        planned=len(episodes),
        experiences=created,
    )


def read_experiences(path: Path, limit: int | None = None) -> list[Experience]:
    """The first `limit` experiences of a JSON Lines file (a fill's experiences.jsonl, or a service export)."""
    out: list[Experience] = []
    with path.open(encoding="utf-8") as fh:
        for number, line in enumerate(fh, start=1):
            if limit is not None and len(out) >= limit:
                break
            if line.strip():
                try:
                    out.append(Experience.model_validate_json(line))
                except ValueError as exc:
                    raise ValueError(f"{path} line {number} is not an experience: {exc}") from exc
    if limit is not None and len(out) < limit:
        raise ValueError(f"{path} holds {len(out)} experiences, fewer than --store-size {limit}")
    return out


def write_experiences(path: Path, experiences: Sequence[Experience]) -> None:
    """Experiences as JSON Lines (what `--store-from` and POST /v1/experiences/import read)."""
    with path.open("w", encoding="utf-8") as fh:
        for exp in experiences:
            fh.write(exp.model_dump_json() + "\n")
