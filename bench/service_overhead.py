"""Service overhead per step over real HTTP: a robot drives synthetic episodes against a uvicorn server.

The store is seeded with N experiences (default 1,000) through POST /v1/experiences/import. For every step the
server reports `server_timing.total_ms` (its whole handling of the step) and `policy_ms` (the agent's own step:
scene text, built-in policy, LLM when used); overhead = total − policy. The client-side round trip minus policy
time (HTTP, JSON, uvicorn included) is reported beside it. Not a timed test: run it by hand.

    .venv/bin/python bench/service_overhead.py --episodes 40 --experiences 1000
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from app.bench.perf import synthetic_experience  # noqa: E402
from app.bench.server import EmbeddedServer  # noqa: E402
from app.core.landmarks import OBJECTS, ROOMS, STRUCTURES  # noqa: E402
from app.sim.synthetic import SyntheticWorld  # noqa: E402

TERMS = " ".join(ROOMS + OBJECTS + STRUCTURES).split()


def seed_lines(count: int, rng: random.Random) -> bytes:
    """`count` plausible experiences as JSON Lines (random landmark sets, one revised decision each)."""
    lines = [synthetic_experience(i, rng, TERMS, prefix="exp_bench").model_dump_json() for i in range(count)]
    return ("\n".join(lines) + "\n").encode()


def pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, round(q / 100 * (len(ordered) - 1))))]


def summary(values: list[float]) -> dict[str, float]:
    return {
        "p50": round(pct(values, 50), 3),
        "p90": round(pct(values, 90), 3),
        "p99": round(pct(values, 99), 3),
        "mean": round(statistics.fmean(values), 3),
        "max": round(max(values), 3),
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    rng = random.Random(args.seed)
    world = SyntheticWorld(seed=args.seed, houses=4)
    episodes = world.episodes("synthetic:test")[: args.episodes]
    # Torch's default thread count, as `sevln serve` runs (torch_threads=0 leaves it alone).
    with (
        EmbeddedServer(worker_poll_s=0.5, torch_threads=0) as embedded,
        httpx.Client(base_url=embedded.url, timeout=60) as client,
    ):
        imported = client.post(
            "/v1/experiences/import",
            content=seed_lines(args.experiences, rng),
            headers={"content-type": "application/x-ndjson"},
            timeout=900,
        ).json()
        server, rtt, policy = [], [], []
        for scan in sorted({e.scan for e in episodes}):
            client.put(f"/v1/environments/{scan}", json=world.environment_wire(scan)).raise_for_status()
        for episode in episodes:
            session = client.post(
                "/v1/sessions",
                json={
                    "instruction": episode.instruction,
                    "environment_id": episode.scan,
                    "config": {"shots": args.shots},
                },
            ).json()
            vp, heading = episode.start, episode.heading
            for index in range(100):
                obs = world.observe(episode.scan, vp, heading).model_dump(mode="json")
                t0 = time.perf_counter()
                resp = client.post(
                    f"/v1/sessions/{session['id']}/steps",
                    json={"step_index": index, "observation": obs},
                )
                elapsed = (time.perf_counter() - t0) * 1000.0
                resp.raise_for_status()
                step = resp.json()
                timing = step["server_timing"]
                server.append(timing["total_ms"] - timing["policy_ms"])
                rtt.append(elapsed - timing["policy_ms"])
                policy.append(timing["policy_ms"])
                if step["action"]["type"] == "move":
                    nxt = step["action"]["viewpoint_id"]
                    heading = world.heading_after_move(episode.scan, vp, nxt)
                    vp = nxt
                if step["done"]:
                    break
            client.post(
                f"/v1/sessions/{session['id']}/finish", json={"reference_path": episode.path}
            ).raise_for_status()
        indexed = client.get("/readyz").json()["checks"]["experiences_indexed"]
    return {
        "experiences_imported": imported,
        "experiences_indexed": indexed,
        "episodes": len(episodes),
        "steps": len(server),
        "cpu_count": os.cpu_count(),
        "server_overhead_ms": summary(server),
        "client_roundtrip_minus_policy_ms": summary(rtt),
        "policy_ms": summary(policy),
        "targets": {"p50_ms": 10.0, "p99_ms": 40.0},
        "meets_targets": pct(server, 50) <= 10.0 and pct(server, 99) <= 40.0,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--experiences", type=int, default=1000)
    parser.add_argument("--shots", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=REPO / "bench-out" / "service_overhead.json")
    args = parser.parse_args()
    report = run(args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
