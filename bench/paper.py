"""The paper's experiments in shape, through the benchmark harness, into one results document.

- Table 1: chain of thought × reflection (2 shots, dataset order), plus the full method under the leakage-free
  `other-paths` protocol beside it;
- Fig. 2: 0 / 2 / 5 shots (reflection on, dataset order);
- Fig. 4: 0 / 10 / 30 / 50 experience entries: the store is filled by reflecting on the first N episodes of a
  warm-up split from other scans (r2r:train, or synthetic:train), then frozen; the evaluation episodes run with
  2 shots and reflection off;
- a random-walk baseline from the same harness (the llm policy against the fake OpenAI-compatible server in
  `random` mode: a uniformly random move each step, stopping after 3–7 steps).

Every run writes its own report folder (report.json, summary.md, plots) under OUT/runs/; OUT/results.md holds
every table, OUT/results.json the numbers. In-process by default (fast); --http plays every run through a fresh
embedded server.

    .venv/bin/python bench/paper.py --dataset r2r:val_unseen --limit 200 --out bench-out/paper
    .venv/bin/python bench/paper.py --dataset synthetic:test --limit 24 --out bench-out/paper-synthetic
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.bench.config import BenchConfig, LLMEndpoint  # noqa: E402
from app.bench.fake_llm import FakeLLMServer  # noqa: E402
from app.bench.harness import (  # noqa: E402
    BenchResult,
    load_embedder,
    open_backend,
    open_world,
    play,
    select_episodes,
    set_torch_threads,
)
from app.bench.report import METRICS_HEADER, PAPER_GPT4O, metrics_row, summary, write_outputs  # noqa: E402
from app.core.ports import Embedder  # noqa: E402
from app.sim.world import NavigationWorld  # noqa: E402

ENTRIES = (0, 10, 30, 50)
SHOTS = (0, 2, 5)
# What DESIGN §1 quotes of the paper (GPT-4o); theirs, shown beside ours and never mixed with it.
PAPER_NOTES = {
    "table1": "paper (GPT-4o, as DESIGN §1 quotes it): full method SR 57 on R2R val-unseen and SR 54.7 on the "
    "72-scene subset; w/o CoT w/o reflection SR 34.4",
    "shots": "paper: N = 2 shots is best, N = 5 is worse (no figures quoted in DESIGN §1)",
    "entries": "paper: OSR 64.1 → 68.0 as the experience grows from 0 to 50 entries (64.1 is its 72-scene OSR)",
}


def warmup_split(dataset: str) -> str:
    """Experience for the store-size sweep comes from another split with other scans."""
    return "synthetic:train" if dataset.startswith("synthetic") else "r2r:train"


async def run_one(
    name: str,
    cfg: BenchConfig,
    world: NavigationWorld,
    embedder: Embedder | None,
    out: Path,
    *,
    warmup: BenchConfig | None = None,
) -> dict[str, Any]:
    """One run (optionally after a warm-up phase on the same store); writes OUT/runs/<name>/."""
    episodes = select_episodes(world, cfg)
    folder = out / "runs" / name
    folder.mkdir(parents=True, exist_ok=True)
    started = time.time()
    async with open_backend(cfg, world, embedder=embedder, log_dir=folder) as (backend, info):
        if warmup is not None and warmup.limit:
            _warm, error = await play(backend, select_episodes(world, warmup), warmup)
            if error:
                raise RuntimeError(f"{name} warm-up: {error}")
        store_start = await backend.store_size()
        t0 = time.perf_counter()
        records, error = await play(backend, episodes, cfg)
        wall = time.perf_counter() - t0
        store_end = await backend.indexed_count()
    result = BenchResult(
        config=cfg,
        records=records,
        wall_s=wall,
        started_at=started,
        store_start=store_start,
        store_end=store_end,
        backend=info,
        error=error,
        planned=len(episodes),
    )
    write_outputs(result, folder)
    if error:
        raise RuntimeError(f"{name}: {error}")
    row = summary(result)
    row["name"] = name
    print(
        f"{name}: SR {row['sr']:.1f} OSR {row['osr']:.1f} SPL {row['spl']:.1f} ({row['episodes']} episodes, "
        f"{wall:.1f} s)",
        flush=True,
    )
    return row


def table(title: str, rows: Sequence[tuple[str, dict[str, Any]]], note: str | None = None) -> list[str]:
    lines = [f"## {title}", "", METRICS_HEADER]
    lines += [metrics_row(label, row) for label, row in rows]
    if note:
        lines += ["", f"Theirs, for reference: {note}."]
    return [*lines, ""]


async def main_async(args: argparse.Namespace) -> None:
    set_torch_threads(args.torch_threads)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    base: dict[str, Any] = {
        "dataset": args.dataset,
        "limit": args.limit,
        "data_dir": args.data_dir,
        "mode": "http" if args.http else "in-process",
        "policy": args.policy,
        "torch_threads": args.torch_threads,
    }
    if args.llm_base_url and args.llm_model:
        base["llm"] = LLMEndpoint(base_url=args.llm_base_url, model=args.llm_model, api_key=args.llm_api_key)
    world = open_world(BenchConfig.model_validate(base))
    embedder = None if args.http else await asyncio.to_thread(load_embedder)
    parts = set(args.only.split(","))
    results: dict[str, Any] = {"config": {k: str(v) for k, v in base.items()}, "started_at": time.time()}
    doc = [
        f"# SE-VLN paper experiments in shape: `{args.dataset}`, first {args.limit} episodes",
        "",
        f"Mode {base['mode']}, policy {args.policy}; command: `{' '.join(sys.argv)}`. Rates ×100, NE/TL in metres. "
        "Every row is one run of `sevln bench` with its report under `runs/`.",
        "",
    ]

    def cfg(**over: Any) -> BenchConfig:
        return BenchConfig.model_validate({**base, **over})

    if "table1" in parts:
        rows = []
        for cot in (True, False):
            for refl in (True, False):
                name = f"t1-{'cot' if cot else 'nocot'}-{'refl' if refl else 'norefl'}"
                label = f"CoT {'✓' if cot else '✗'} · reflection {'✓' if refl else '✗'}"
                rows.append((label, await run_one(name, cfg(cot=cot, reflection=refl), world, embedder, out)))
        rows.append(
            (
                "CoT ✓ · reflection ✓ · other-paths protocol",
                await run_one("t1-full-other-paths", cfg(protocol="other-paths"), world, embedder, out),
            )
        )
        results["table1"] = rows
        note = PAPER_NOTES["table1"]
        if args.policy == "builtin":
            note += (
                " — the built-in policy does not read `cot`, so CoT rows equal their pairs by construction"
            )
        doc += table("Table 1: chain of thought × reflection (2 shots)", rows, note)
    if "shots" in parts:
        rows = [
            (f"{n} shots", await run_one(f"shots-{n}", cfg(shots=n), world, embedder, out)) for n in SHOTS
        ]
        results["shots"] = rows
        doc += table(
            "Fig. 2: number of retrieved experiences (reflection on, dataset order)",
            rows,
            PAPER_NOTES["shots"],
        )
    if "entries" in parts:
        rows = []
        split = warmup_split(args.dataset)
        for n in args.entries:
            warm = cfg(dataset=split, limit=n if n else None, reflection=True)
            run = await run_one(
                f"entries-{n}", cfg(reflection=False), world, embedder, out, warmup=warm if n else None
            )
            rows.append((f"{run['experiences_start']} entries (from {split})", run))
        results["entries"] = rows
        doc += table(
            "Fig. 4: experience entries in the store (frozen; 2 shots, reflection off)",
            rows,
            PAPER_NOTES["entries"],
        )
    if "baseline" in parts:
        with FakeLLMServer(delay_ms=0.0, mode="random", seed=args.seed) as fake:
            walk = cfg(
                policy="llm", reflection=False, shots=0, llm=LLMEndpoint(base_url=fake.base_url, model="fake")
            )
            rows = [
                (
                    "random walk (fake LLM, random mode)",
                    await run_one("baseline-random", walk, world, None, out),
                )
            ]
        results["baseline"] = rows
        doc += table("Baseline: random walk through the same harness", rows)
    paper = PAPER_GPT4O.get(args.dataset)
    if paper:
        doc += [
            "## The paper's headline (GPT-4o), theirs",
            "",
            METRICS_HEADER,
            metrics_row("paper, GPT-4o (theirs)", paper),
            "",
        ]
    (out / "results.md").write_text("\n".join(doc))
    (out / "results.json").write_text(json.dumps(results, indent=1, default=str) + "\n")
    print(f"wrote {out / 'results.md'}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="synthetic:test")
    parser.add_argument("--limit", type=int, default=24)
    parser.add_argument("--data-dir", type=Path, default=None)
    parser.add_argument("--http", action="store_true", help="every run through a fresh embedded server")
    parser.add_argument("--policy", choices=("builtin", "llm"), default="builtin")
    parser.add_argument("--llm-base-url", default=None)
    parser.add_argument("--llm-model", default=None)
    parser.add_argument("--llm-api-key", default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--torch-threads", type=int, default=1)
    parser.add_argument("--only", default="table1,shots,entries,baseline")
    parser.add_argument(
        "--entries",
        type=lambda v: [int(x) for x in v.split(",")],
        default=list(ENTRIES),
        help="store sizes for the Fig. 4 sweep (default 0,10,30,50)",
    )
    parser.add_argument("--out", type=Path, default=Path("bench-out/paper"))
    asyncio.run(main_async(parser.parse_args()))


if __name__ == "__main__":
    main()
