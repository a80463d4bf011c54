"""Quick in-process evaluation of the built-in policy on an R2R split (used for tuning on val_seen/train).

python bench/eval_builtin.py --split r2r:val_seen --limit 300 [--reflection] [--param w_turn=0.6 ...]
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.adapters.embedder import SentenceTransformerEmbedder  # noqa: E402
from app.adapters.memory_index import InMemoryExperienceIndex  # noqa: E402
from app.core.agent import NavigationAgent  # noqa: E402
from app.core.builtin_policy import BuiltinParams, BuiltinPolicy  # noqa: E402
from app.core.episode import AgentConfig  # noqa: E402
from app.core.retrieval import ExperienceRetriever  # noqa: E402
from app.sim.r2r import R2RTextWorld  # noqa: E402
from app.sim.runner import EpisodeRunner, summary  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--split", default="r2r:val_seen")
    ap.add_argument("--limit", type=int, default=300)
    ap.add_argument("--reflection", action="store_true")
    ap.add_argument("--shots", type=int, default=2)
    ap.add_argument("--param", action="append", default=[])
    ap.add_argument("--data-dir", default=os.environ.get("SEVLN_DATA_DIR", "../shared/data"))
    args = ap.parse_args()
    overrides = {}
    for kv in args.param:
        k, v = kv.split("=")
        field = {f.name: f for f in dataclasses.fields(BuiltinParams)}[k]
        overrides[k] = int(v) if field.type in ("int", int) else float(v)
    params = BuiltinParams(**overrides)
    embedder = SentenceTransformerEmbedder()
    world = R2RTextWorld(Path(args.data_dir))
    agent = NavigationAgent(
        retriever=ExperienceRetriever(embedder, InMemoryExperienceIndex()),
        policies={"builtin": BuiltinPolicy(embedder, params)},
    )
    cfg = AgentConfig(shots=args.shots if args.reflection else 0, reflection=args.reflection)
    episodes = world.episodes(args.split, args.limit)
    t0 = time.perf_counter()
    reports = asyncio.run(EpisodeRunner(world, agent, cfg).run(episodes))
    dt = time.perf_counter() - t0
    s = summary(reports)
    print(
        args.split,
        "reflection" if args.reflection else "no-reflection",
        overrides,
        {k: round(v, 2) for k, v in s.items()},
        f"{dt / len(reports) * 1000:.0f} ms/episode",
    )


if __name__ == "__main__":
    main()
