"""Import under load: a large POST /v1/experiences/import into the embedded default (SQLite + Chroma
PersistentClient, the uvicorn server `sevln serve` runs) while robots keep stepping over real HTTP.

Phases, with the robots (built-in policy, bench.http_robot.HttpRobot) stepping throughout:
  seed      import `seed` experiences (so retrieval has something to find), not timed;
  baseline  `baseline_s` seconds of steps without an import;
  import    the `lines`-line file streamed as a chunked upload (no Content-Length), timed;
  after     `after_s` seconds of steps without an import, on the full store.
A step counts in the phase during which it was sent. The server's own import settings (batch size, pause) are
set through SEVLN_IMPORT_BATCH / SEVLN_IMPORT_PAUSE_S. `sevln bench import-load` is the command line.
"""

from __future__ import annotations

import asyncio
import os
import random
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import httpx

from app.core.landmarks import OBJECTS, ROOMS, STRUCTURES
from app.sim.synthetic import SyntheticWorld
from bench.distribution import distribution
from bench.http_robot import CONTRACT_MAX_STEPS, Exchange, HttpRobot, RobotError, expect, http_client
from bench.perf import synthetic_experience
from bench.server import EmbeddedServer

TERMS = " ".join(ROOMS + OBJECTS + STRUCTURES).split()
TARGET_P99_MS = 250.0
UPLOAD_CHUNK = 64 * 1024
PHASES = ("baseline", "import", "after")


@dataclass(frozen=True)
class ImportLoadOptions:
    lines: int = 100_000
    robots: int = 8
    seed_lines: int = 1_000
    baseline_s: float = 60.0
    after_s: float = 30.0
    batch: int = 256
    pause_s: float = 0.0
    embedder_processes: int | None = None
    robot_pace_s: float = 0.0
    seed: int = 0


class _Server(EmbeddedServer):
    """The embedded server with the import's batch size and pause set."""

    def __init__(self, opts: ImportLoadOptions, log_path: Path | None) -> None:
        super().__init__(log_path=log_path, worker_poll_s=0.5, embedder_processes=opts.embedder_processes)
        self.opts = opts

    def environment(self, var_dir: Path) -> dict[str, str]:
        env = super().environment(var_dir)
        env["SEVLN_IMPORT_BATCH"] = str(self.opts.batch)
        env["SEVLN_IMPORT_PAUSE_S"] = str(self.opts.pause_s)
        return env


def experience_lines(count: int, *, seed: int, prefix: str) -> bytes:
    """`count` synthetic experiences (bench.perf.synthetic_experience) as JSON Lines."""
    rng = random.Random(seed)
    return b"".join(
        synthetic_experience(i, rng, TERMS, prefix=prefix).model_dump_json().encode() + b"\n"
        for i in range(count)
    )


async def _chunks(data: bytes) -> AsyncIterator[bytes]:
    for start in range(0, len(data), UPLOAD_CHUNK):
        yield data[start : start + UPLOAD_CHUNK]


class SteppingRobots:
    """N robots looping over the synthetic episodes until told to stop; every step's and create's send time and
    latency (bench.import_load and bench.abuse time their phases by these)."""

    def __init__(
        self, client: httpx.AsyncClient, world: SyntheticWorld, robots: int, pace_s: float = 0.0
    ) -> None:
        self.timings: dict[str, list[tuple[float, float]]] = {"step": [], "create": []}  # (sent at; ms)
        self.errors: list[str] = []
        self.failed = 0
        self.stopping = False
        self.world = world
        self.episodes = world.episodes("synthetic:test")
        self.robot = HttpRobot(client, world, on_exchange=self._record)
        self.count = robots
        self.pace_s = pace_s

    def _record(self, exchange: Exchange) -> None:
        if exchange.kind in self.timings:
            self.timings[exchange.kind].append((exchange.started, exchange.ms))
        if exchange.status == 0 or exchange.status >= 500:
            self.failed += 1

    async def _one(self, index: int) -> None:
        n = 0
        while not self.stopping:
            episode = self.episodes[(index + n * self.count) % len(self.episodes)]
            n += 1
            try:
                await self.robot.ensure_environment(episode.scan)
                session = await self.robot.create_session(
                    {"instruction": episode.instruction, "environment_id": episode.scan}
                )
                await self.robot.drive(
                    str(session["id"]), episode, max_steps=CONTRACT_MAX_STEPS, pace_s=self.pace_s
                )
                await self.robot.finish(str(session["id"]), {"reference_path": list(episode.path)})
            except (RobotError, httpx.HTTPError) as exc:
                self.errors.append(f"robot {index}: {type(exc).__name__}: {exc}"[:300])
                await asyncio.sleep(0.5)

    def start(self) -> list[asyncio.Task[None]]:
        return [asyncio.create_task(self._one(i)) for i in range(self.count)]

    def between(self, start: float, end: float, kind: str = "step") -> list[float]:
        return [ms for at, ms in self.timings[kind] if start <= at < end]


async def run_import_load(
    opts: ImportLoadOptions, *, out: Path, log: Callable[[str], None] = print
) -> dict[str, Any]:
    """Run the phases and return the figures (import rate and time, step latency per phase, the checks)."""
    load_before = os.getloadavg()
    log(f"[import-load] generating {opts.lines} + {opts.seed_lines} lines ...")
    seed_file = await asyncio.to_thread(
        experience_lines, opts.seed_lines, seed=opts.seed + 1, prefix="exp_seed"
    )
    big_file = await asyncio.to_thread(experience_lines, opts.lines, seed=opts.seed, prefix="exp_load")
    world = SyntheticWorld(seed=opts.seed, houses=4)
    marks: dict[str, float] = {}
    with _Server(opts, out / "server.log") as server:
        async with (
            http_client(server.url, api_key=None, concurrency=opts.robots) as client,
            httpx.AsyncClient(base_url=server.url, timeout=None) as uploader,
        ):
            seeded = expect(
                await uploader.post("/v1/experiences/import", content=seed_file, headers=_JSONL), 200
            )
            robots = SteppingRobots(client, world, opts.robots, opts.robot_pace_s)
            tasks = robots.start()
            await asyncio.sleep(10.0)  # warm-up: environments registered, caches filled; not counted
            marks["baseline"] = time.perf_counter()
            log(f"[import-load] baseline for {opts.baseline_s:g} s ...")
            await asyncio.sleep(opts.baseline_s)
            marks["import"] = time.perf_counter()
            log(f"[import-load] importing {opts.lines} lines ({len(big_file) / 1e6:.1f} MB, chunked) ...")
            resp = await uploader.post("/v1/experiences/import", content=_chunks(big_file), headers=_JSONL)
            marks["after"] = time.perf_counter()
            imported = expect(resp, 200)
            import_s = marks["after"] - marks["import"]
            log(f"[import-load] imported in {import_s:.1f} s: {imported}; after for {opts.after_s:g} s ...")
            await asyncio.sleep(opts.after_s)
            marks["end"] = time.perf_counter()
            robots.stopping = True
            await asyncio.gather(*tasks)
            indexed = await robots.robot.indexed_count()
    bounds = {"baseline": ("baseline", "import"), "import": ("import", "after"), "after": ("after", "end")}
    steps = {name: distribution(robots.between(marks[a], marks[b])) for name, (a, b) in bounds.items()}
    expected = opts.seed_lines + opts.lines
    failures = []
    if imported != {"created": opts.lines, "updated": 0, "skipped": 0}:
        failures.append(f"the import answered {imported}, not {opts.lines} created")
    if indexed is not None and indexed < expected:
        failures.append(f"the index holds {indexed} experiences, fewer than the {expected} imported")
    if steps["import"]["p99"] > TARGET_P99_MS:
        failures.append(
            f"step p99 during the import is {steps['import']['p99']:.0f} ms (> {TARGET_P99_MS:g})"
        )
    if robots.failed:
        failures.append(f"{robots.failed} robot requests got a 5xx or no answer")
    return {
        "options": asdict(opts),
        "cpu_count": os.cpu_count(),
        "loadavg_before": [round(x, 2) for x in load_before],
        "loadavg_after": [round(x, 2) for x in os.getloadavg()],
        "seeded": seeded,
        "imported": imported,
        "import_s": round(import_s, 1),
        "import_lines_per_s": round(opts.lines / import_s, 1),
        "import_mb": round(len(big_file) / 1e6, 1),
        "experiences_indexed": indexed,
        "step_ms": steps,
        "robot_errors": robots.errors[:20],
        "failures": failures,
        "ok": not failures,
    }


_JSONL = {"content-type": "application/x-ndjson"}


def import_load_markdown(result: dict[str, Any], command: str) -> str:
    """The figures as the Markdown of docs/benchmarks.md's "Import under load"."""
    o = result["options"]
    rows = [
        f"| {name} | {result['step_ms'][name]['n']} | {result['step_ms'][name]['p50']:.1f} | "
        f"{result['step_ms'][name]['p99']:.1f} | {result['step_ms'][name]['max']:.1f} |"
        for name in PHASES
    ]
    return "\n".join(
        [
            f"`{command}` — {o['lines']:,} lines ({result['import_mb']} MB, chunked) into the embedded default "
            f"while {o['robots']} robots step (built-in policy); batch {o['batch']}, pause {o['pause_s']:g} s; "
            f"{result['cpu_count']} CPUs, load average {result['loadavg_before'][0]:.2f} before, "
            f"{result['loadavg_after'][0]:.2f} after.",
            "",
            f"Import: {result['import_s']:.1f} s, {result['import_lines_per_s']:.0f} lines/s "
            f"({result['imported']}); index holds {result['experiences_indexed']}.",
            "",
            "| phase | steps | p50 ms | p99 ms | max ms |",
            "|---|---:|---:|---:|---:|",
            *rows,
            "",
            "ok" if result["ok"] else "FAILED: " + "; ".join(result["failures"]),
            "",
        ]
    )
