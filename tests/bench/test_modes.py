"""HTTP and in-process modes agree; leakage-free protocols; --no-evaluator; the LLM policy through the harness."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.core.prompts import decision_schema, reflection_schema
from app.sim.synthetic import SyntheticWorld
from bench.config import BenchConfig, LLMEndpoint
from bench.fake_llm import FakeLLMServer, answer
from bench.harness import BenchResult, select_episodes
from bench.report import summary
from tests.bench.benchkit import LIMIT, run_http, run_in_process


def test_http_and_in_process_walk_identical_trajectories(
    inproc_result: BenchResult, http_result: BenchResult
) -> None:
    assert http_result.error is None and inproc_result.error is None
    assert [r.id for r in http_result.records] == [r.id for r in inproc_result.records]
    for a, b in zip(inproc_result.records, http_result.records, strict=True):
        assert a.trajectory == b.trajectory, a.id
        assert a.metrics == b.metrics, a.id
        assert len(a.retrieved) == len(b.retrieved), a.id
    assert summary(http_result)["server_metric_mismatches"] == 0


def test_http_run_follows_the_contract(http_result: BenchResult) -> None:
    records = http_result.records
    assert all(r.session_id and r.session_id.startswith("ses_") for r in records)
    assert all(r.job_status == "done" and len(r.experience_ids) == 1 for r in records)
    # the robot waited for each reflection job, so episode i retrieved from the i earlier experiences
    assert [r.experiences_before for r in records] == list(range(LIMIT))
    assert [len(r.retrieved) for r in records] == [min(i, 2) for i in range(LIMIT)]
    assert http_result.store_end == LIMIT
    assert all(r.server_metrics is not None for r in records)
    step = records[0].step_timings[0]
    assert step.wall_ms >= step.server_ms >= step.agent_ms > 0.0


def _same_path_hits(result: BenchResult) -> int:
    origin = {i: (r.scan, r.path_id) for r in result.records for i in r.experience_ids}
    return sum(origin.get(ref.id) == (r.scan, r.path_id) for r in result.records for ref in r.retrieved)


def test_dataset_order_retrieves_same_path_experience(inproc_result: BenchResult) -> None:
    assert _same_path_hits(inproc_result) > 0


@pytest.mark.parametrize("protocol", ["other-paths", "other-scans"])
def test_leakage_free_protocols_in_process(protocol: str, world: SyntheticWorld, embedder: Any) -> None:
    cfg = BenchConfig.model_validate({"limit": LIMIT, "mode": "in-process", "protocol": protocol})
    result = run_in_process(cfg, world, embedder)
    origin = {i: (r.scan, r.path_id) for r in result.records for i in r.experience_ids}
    for r in result.records:
        for ref in r.retrieved:
            scan, path = origin[ref.id]
            assert scan != r.scan if protocol == "other-scans" else (scan, path) != (r.scan, r.path_id)
        assert r.leaked == 0
    # still N shots whenever N allowed experiences exist
    allowed = [
        sum(
            1
            for p in result.records[: r.index]
            if (p.scan != r.scan if protocol == "other-scans" else p.path_id != r.path_id)
        )
        for r in result.records
    ]
    assert [len(r.retrieved) for r in result.records] == [min(a, 2) for a in allowed]


def test_other_paths_over_http_matches_in_process(
    world: SyntheticWorld, embedder: Any, tmp_path: Path
) -> None:
    cfg = BenchConfig(limit=LIMIT, protocol="other-paths")
    http = run_http(cfg, world, embedder, tmp_path)
    local = run_in_process(cfg.model_copy(update={"mode": "in-process"}), world, embedder)
    assert _same_path_hits(http) == 0 and sum(r.leaked for r in http.records) == 0
    assert [len(r.retrieved) for r in http.records] == [len(r.retrieved) for r in local.records]
    assert [r.trajectory for r in http.records] == [r.trajectory for r in local.records]


def test_no_evaluator_builtin_reflects_nothing(world: SyntheticWorld, embedder: Any) -> None:
    result = run_in_process(BenchConfig(limit=3, mode="in-process", evaluator=False), world, embedder)
    assert result.store_end == 0 and all(not r.experience_ids for r in result.records)
    assert all(set(r.metrics) >= {"sr", "spl"} for r in result.records)  # scored by the harness all the same


def test_builtin_params_tune_the_in_process_policy(world: SyntheticWorld, embedder: Any) -> None:
    from bench.config import parse_builtin_params

    assert parse_builtin_params(["w_turn=0.6", "max_moves=1"]) == {"w_turn": 0.6, "max_moves": 1}
    with pytest.raises(ValueError, match="NAME one of"):
        parse_builtin_params(["nonsense=1"])
    with pytest.raises(ValueError, match="--in-process"):
        BenchConfig(builtin_params={"max_moves": 1})
    cfg = BenchConfig(limit=3, mode="in-process", reflection=False, builtin_params={"max_moves": 1})
    result = run_in_process(cfg, world, embedder)
    assert result.error is None and all(len(r.trajectory) <= 2 for r in result.records)
    assert "max_moves=1" in cfg.describe()


def test_fake_llm_answers_are_schema_valid() -> None:
    letters = ["A", "B", "C"]
    prompt = "Instruction: go\nAction options (step 2):\nA. stop"
    body: dict[str, Any] = {
        "messages": [{"role": "user", "content": prompt}],
        "response_format": {"type": "json_schema", "json_schema": {"schema": decision_schema(letters)}},
    }
    out = json.loads(answer(body, stop_at=6))
    assert out["action"] == "B" and set(out) == {"thinking", "planning", "action"}
    body["messages"] = [{"role": "user", "content": prompt.replace("step 2", "step 6")}]
    assert json.loads(answer(body, stop_at=6))["action"] == "A"
    refl = {
        "messages": [],
        "response_format": {"type": "json_object", "schema": reflection_schema(3, ["stop", "v1"])},
    }
    got = json.loads(answer(refl))
    assert got["step_index"] == 0 and got["action"] == "stop" and len(got["reason"]) >= 1


def test_fake_llm_server_never_serialises_callers() -> None:
    async def go(base: str) -> float:
        body = {"model": "fake", "messages": [{"role": "user", "content": "hi"}]}
        async with httpx.AsyncClient(timeout=10.0) as client:
            t0 = time.perf_counter()
            replies = await asyncio.gather(
                *(client.post(f"{base}/chat/completions", json=body) for _ in range(16))
            )
            wall = time.perf_counter() - t0
        assert all(r.status_code == 200 and r.json()["choices"][0]["message"]["content"] for r in replies)
        return wall

    with FakeLLMServer(delay_ms=300.0) as fake:
        wall = asyncio.run(go(fake.base_url))
    assert 0.3 <= wall < 16 * 0.3 / 4, wall


def test_llm_policy_end_to_end_over_http_and_in_process(
    world: SyntheticWorld, embedder: Any, tmp_path: Path
) -> None:
    from app.adapters.openai_chat import OpenAIChatModel

    with FakeLLMServer(delay_ms=0.0, mode="random", seed=3) as fake:
        endpoint = LLMEndpoint(base_url=fake.base_url, model="fake")
        cfg = BenchConfig(limit=4, policy="llm", llm=endpoint, evaluator=False)
        local = run_in_process(cfg.model_copy(update={"mode": "in-process"}), world, embedder)
        llm = OpenAIChatModel(fake.base_url, "fake", timeout=10.0)
        http = run_http(cfg, world, embedder, tmp_path, llm=llm)
    for result in (local, http):
        assert result.error is None
        assert all(t.llm_ms > 0.0 and not t.fallback for r in result.records for t in r.step_timings)
        # without the evaluator the LLM corrector still reflects: one experience per episode
        assert result.store_end == 4
    assert [r.trajectory for r in http.records] == [r.trajectory for r in local.records]


def test_fresh_store_refuses_a_server_that_holds_experience(
    world: SyntheticWorld, embedder: Any, tmp_path: Path
) -> None:
    from bench.http_robot import RobotError

    first = run_http(BenchConfig(limit=2), world, embedder, tmp_path)
    assert first.store_end == 2
    with pytest.raises(RobotError, match="not a fresh store"):
        run_http(BenchConfig(limit=2), world, embedder, tmp_path)
    kept = run_http(BenchConfig(limit=2, fresh_store=False), world, embedder, tmp_path)
    assert kept.store_start == 2 and kept.store_end == 4
    # a kept store: the first episode already retrieves what the earlier run wrote
    assert len(kept.records[0].retrieved) == 2


@pytest.mark.slow
def test_embedded_server_subprocess(world: SyntheticWorld, tmp_path: Path) -> None:
    """The harness starts `sevln serve`'s app itself (uvicorn subprocess, fresh var dir) and plays over TCP."""
    from bench.harness import run_bench
    from tests.bench.benchkit import app_import_error

    if app_import_error():
        pytest.skip(str(app_import_error()))
    result = asyncio.run(run_bench(BenchConfig(limit=2), world=world, log_dir=tmp_path, show_progress=False))
    assert result.error is None and result.backend["embedded"] is True
    assert result.backend["embedder_processes"] == 0  # one robot: the model in the server process
    assert result.backend["server"].startswith("http://127.0.0.1:")
    assert result.store_end == 2 and [len(r.retrieved) for r in result.records] == [0, 1]
    assert (tmp_path / "server.log").exists()
    with pytest.raises(httpx.TransportError):
        httpx.get(f"{result.backend['server']}/healthz", timeout=2.0)


def test_embedded_server_environment_sets_the_embedder_processes_only_when_asked(tmp_path: Path) -> None:
    from bench.server import EmbeddedServer

    assert EmbeddedServer(embedder_processes=0).environment(tmp_path)["SEVLN_EMBEDDER_PROCESSES"] == "0"
    assert "SEVLN_EMBEDDER_PROCESSES" not in EmbeddedServer().environment(tmp_path)
    # one robot: the model in the server process; more: the server's default; a run comparing counts fixes it
    assert BenchConfig(concurrency=1).server_embedder_processes() == 0
    assert BenchConfig(concurrency=8).server_embedder_processes() is None
    assert BenchConfig(concurrency=1, embedder_processes=2).server_embedder_processes() == 2


def test_an_offset_shards_one_seeded_sample(world: SyntheticWorld) -> None:
    def ids(**kw: Any) -> list[str]:
        cfg = BenchConfig.model_validate({"shuffle": True, "seed": 3, **kw})
        return [e.id for e in select_episodes(world, cfg)]

    whole = ids(limit=8)
    assert ids(limit=4) + ids(offset=4, limit=4) == whole  # two shards, run apart, make up the one sample
    assert ids(offset=len(ids())) == []


def test_a_fill_that_walks_past_the_stop_writes_the_same_lessons_over_http(
    world: SyntheticWorld, embedder: Any, tmp_path: Path
) -> None:
    """--look-past-stop over HTTP (the service asks the robot to walk on, walk_on) and in-process (the simulator
    walks on) judge the same places: the same lessons, the extra stop-state judgments included."""
    cfg = BenchConfig(limit=LIMIT, look_past_stop=2)
    http = run_http(cfg, world, embedder, tmp_path)
    local = run_in_process(cfg.model_copy(update={"mode": "in-process"}), world, embedder)
    plain = run_in_process(
        cfg.model_copy(update={"mode": "in-process", "look_past_stop": 0}), world, embedder
    )
    assert http.error is None and local.error is None
    assert [r.trajectory for r in http.records] == [r.trajectory for r in local.records]

    def lessons(result: BenchResult) -> list[list[dict[str, Any]]]:
        return [[lesson.model_dump() for lesson in exp.lessons] for exp in result.experiences]

    def judged_states(result: BenchResult) -> int:
        return sum(1 for exp in result.experiences for lesson in exp.lessons if lesson.kind == "stop_state")

    assert len(http.experiences) == len(local.experiences) == LIMIT
    assert lessons(http) == lessons(local)
    assert judged_states(local) > judged_states(plain)  # the walk judged places the stop alone does not
