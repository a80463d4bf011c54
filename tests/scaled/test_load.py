"""A short run of the load benchmark (`sevln bench load`, bench/load.py) against a fresh scaled topology of processes."""

from __future__ import annotations

from pathlib import Path

import pytest

from bench.load import LoadConfig, bootstrap_keys, markdown, run_load
from bench.topology import LOCAL_POSTGRES, ScaledTopology, missing_requirements
from tests.servers import unavailable

pytestmark = [pytest.mark.scaled, pytest.mark.slow]  # slow: processes, servers, seconds each
REDIS_URL = "redis://127.0.0.1:6379/14"  # a database of the local Redis of its own (flushed)


async def test_short_load_run_loses_nothing(tmp_path: Path) -> None:
    why = missing_requirements(LOCAL_POSTGRES, REDIS_URL)
    if why:
        unavailable(why)
    cfg = LoadConfig(robots=8, duration_s=10.0, reflection_timeout_s=90.0, progress_every_s=5.0, fleets=2)
    topo = ScaledTopology(
        tmp_path / "topology",
        redis_url=REDIS_URL,
        embedder_processes=0,
        extra_env={"SEVLN_API_KEYS": bootstrap_keys(cfg)},
    )
    with topo:
        report = await run_load(cfg, topo.api_urls, topo.conninfo, alive=topo.check_alive)
    text = markdown(report)
    totals, checks = report["totals"], report["checks"]
    assert report["ok"], (
        text + "\n" + "\n".join(report["details"]["check_failures"] + report["details"]["robot_errors"])
    )
    assert totals["steps"] > 0 and totals["sessions_finished"] > 0
    assert totals["5xx"] == 0 and totals["robot_errors"] == 0
    assert checks["lost_steps"] == checks["duplicated_steps"] == checks["extra_steps"] == 0
    assert checks["unreflected_sessions"] == 0 and checks["sessions_with_event_gaps"] == 0
    # Two fleets shared the servers, and nothing crossed between them.
    assert checks["fleets"] == 2
    for name in ("sessions", "events", "jobs", "experiences"):
        assert checks[f"{name}_in_another_fleet"] == 0, name
    assert checks["retrieved_from_another_fleet"] == 0 and checks["experiences_retrieved"] > 0
    assert all(api["steps"] > 0 for api in report["per_api"])  # both APIs carried sessions
    step = report["latency"]["step"]
    assert step["count"] >= totals["steps"] and 0 < step["p50_ms"] <= step["p99_ms"] <= step["max_ms"]
    assert totals["steps_per_s"] > 0
