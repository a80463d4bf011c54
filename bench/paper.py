"""The paper's experiments in shape, through the benchmark harness, into one results document.

- Table 1: chain of thought × reflection (2 shots, dataset order), plus the full method under the leakage-free
  `other-paths` protocol beside it;
- Fig. 2: 0 / 2 / 5 shots (reflection on, dataset order);
- Fig. 4: 0 / 100 / 1,000 / 10,000 experience entries from a split with other scans (r2r:train, or
  synthetic:train), frozen; the evaluation episodes run with 2 shots and reflection off. The store is the first N
  experiences of `--store-from` (a fill run's experiences.jsonl, so every size is a prefix of one seeded sample),
  or, without it, what reflecting on a seeded sample of N warm-up episodes writes; OUT/fig4.png plots it;
- a random-walk baseline from the same harness (the llm policy against the fake OpenAI-compatible server in
  `random` mode: a uniformly random move each step, stopping after 3–7 steps).

Every row is one `run_bench` run with its own report folder (report.json, summary.md, plots) under OUT/runs/;
OUT/results.md holds every table, OUT/results.json the numbers. In-process by default (fast); `http` plays every
run through a fresh embedded server.

    sevln bench paper --dataset r2r:val_unseen --limit 200 --out bench-out/paper
    sevln bench paper --dataset synthetic:test --limit 24 --out bench-out/paper-synthetic
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.core.ports import Embedder
from app.sim.data import default_data_dir, require_data
from app.sim.world import NavigationWorld
from app.sim.worlds import open_world
from bench.config import BenchConfig, LLMEndpoint
from bench.fake_llm import FakeLLMServer
from bench.harness import load_embedder, run_bench, set_torch_threads, write_experiences
from bench.report import METRICS_HEADER, PAPER_GPT4O, load_report, metrics_row, paired, summary, write_outputs

ENTRIES = (0, 100, 1000, 10000)
SHOTS = (0, 2, 5)
PARTS = ("table1", "shots", "entries", "baseline")
# What the paper (arXiv 2507.13152) reports for GPT-4o; theirs, shown beside ours and never mixed with it.
PAPER_NOTES = {
    "table1": "paper (GPT-4o, arXiv 2507.13152): full method SR 57 on R2R val-unseen and SR 54.7 on the "
    "72-scene subset; w/o CoT w/o reflection SR 34.4",
    "shots": "paper: N = 2 shots is best, N = 5 is worse (no figures quoted here)",
    "entries": "paper: OSR 64.1 → 68.0 as the experience grows from 0 to 50 entries (64.1 is its 72-scene OSR); "
    "ours reads lessons too, so it is sized in experiences of a few hundred to ten thousand",
}


@dataclass
class PaperOptions:
    """What `sevln bench paper` runs: the dataset and its first `limit` episodes, mode, policy and parts."""

    dataset: str = "synthetic:test"
    limit: int = 24
    data_dir: Path | None = None
    http: bool = False
    policy: str = "builtin"
    llm: LLMEndpoint | None = None
    seed: int = 0
    torch_threads: int = 1
    parts: set[str] = field(default_factory=lambda: set(PARTS))
    entries: list[int] = field(default_factory=lambda: list(ENTRIES))
    store_from: Path | None = None
    out: Path = Path("bench-out/paper")
    command: str = "sevln bench paper"

    def base_fields(self) -> dict[str, Any]:
        """The BenchConfig fields every run shares (each run then changes a few)."""
        base: dict[str, Any] = {
            "dataset": self.dataset,
            "limit": self.limit,
            "data_dir": self.data_dir,
            "mode": "http" if self.http else "in-process",
            "policy": self.policy,
            "torch_threads": self.torch_threads,
        }
        if self.llm is not None:
            base["llm"] = self.llm
        return base

    def base_config(self, **over: Any) -> BenchConfig:
        """One run's configuration (ValueError when the switches do not fit together)."""
        return BenchConfig.model_validate({**self.base_fields(), **over})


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
    """One run_bench run (optionally after a warm-up phase on the same store); writes OUT/runs/<name>/."""
    folder = out / "runs" / name
    folder.mkdir(parents=True, exist_ok=True)
    try:
        result = await run_bench(
            cfg, world=world, embedder=embedder, log_dir=folder, show_progress=False, warmup=warmup
        )
    except RuntimeError as exc:
        raise RuntimeError(f"{name}: {exc}") from exc
    write_outputs(result, folder)
    if result.experiences:
        write_experiences(folder / "experiences.jsonl", result.experiences)
    if result.error:
        raise RuntimeError(f"{name}: {result.error}")
    row = summary(result)
    row["name"] = name
    print(
        f"{name}: SR {row['sr']:.1f} OSR {row['osr']:.1f} SPL {row['spl']:.1f} ({row['episodes']} episodes, "
        f"{result.wall_s:.1f} s)",
        flush=True,
    )
    return row


def table(title: str, rows: Sequence[tuple[str, dict[str, Any]]], note: str | None = None) -> list[str]:
    lines = [f"## {title}", "", METRICS_HEADER]
    lines += [metrics_row(label, row) for label, row in rows]
    if note:
        lines += ["", f"Theirs, for reference: {note}."]
    return [*lines, ""]


def plot_entries(rows: Sequence[tuple[str, dict[str, Any]]], path: Path, title: str) -> None:
    """Fig. 4's curve: SR, OSR and SPL against the store's size (symmetric log axis, so 0 entries shows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = [row["experiences_start"] for _label, row in rows]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for key, label in (("sr", "SR"), ("osr", "OSR"), ("spl", "SPL")):
        ax.plot(sizes, [row[key] for _label, row in rows], marker="o", label=label)
    ax.set_xscale("symlog", linthresh=10)
    ax.set_xlabel("experience entries in the frozen store")
    ax.set_ylabel("%")
    ax.set_title(f"Fig. 4: store size — {title}", fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def entries_figure(paths: Sequence[Path], out: Path) -> Path:
    """Fig. 4 from finished frozen runs (report.json files or folders, e.g. `sevln bench merge`'s of sharded
    runs at several `--store-size`s): OUT/fig4.md (each run's metrics, and its SR paired against the smallest
    store's over the episodes both ran) and OUT/fig4.png; returns the Markdown's path. The runs must be of one
    dataset and episode sample, reflection off (a store that grows during a run has no one size)."""
    if not paths:
        raise ValueError("name at least one report")
    reports = sorted((load_report(p) for p in paths), key=lambda r: int(r["summary"]["experiences_start"]))
    first = reports[0]
    for report in reports:
        if report["config"]["reflection"]:
            raise ValueError(f"{report['label']}: reflection was on, so the store grew during the run")
        if report["config"]["dataset"] != first["config"]["dataset"] or {
            e["id"] for e in report["episodes"]
        } != {e["id"] for e in first["episodes"]}:
            raise ValueError(f"{report['label']}: not the same episodes as {first['label']}")
    rows = [(f"{r['summary']['experiences_start']:,} entries", r["summary"]) for r in reports]
    doc = table(f"Fig. 4: experience entries in the frozen store ({first['config']['dataset']})", rows)
    doc += [
        f"| entries | SR paired against {first['summary']['experiences_start']:,} | gained / lost | commit |"
    ]
    doc += ["|---|---|---|---|"]
    for report in reports:
        pair = paired(first, report)
        assert pair is not None  # the same episodes, checked above
        doc.append(
            f"| {report['summary']['experiences_start']:,} | {pair['sr_delta']:+.2f} ± {pair['sr_delta_se']:.2f} | "
            f"{pair['gained']} / {pair['lost']} | {report['host'].get('git_commit') or '–'} |"
        )
    out.mkdir(parents=True, exist_ok=True)
    plot_entries(rows, out / "fig4.png", f"{first['config']['dataset']}, {len(first['episodes']):,} episodes")
    doc += ["", "![Fig. 4](fig4.png)", ""]
    path = out / "fig4.md"
    path.write_text("\n".join(doc))
    return path


async def run_paper(opts: PaperOptions) -> Path:
    """Every selected part into OUT/results.md and OUT/results.json; returns the results.md path."""
    set_torch_threads(opts.torch_threads)
    out = opts.out
    base = opts.base_fields()
    world = open_world(opts.dataset, opts.data_dir)
    if "entries" in opts.parts and opts.store_from is None and not opts.dataset.startswith("synthetic"):
        require_data(opts.data_dir or default_data_dir(), [warmup_split(opts.dataset)])
    out.mkdir(parents=True, exist_ok=True)
    embedder = None if opts.http else await asyncio.to_thread(load_embedder)
    results: dict[str, Any] = {"config": {k: str(v) for k, v in base.items()}, "started_at": time.time()}
    doc = [
        f"# SE-VLN paper experiments in shape: `{opts.dataset}`, first {opts.limit} episodes",
        "",
        f"Mode {base['mode']}, policy {opts.policy}; command: `{opts.command}`. Rates ×100, NE/TL in metres. "
        "Every row is one run of `sevln bench` with its report under `runs/`.",
        "",
    ]
    cfg = opts.base_config

    if "table1" in opts.parts:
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
        if opts.policy == "builtin":
            note += (
                " — the built-in policy does not read `cot`, so CoT rows equal their pairs by construction"
            )
        doc += table("Table 1: chain of thought × reflection (2 shots)", rows, note)
    if "shots" in opts.parts:
        rows = [
            (f"{n} shots", await run_one(f"shots-{n}", cfg(shots=n), world, embedder, out)) for n in SHOTS
        ]
        results["shots"] = rows
        doc += table(
            "Fig. 2: number of retrieved experiences (reflection on, dataset order)",
            rows,
            PAPER_NOTES["shots"],
        )
    if "entries" in opts.parts:
        rows = []
        split = warmup_split(opts.dataset)
        source = opts.store_from.name if opts.store_from else f"a seeded sample of {split}"
        for n in opts.entries:
            if n == 0:
                run = await run_one("entries-0", cfg(reflection=False), world, embedder, out)
            elif opts.store_from is not None:
                frozen = cfg(reflection=False, store_from=opts.store_from, store_size=n)
                run = await run_one(f"entries-{n}", frozen, world, embedder, out)
            else:
                warm = cfg(dataset=split, limit=n, shuffle=True, seed=opts.seed, reflection=True)
                run = await run_one(f"entries-{n}", cfg(reflection=False), world, embedder, out, warmup=warm)
            rows.append((f"{run['experiences_start']} entries (from {split})", run))
        results["entries"] = rows
        doc += table(
            f"Fig. 4: experience entries in the store (frozen, from {source}; 2 shots, reflection off)",
            rows,
            PAPER_NOTES["entries"],
        )
        plot_entries(rows, out / "fig4.png", f"{opts.dataset}, first {opts.limit} episodes")
        doc += ["![Fig. 4](fig4.png)", ""]
    if "baseline" in opts.parts:
        with FakeLLMServer(delay_ms=0.0, mode="random", seed=opts.seed) as fake:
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
    paper = PAPER_GPT4O.get(opts.dataset)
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
    return out / "results.md"
