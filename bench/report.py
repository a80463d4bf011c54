"""report.json, the Markdown summary, `compare A B`, and recomputing every metric from the trajectories."""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from app.core.metrics import EpisodeMetrics, OutcomeEvaluator, summarize
from app.sim.world import NavigationWorld
from bench.distribution import distribution
from bench.harness import BenchResult
from bench.records import EpisodeRecord

SCHEMA = "sevln-bench/1"
METRIC_KEYS = ("ne", "osr", "sr", "spl", "ndtw", "sdtw", "cls", "tl")
METRIC_LABELS = {
    "ne": "NE",
    "osr": "OSR",
    "sr": "SR",
    "spl": "SPL",
    "ndtw": "nDTW",
    "sdtw": "SDTW",
    "cls": "CLS",
    "tl": "TL",
}
# The paper's GPT-4o figures (arXiv 2507.13152): theirs, for side-by-side display only.
PAPER_GPT4O: dict[str, dict[str, float]] = {
    "r2r:val_unseen": {"ne": 5.03, "osr": 66.0, "sr": 57.0, "spl": 50.0},
    "mapgpt72": {"ne": 5.07, "osr": 64.1, "sr": 54.7, "spl": 47.0},
    "reverie:val_unseen": {"osr": 43.7, "sr": 35.2, "spl": 24.8},
}
TOLERANCE = 1e-9


def latency(records: Sequence[EpisodeRecord]) -> dict[str, dict[str, float]]:
    """Per-step split (wall, http, service, policy, llm) and per-episode phases, in milliseconds."""
    steps = [t for r in records for t in r.step_timings]
    return {
        "step_wall": distribution(t.wall_ms for t in steps),
        "step_http": distribution(t.http_ms for t in steps),
        "step_service": distribution(t.service_ms for t in steps),
        "step_policy": distribution(t.policy_ms for t in steps),
        "step_llm": distribution(t.llm_ms for t in steps),
        "retrieval": distribution(r.retrieval_ms for r in records),
        "session_start": distribution(r.start_ms for r in records),
        "finish": distribution(r.finish_ms for r in records),
        "reflection": distribution(r.reflection_ms for r in records),
        "reflection_job": distribution(r.job_ms for r in records if r.job_ms is not None),
        "episode": distribution(r.wall_ms for r in records),
    }


def llm_usage(records: Sequence[EpisodeRecord], prices: dict[str, float] | None = None) -> dict[str, Any]:
    """LLM tokens of the run: totals and means per episode and per step, the cached share (all steps, and from
    each session's second step on, where a prefix cache can help), and the estimated cost at `prices` (per
    million tokens: uncached prompt, cached prompt, completion). Reflection calls are included when measured
    (in-process; over HTTP they are counted at the server's /metrics only)."""
    prices = prices or {"prompt": 2.50, "cached": 1.25, "completion": 10.00}
    steps = [t for r in records for t in r.step_timings]
    later = [t for r in records for t in r.step_timings[1:]]
    refl = [r.reflection_usage for r in records if r.reflection_usage]

    def total(key: str, items: Sequence[Any]) -> int:
        return sum(int(getattr(t, key)) for t in items)

    prompt, cached, completion = (
        total(k, steps) for k in ("prompt_tokens", "cached_tokens", "completion_tokens")
    )
    r_prompt = sum(u.get("prompt_tokens", 0) for u in refl)
    r_cached = sum(u.get("cached_tokens", 0) for u in refl)
    r_completion = sum(u.get("completion_tokens", 0) for u in refl)
    all_prompt, all_cached, all_completion = prompt + r_prompt, cached + r_cached, completion + r_completion
    cost = (
        (all_prompt - all_cached) * prices["prompt"]
        + all_cached * prices["cached"]
        + all_completion * prices["completion"]
    ) / 1e6
    n = max(len(records), 1)
    later_prompt = total("prompt_tokens", later)
    step_shares = [t.cached_tokens / t.prompt_tokens for t in later if t.prompt_tokens]
    return {
        "steps": len(steps),
        "llm_calls": total("llm_calls", steps) + sum(u.get("llm_calls", 0) for u in refl),
        "prompt_tokens": all_prompt,
        "cached_tokens": all_cached,
        "completion_tokens": all_completion,
        "steps_prompt_tokens": prompt,
        "steps_cached_tokens": cached,
        "steps_completion_tokens": completion,
        "reflection_prompt_tokens": r_prompt,
        "reflection_completion_tokens": r_completion,
        "reflection_measured_episodes": len(refl),
        "cached_share": round(all_cached / all_prompt, 4) if all_prompt else 0.0,
        "cached_share_from_step_2": round(total("cached_tokens", later) / later_prompt, 4)
        if later_prompt
        else 0.0,
        "cached_share_from_step_2_p50": round(float(statistics.median(step_shares)), 4)
        if step_shares
        else 0.0,
        "cached_estimated": any(t.cached_estimated for t in steps),
        "prompt_tokens_per_episode": round(all_prompt / n, 1),
        "completion_tokens_per_episode": round(all_completion / n, 1),
        "cached_tokens_per_episode": round(all_cached / n, 1),
        "prompt_tokens_per_step": distribution(t.prompt_tokens for t in steps if t.llm_calls),
        "prices_per_million": dict(prices),
        "cost_total": round(cost, 6),
        "cost_per_episode": round(cost / n, 6),
    }


def _server_mismatches(records: Sequence[EpisodeRecord]) -> int:
    """HTTP runs: episodes whose server-side R2R metrics differ from the client's (REVERIE excluded)."""
    bad = 0
    for r in records:
        if r.server_metrics is None or r.target_viewpoints:
            continue
        if any(
            abs(r.server_metrics.get(k, math.nan) - r.metrics[k]) > 1e-6 for k in ("ne", "sr", "spl", "osr")
        ):
            bad += 1
    return bad


def summary(result: BenchResult) -> dict[str, Any]:
    """Means over episodes (rates ×100, metres) plus throughput and store counters."""
    records = result.records
    out: dict[str, Any] = dict(summarize([EpisodeMetrics(**r.metrics) for r in records])) if records else {}
    steps = sum(r.steps for r in records)
    wall = max(result.wall_s, 1e-9)
    out.update(
        {
            "episodes": len(records),
            "planned_episodes": result.planned,
            "complete": result.error is None and len(records) == result.planned,
            "steps": steps,
            "wall_s": round(result.wall_s, 3),
            "episodes_per_s": round(len(records) / wall, 4),
            "steps_per_s": round(steps / wall, 3),
            "ms_per_episode": round(1000.0 * wall / max(len(records), 1), 1),
            "stopped_pct": round(100.0 * sum(r.stopped for r in records) / max(len(records), 1), 2),
            "experiences_start": result.store_start,
            "experiences_end": result.store_end,
            "experiences_created": len({i for r in records for i in r.experience_ids}),
            "leaked_retrievals": sum(r.leaked for r in records),
            "fallback_steps": sum(t.fallback for r in records for t in r.step_timings),
            "reflection_failures": sum(r.job_status == "failed" for r in records),
            "server_metric_mismatches": _server_mismatches(records),
        }
    )
    return out


def build_report(result: BenchResult) -> dict[str, Any]:
    """The whole report.json document."""
    return {
        "schema": SCHEMA,
        "label": result.config.describe(),
        "config": result.config.model_dump(mode="json"),
        "backend": result.backend,
        "host": {
            "python": platform.python_version(),
            "platform": platform.platform(),
            "cpu_count": os.cpu_count(),
            "git_commit": result.git_commit,
            "load_avg_at_end": list(os.getloadavg()),
        },
        "started_at": result.started_at,
        "error": result.error,
        "summary": summary(result),
        "latency_ms": latency(result.records),
        "llm_usage": llm_usage(result.records, result.config.prices.model_dump()),
        "paper_gpt4o": PAPER_GPT4O.get(result.config.dataset),
        "episodes": [r.model_dump(mode="json") for r in result.records],
    }


def load_report(path: Path) -> dict[str, Any]:
    """A report.json (or the folder holding one)."""
    file = path / "report.json" if path.is_dir() else path
    data = json.loads(file.read_text())
    if data.get("schema") != SCHEMA:
        raise ValueError(f"{file} is not a {SCHEMA} report (schema {data.get('schema')!r})")
    return data


def records_of(report: dict[str, Any]) -> list[EpisodeRecord]:
    return [EpisodeRecord.model_validate(e) for e in report["episodes"]]


# -- recompute ------------------------------------------------------------------------------------------------
def recompute(report: dict[str, Any], world: NavigationWorld) -> list[str]:
    """Re-score every trajectory with OutcomeEvaluator on the world's graphs; returns the disagreements."""
    problems: list[str] = []
    recomputed: list[EpisodeMetrics] = []
    for ep in report["episodes"]:
        evaluator = OutcomeEvaluator(world.graph(ep["scan"]))
        if ep.get("target_viewpoints"):
            m = evaluator.evaluate_reverie(
                ep["trajectory"], ep["reference_path"], set(ep["target_viewpoints"])
            )
        else:
            m = evaluator.evaluate(ep["trajectory"], ep["reference_path"])
        recomputed.append(m)
        for key, value in m.as_dict().items():
            if abs(value - ep["metrics"][key]) > TOLERANCE:
                problems.append(
                    f"episode {ep['id']}: {key} is {ep['metrics'][key]} in the report, {value} recomputed"
                )
        if len(ep["trajectory"]) - 1 > ep["steps"]:
            problems.append(f"episode {ep['id']}: {len(ep['trajectory']) - 1} moves in {ep['steps']} steps")
    if recomputed:
        means = summarize(recomputed)
        for key, value in means.items():
            stored = report["summary"].get(key)
            if stored is None or abs(float(stored) - value) > 1e-6:
                problems.append(f"summary: {key} is {stored} in the report, {value} recomputed")
    return problems


# -- Markdown -------------------------------------------------------------------------------------------------
def _fmt(value: Any, digits: int = 2) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def metrics_row(label: str, values: dict[str, Any]) -> str:
    cells = [label, _fmt(values.get("episodes"))] + [_fmt(values.get(k)) for k in METRIC_KEYS]
    return "| " + " | ".join(cells) + " |"


METRICS_HEADER = (
    "| run | episodes | "
    + " | ".join(METRIC_LABELS[k] for k in METRIC_KEYS)
    + " |\n"
    + "|---" * (len(METRIC_KEYS) + 2)
    + "|"
)


def evolution_table(records: Sequence[EpisodeRecord], parts: int = 4) -> list[dict[str, Any]]:
    """SR/OSR/SPL over consecutive slices of the run (dataset order) with the store size at each slice."""
    rows: list[dict[str, Any]] = []
    n = len(records)
    if n == 0:
        return rows
    parts = min(parts, n)
    for p in range(parts):
        chunk = records[p * n // parts : (p + 1) * n // parts]
        rows.append(
            {
                "episodes": f"{chunk[0].index + 1}–{chunk[-1].index + 1}",
                "experiences": f"{chunk[0].experiences_before}–{chunk[-1].experiences_before}",
                **{k: 100.0 * statistics.fmean(r.metrics[k] for r in chunk) for k in ("sr", "osr", "spl")},
            }
        )
    return rows


def markdown(report: dict[str, Any]) -> str:
    """summary.md: metrics, throughput, latency split, self-evolution slices."""
    s = report["summary"]
    cfg = report["config"]
    lines = [f"# {report['label']}", ""]
    if report.get("error"):
        lines += [f"**Incomplete run**: {report['error']}", ""]
    lines += [
        f"Dataset `{cfg['dataset']}`, {s['episodes']} episodes (limit {cfg['limit']}), mode {cfg['mode']}, "
        f"policy {cfg['policy']}, {cfg['shots']} shots, CoT {_fmt(cfg['cot'])}, reflection {_fmt(cfg['reflection'])}, "
        f"evaluator {_fmt(cfg['evaluator'])}, protocol {cfg['protocol']}, concurrency {cfg['concurrency']}, "
        f"{'fresh' if cfg['fresh_store'] else 'kept'} store.",
        "",
        METRICS_HEADER,
        metrics_row("this run", s),
    ]
    paper = report.get("paper_gpt4o")
    if paper:
        lines.append(metrics_row("paper, GPT-4o (theirs)", paper))
    lines += [
        "",
        "Rates ×100; NE and TL in metres.",
        "",
        f"Wall {s['wall_s']:.1f} s: {s['ms_per_episode']:.0f} ms per episode, {s['steps_per_s']:.2f} steps/s, "
        f"{s['steps']} steps; episodes that stopped themselves {s['stopped_pct']:.1f}%. Experiences in the store "
        f"{s['experiences_start']} → {_fmt(s['experiences_end'])} ({s['experiences_created']} created); leaked "
        f"retrievals {s['leaked_retrievals']}; LLM fallback steps {s['fallback_steps']}; reflection failures "
        f"{s['reflection_failures']}; server/client metric mismatches {s['server_metric_mismatches']}.",
        "",
        "| latency (ms) | n | p50 | p90 | p99 | mean | max |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, st in report["latency_ms"].items():
        lines.append(
            f"| {name} | {st['n']} | {st['p50']:.2f} | {st['p90']:.2f} | {st['p99']:.2f} | {st['mean']:.2f} | "
            f"{st['max']:.2f} |"
        )
    usage = report.get("llm_usage")
    if usage and usage.get("llm_calls"):
        price = usage["prices_per_million"]
        how = (
            "estimated by the client (the server reports none)"
            if usage["cached_estimated"]
            else "as reported"
        )
        lines += [
            "",
            f"LLM tokens: {usage['llm_calls']} calls, {usage['prompt_tokens']} prompt ({usage['cached_tokens']} "
            f"cached, {100 * usage['cached_share']:.1f}%; {100 * usage['cached_share_from_step_2']:.1f}% from each "
            f"session's second step on; cached counts {how}), {usage['completion_tokens']} completion; per "
            f"episode {usage['prompt_tokens_per_episode']:.0f} prompt / {usage['completion_tokens_per_episode']:.0f} "
            f"completion. Estimated cost {usage['cost_total']:.4f} ({usage['cost_per_episode']:.4f} per episode) at "
            f"{price['prompt']:g} / {price['cached']:g} / {price['completion']:g} per million prompt / cached / "
            "completion tokens (example prices: --price-prompt, --price-cached, --price-completion)."
            + (
                ""
                if usage["reflection_measured_episodes"]
                else " Reflection calls are not in these figures (over HTTP: the server's /metrics)."
            ),
        ]
    lines += [
        "",
        "Step split: wall = what the robot waited; http = wall − server_timing.total_ms; service = server total − "
        "agent step; policy = agent step − LLM time; llm = time inside LLM calls. retrieval is at session start.",
        "",
        "| episodes | experiences in store | SR | OSR | SPL |",
        "|---|---|---|---|---|",
    ]
    for row in evolution_table(records_of(report)):
        lines.append(
            f"| {row['episodes']} | {row['experiences']} | {row['sr']:.1f} | {row['osr']:.1f} | {row['spl']:.1f} |"
        )
    lines.append("")
    return "\n".join(lines)


# -- compare --------------------------------------------------------------------------------------------------
COMPARE_ROWS: tuple[tuple[str, str, bool], ...] = (
    ("episodes", "episodes", False),
    ("ne", "NE (m)", False),
    ("osr", "OSR", True),
    ("sr", "SR", True),
    ("spl", "SPL", True),
    ("ndtw", "nDTW", True),
    ("sdtw", "SDTW", True),
    ("cls", "CLS", True),
    ("tl", "TL (m)", False),
    ("steps_per_s", "steps/s", True),
    ("ms_per_episode", "ms/episode", False),
    ("experiences_end", "experiences at end", False),
    ("leaked_retrievals", "leaked retrievals", False),
)


def paired(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any] | None:
    """SR of B against A over the episodes both ran (matched by episode id), or None when they share none: the
    mean difference and its standard error in points, the episodes B gained (success only in B) and lost, and
    how many trajectories are identical. Pairing removes the episodes' own difficulty from the comparison, so
    its standard error is far smaller than the two SRs' own."""
    in_a = {e["id"]: e for e in a["episodes"]}
    shared = [(in_a[e["id"]], e) for e in b["episodes"] if e["id"] in in_a]
    if not shared:
        return None
    diffs = [eb["metrics"]["sr"] - ea["metrics"]["sr"] for ea, eb in shared]
    n = len(diffs)
    se = statistics.stdev(diffs) / math.sqrt(n) if n > 1 else math.nan
    return {
        "episodes": n,
        "sr_delta": 100.0 * statistics.fmean(diffs),
        "sr_delta_se": 100.0 * se,
        "gained": sum(d > 0 for d in diffs),
        "lost": sum(d < 0 for d in diffs),
        "identical_trajectories": sum(ea["trajectory"] == eb["trajectory"] for ea, eb in shared),
    }


def compare(a: dict[str, Any], b: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    """Rows (name, A, B, B − A) over the summaries, the paired SR over shared episodes, p50 step latency, and
    differing config switches."""
    rows: list[tuple[str, str, str, str]] = []
    sa, sb = a["summary"], b["summary"]
    for key, name, _higher_better in COMPARE_ROWS:
        va, vb = sa.get(key), sb.get(key)
        delta = f"{vb - va:+.2f}" if isinstance(va, int | float) and isinstance(vb, int | float) else ""
        rows.append((name, _fmt(va), _fmt(vb), delta))
    pair = paired(a, b)
    if pair is not None:
        n = pair["episodes"]
        rows.append(
            (
                f"SR paired over {n} shared episodes",
                "",
                "",
                f"{pair['sr_delta']:+.2f} ± {pair['sr_delta_se']:.2f}",
            )
        )
        rows.append(("episodes B gained / lost", "", "", f"{pair['gained']} / {pair['lost']}"))
        rows.append(("identical trajectories", "", "", f"{pair['identical_trajectories']} of {n}"))
    for key in ("step_wall", "step_http", "step_service", "step_policy", "step_llm", "retrieval"):
        va, vb = a["latency_ms"][key]["p50"], b["latency_ms"][key]["p50"]
        rows.append((f"{key} p50 (ms)", _fmt(va), _fmt(vb), f"{vb - va:+.2f}"))
    ca, cb = a["config"], b["config"]
    for key in sorted(set(ca) | set(cb)):
        if ca.get(key) != cb.get(key):
            rows.append((f"config.{key}", _fmt(ca.get(key)), _fmt(cb.get(key)), "differs"))
    return rows


def compare_markdown(a: dict[str, Any], b: dict[str, Any]) -> str:
    lines = [f"| | A: {a['label']} | B: {b['label']} | B − A |", "|---|---|---|---|"]
    lines += [f"| {n} | {x} | {y} | {d} |" for n, x, y, d in compare(a, b)]
    return "\n".join(lines) + "\n"


def write_outputs(result: BenchResult, out: Path) -> dict[str, Any]:
    """report.json, summary.md and the PNG plots into `out`; returns the report. Without matplotlib (the
    `bench` extra) the plots are skipped and `plots_skipped` says why."""
    from bench.plots import PlotsUnavailable, write_plots

    out.mkdir(parents=True, exist_ok=True)
    report = build_report(result)
    try:
        report["plots"] = write_plots(report, out)
    except PlotsUnavailable as exc:
        report["plots"] = []
        report["plots_skipped"] = str(exc)
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    (out / "summary.md").write_text(markdown(report))
    return report
