"""Service overhead per step over real HTTP: the HTTP robot drives synthetic episodes against the embedded server.

The store is seeded with N experiences (default 1,000) through POST /v1/experiences/import. For every step the
server reports `server_timing.total_ms` (its whole handling of the step) and `policy_ms` (the agent's own step:
scene text, built-in policy, LLM when used); overhead = total − policy. The client-side round trip minus policy
time (HTTP, JSON, uvicorn included) is reported beside it. Not a timed test: run it by hand.

    sevln bench overhead --episodes 40 --experiences 1000
"""

from __future__ import annotations

import os
import random
from dataclasses import dataclass
from typing import Any

from app.core.landmarks import OBJECTS, ROOMS, STRUCTURES
from app.sim.synthetic import SyntheticWorld
from bench.distribution import distribution
from bench.http_robot import CONTRACT_MAX_STEPS, HttpRobot, expect, http_client
from bench.perf import synthetic_experience
from bench.server import EmbeddedServer

TERMS = " ".join(ROOMS + OBJECTS + STRUCTURES).split()
TARGET_P50_MS = 10.0
TARGET_P99_MS = 40.0


@dataclass(frozen=True)
class OverheadOptions:
    episodes: int = 40
    experiences: int = 1000
    shots: int = 2
    seed: int = 0


def seed_lines(count: int, rng: random.Random) -> bytes:
    """`count` plausible experiences as JSON Lines (random landmark sets, one revised decision each)."""
    lines = [synthetic_experience(i, rng, TERMS, prefix="exp_bench").model_dump_json() for i in range(count)]
    return ("\n".join(lines) + "\n").encode()


async def measure_overhead(opts: OverheadOptions) -> dict[str, Any]:
    """The figures of one run: per-step server overhead, client round trip minus policy, and policy time."""
    rng = random.Random(opts.seed)
    world = SyntheticWorld(seed=opts.seed, houses=4)
    episodes = world.episodes("synthetic:test")[: opts.episodes]
    server: list[float] = []
    rtt: list[float] = []
    policy: list[float] = []
    # Torch's default thread count, as `sevln serve` runs (torch_threads=0 leaves it alone).
    with EmbeddedServer(worker_poll_s=0.5, torch_threads=0) as embedded:
        async with http_client(embedded.url, api_key=None, concurrency=1) as client:
            robot = HttpRobot(client, world)
            imported = expect(
                await client.post(
                    "/v1/experiences/import?keep_status=true",  # seeded active, as written
                    content=seed_lines(opts.experiences, rng),
                    headers={"content-type": "application/x-ndjson"},
                    timeout=900,
                ),
                200,
            )
            for scan in sorted({e.scan for e in episodes}):
                await robot.ensure_environment(scan)
            for episode in episodes:
                body = {
                    "instruction": episode.instruction,
                    "environment_id": episode.scan,
                    "config": {"shots": opts.shots},
                }
                session = await robot.create_session(body)
                sid = str(session["id"])
                walk = await robot.drive(sid, episode, max_steps=CONTRACT_MAX_STEPS)
                for step, wall in zip(walk.steps, walk.step_ms, strict=True):
                    timing = step["server_timing"]
                    server.append(timing["total_ms"] - timing["policy_ms"])
                    rtt.append(wall - timing["policy_ms"])
                    policy.append(timing["policy_ms"])
                await robot.finish(sid, {"reference_path": episode.path})
            indexed = await robot.indexed_count()
    overhead = distribution(server)
    return {
        "experiences_imported": imported,
        "experiences_indexed": indexed,
        "episodes": len(episodes),
        "steps": len(server),
        "cpu_count": os.cpu_count(),
        "server_overhead_ms": overhead,
        "client_roundtrip_minus_policy_ms": distribution(rtt),
        "policy_ms": distribution(policy),
        "targets": {"p50_ms": TARGET_P50_MS, "p99_ms": TARGET_P99_MS},
        "meets_targets": overhead["p50"] <= TARGET_P50_MS and overhead["p99"] <= TARGET_P99_MS,
    }
