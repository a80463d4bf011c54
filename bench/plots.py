"""PNG plots of a report (matplotlib, Agg): the self-evolution curve and the step latency histogram.

matplotlib comes with the optional `bench` extra and is imported only when plotting, so a run without it still
writes report.json and summary.md."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

PLOTTING_EXTRA = "pip install 'sevln[bench]'"


class PlotsUnavailable(RuntimeError):
    """matplotlib is not installed, so no plots can be drawn."""


def rolling(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over the last `window` values (shorter at the start)."""
    csum = np.concatenate([[0.0], np.cumsum(values, dtype=float)])
    idx = np.arange(1, len(values) + 1)
    lo = np.maximum(idx - window, 0)
    return (csum[idx] - csum[lo]) / (idx - lo)


def evolution_window(n: int) -> int:
    """Rolling window: a tenth of the run, at least 5 episodes (all of them when fewer)."""
    return max(1, min(n, max(5, n // 10)))


def write_plots(report: dict[str, Any], out: Path) -> list[str]:
    """evolution.png and latency.png into `out`; returns their file names (PlotsUnavailable without matplotlib)."""
    try:
        import matplotlib
    except ImportError as exc:
        raise PlotsUnavailable(f"matplotlib is not installed ({PLOTTING_EXTRA} adds it)") from exc

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    episodes = sorted(report["episodes"], key=lambda e: e["index"])
    written: list[str] = []
    if episodes:
        window = evolution_window(len(episodes))
        store = np.array([e["experiences_before"] for e in episodes], dtype=float)
        grows = store.max() > store.min()
        x = store if grows else np.arange(1, len(episodes) + 1, dtype=float)
        fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
        for key, label in (("sr", "SR"), ("spl", "SPL"), ("osr", "OSR")):
            y = 100.0 * rolling(np.array([e["metrics"][key] for e in episodes], dtype=float), window)
            ax.plot(x, y, label=label)
        ax.set_xlabel("experiences in the store" if grows else "episode (the store did not grow)")
        ax.set_ylabel(f"rolling mean over {window} episodes (%)")
        ax.set_ylim(0, 100)
        ax.set_title(
            f"Self-evolution: {report['label']}\nprotocol {report['config']['protocol']}", fontsize=9
        )
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "evolution.png")
        plt.close(fig)
        written.append("evolution.png")

    steps = [t for e in episodes for t in e["step_timings"]]
    if steps:
        fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4), dpi=110)
        wall = np.array([t["wall_ms"] for t in steps], dtype=float)
        left.hist(wall, bins=min(60, max(10, len(wall) // 10)), color="tab:blue", alpha=0.8)
        left.axvline(
            float(np.median(wall)), color="black", linestyle="--", label=f"p50 {np.median(wall):.1f} ms"
        )
        left.set_xlabel("step latency seen by the robot (ms)")
        left.set_ylabel("steps")
        left.legend()
        parts = ("http_ms", "service_ms", "policy_ms")
        names = ["HTTP", "service", "policy", "LLM"]
        means = [float(np.mean([t[p] for t in steps])) for p in parts] + [
            float(np.mean([t["llm_ms"] for t in steps]))
        ]
        right.bar(names, means, color=["tab:gray", "tab:orange", "tab:green", "tab:red"])
        right.set_ylabel("mean per step (ms)")
        right.set_title("where a step's time goes", fontsize=9)
        fig.suptitle(report["label"], fontsize=9)
        fig.tight_layout()
        fig.savefig(out / "latency.png")
        plt.close(fig)
        written.append("latency.png")
    return written
