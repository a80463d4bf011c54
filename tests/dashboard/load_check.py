"""The dashboard under the load benchmark: `sevln bench load` (50 robots over two API processes of the scaled
topology) while a headless Chromium keeps the dashboard open on API #2, then the page's own measurements.

    .venv/bin/python -m tests.dashboard.load_check --robots 50 --duration 60 [--out bench-out/dashboard-load]

Needs the local PostgreSQL and Redis and the chroma CLI (like `sevln bench load`). Prints one JSON report:
the benchmark's totals, and from the page: frames drawn, the longest gap between frames, long tasks, click
delays, the DOM size and table rows over time, and the bytes of the first load."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from bench.topology import ScaledTopology, missing_requirements
from tests.dashboard.harness import chromium, missing_browser
from tests.dashboard.test_load import MEASURE

REDIS_URL = "redis://127.0.0.1:6379/12"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=50)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--out", type=Path, default=Path("bench-out/dashboard-load"))
    args = parser.parse_args()
    why = missing_browser() or missing_requirements(redis_url=REDIS_URL)
    if why:
        raise SystemExit(why)
    args.out.mkdir(parents=True, exist_ok=True)
    with ScaledTopology(args.out / "topology", redis_url=REDIS_URL) as topo, chromium() as browser:
        api1, api2 = topo.api_urls
        context = browser.new_context(viewport={"width": 1300, "height": 900})
        context.add_init_script(MEASURE)
        page = context.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.goto(f"{api2}/dashboard/")
        page.get_by_text("Stream: Live").wait_for()
        page.wait_for_load_state("networkidle")
        first_load = page.evaluate(
            "() => performance.getEntriesByType('navigation').concat(performance.getEntriesByType('resource'))"
            ".reduce((n, e) => n + e.transferSize, 0)"
        )
        cmd = [sys.executable, "-m", "bench", "load", "--out", str(args.out), "--robots", str(args.robots)]
        cmd += [
            "--duration",
            str(args.duration),
            "--api",
            api1,
            "--api",
            api2,
            "--database-url",
            topo.database_url,
        ]
        bench = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        samples = []
        started = time.monotonic()
        while bench.poll() is None:
            page.wait_for_timeout(3000)
            samples.append(
                page.evaluate(
                    "() => ({t: Math.round(performance.now() / 1000), dom: document.getElementsByTagName('*').length,"
                    " rows: document.querySelectorAll('#sessions-table tbody tr').length,"
                    " held: document.querySelector('#sessions-count').textContent})"
                )
            )
            if len(samples) % 3 == 0:
                page.get_by_role("button", name="Active", exact=True).click()
                page.get_by_role("button", name="All", exact=True).click()
        output = bench.stdout.read() if bench.stdout else ""
        page.goto(f"{api2}/dashboard/#/overview")
        page.locator("#evolution-chart canvas").wait_for()
        page.wait_for_timeout(2500)
        page.screenshot(path=str(args.out / "overview-after-load.png"), full_page=True)
        cards = page.locator("#overview-cards").inner_text()
        perf = page.evaluate("() => window.__perf")
        context.close()
    report = {
        "robots": args.robots,
        "duration_s": args.duration,
        "wall_s": round(time.monotonic() - started, 1),
        "bench_exit": bench.returncode,
        "bench_tail": output[-3000:],
        "page_errors": errors,
        "first_load_bytes": first_load,
        "page": {
            "frames": perf["frames"],
            "max_frame_gap_ms": round(perf["maxFrameGap"], 1),
            "long_task_ms": perf["longTaskMs"],
            "longest_task_ms": perf["longestTask"],
            "click_delay_ms_max": round(max(perf["inputDelays"] or [0]), 1),
            "dom_max": max(s["dom"] for s in samples) if samples else None,
            "rows_max": max(s["rows"] for s in samples) if samples else None,
            "last_sample": samples[-1] if samples else None,
        },
        "overview_cards_after": cards,
    }
    (args.out / "dashboard-load.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
