"""Token accounting in the benchmark (fake LLM with a realistic `usage`), the cost estimate, the prompt-size
comparison with the NavGPT-style builder, and the service's step/finish/metrics fields."""

from __future__ import annotations

import asyncio
import math
import re
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.core.decision import Action
from app.core.observation import Candidate, Observation, SeenObject, View
from app.sim.synthetic import SyntheticWorld
from bench import navgpt_prompt
from bench.config import BenchConfig, LLMEndpoint
from bench.fake_llm import FakeLLMServer, usage_of
from bench.perf import PerfOptions, prompt_sizes
from bench.report import build_report, llm_usage, markdown
from tests.bench.benchkit import run_http, run_in_process, service


def test_fake_llm_usage_counts_a_shared_prefix_as_cached() -> None:
    first = usage_of("<|system|>\n" + "x" * 4000, "{}", "")
    assert (
        first["prompt_tokens"] == math.ceil(4011 / 4) and first["prompt_tokens_details"]["cached_tokens"] == 0
    )
    again = usage_of("<|system|>\n" + "x" * 4000 + "y" * 400, "{}", "<|system|>\n" + "x" * 4000 + "{}")
    assert again["prompt_tokens_details"]["cached_tokens"] == 4011 // 4


def test_in_process_llm_run_reports_tokens_cached_share_and_cost(
    world: SyntheticWorld, embedder: Any
) -> None:
    with FakeLLMServer(delay_ms=0.0, mode="fixed", stop_at=4) as fake:
        cfg = BenchConfig(
            limit=2,
            mode="in-process",
            policy="llm",
            llm=LLMEndpoint(base_url=fake.base_url, model="fake"),
            prices={"prompt": 1.0, "cached": 0.5, "completion": 4.0},
        )
        result = run_in_process(cfg, world, embedder)
    assert result.error is None
    steps = [t for r in result.records for t in r.step_timings]
    assert steps and all(t.llm_calls == 1 and t.prompt_tokens > 0 and t.completion_tokens > 0 for t in steps)
    assert not any(t.cached_estimated for t in steps)  # the fake server reports prompt_tokens_details
    # in-process, the reflection call's usage is captured per episode
    assert all(r.reflection_usage and r.reflection_usage["prompt_tokens"] > 0 for r in result.records)
    report = build_report(result)
    usage = report["llm_usage"]
    assert usage["steps_prompt_tokens"] == sum(t.prompt_tokens for t in steps)
    assert usage["prompt_tokens"] == usage["steps_prompt_tokens"] + usage["reflection_prompt_tokens"]
    # the later steps of a session repeat its prefix: most of their prompt is cached
    assert usage["cached_share_from_step_2"] > 0.6
    expected = (
        (usage["prompt_tokens"] - usage["cached_tokens"]) * 1.0
        + usage["cached_tokens"] * 0.5
        + usage["completion_tokens"] * 4.0
    ) / 1e6
    assert usage["cost_total"] == pytest.approx(expected, abs=1e-6)
    assert usage["prices_per_million"] == {"prompt": 1.0, "cached": 0.5, "completion": 4.0}
    text = markdown(report)
    assert "LLM tokens:" in text and "Estimated cost" in text and "from each session's second step on" in text


def test_http_llm_run_carries_tokens_in_server_timing_finish_and_metrics(
    world: SyntheticWorld, embedder: Any, tmp_path: Path
) -> None:
    from app.adapters.openai_chat import OpenAIChatModel

    with FakeLLMServer(delay_ms=0.0, mode="fixed", stop_at=3) as fake:
        llm = OpenAIChatModel(fake.base_url, "fake", timeout=10.0)
        cfg = BenchConfig(limit=1, policy="llm", llm=LLMEndpoint(base_url=fake.base_url, model="fake"))
        result = run_http(cfg, world, embedder, tmp_path / "a", llm=llm)
        assert result.error is None
        steps = result.records[0].step_timings
        assert all(t.prompt_tokens > 0 and t.llm_calls == 1 for t in steps)
        assert steps[-1].cached_tokens > 0.5 * steps[-1].prompt_tokens
        assert llm_usage(result.records)["reflection_measured_episodes"] == 0

        async def session_through_the_service() -> tuple[dict[str, Any], dict[str, Any], str]:
            async with service(tmp_path / "b", embedder, OpenAIChatModel(fake.base_url, "fake")) as client:
                episode = world.episodes("synthetic:test")[0]
                created = await client.post(
                    "/v1/sessions", json={"instruction": episode.instruction, "config": {"policy": "llm"}}
                )
                sid = created.json()["id"]
                obs = world.observe(episode.scan, episode.start, episode.heading).model_dump(mode="json")
                step = await client.post(
                    f"/v1/sessions/{sid}/steps", json={"step_index": 0, "observation": obs}
                )
                finish = await client.post(
                    f"/v1/sessions/{sid}/finish", json={"reference_path": episode.path}
                )
                metrics = (await client.get("/metrics")).text
                return step.json(), finish.json(), metrics

        step, finish, metrics = asyncio.run(session_through_the_service())
    timing = step["server_timing"]
    assert timing["llm_calls"] == 1 and timing["prompt_tokens"] > 0 and timing["completion_tokens"] > 0
    assert finish["usage"]["prompt_tokens"] == timing["prompt_tokens"]
    assert finish["usage"]["llm_calls"] == 1 and finish["usage"]["cached_tokens_estimated"] is False
    found = re.search(r'sevln_llm_tokens_total\{call="decide",kind="prompt"\} ([0-9.e+]+)', metrics)
    assert found and float(found.group(1)) == timing["prompt_tokens"]
    assert 'sevln_llm_calls_total{call="decide"} 1.0' in metrics


@asynccontextmanager
async def _client(app: Any) -> AsyncIterator[httpx.AsyncClient]:
    async with (
        app.router.lifespan_context(app),
        httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t") as client,
    ):
        yield client


async def test_a_session_without_policy_gets_the_servers_default(tmp_path: Path, embedder: Any) -> None:
    from app.main import create_app
    from app.settings import Settings

    with FakeLLMServer(delay_ms=0.0) as fake:
        settings = Settings(  # type: ignore[call-arg]
            _env_file=None,
            var_dir=tmp_path,
            llm_base_url=fake.base_url,
            llm_model="fake",
            default_policy="llm",
        )
        app = create_app(settings, embedder=embedder)
        async with _client(app) as client:
            default = await client.post("/v1/sessions", json={"instruction": "Go to the kitchen."})
            chosen = await client.post(
                "/v1/sessions", json={"instruction": "Go.", "config": {"policy": "builtin", "shots": 1}}
            )
            other = await client.post("/v1/sessions", json={"instruction": "Go.", "config": {"shots": 1}})
    assert default.json()["config"]["policy"] == "llm"
    assert chosen.json()["config"]["policy"] == "builtin"
    assert other.json()["config"]["policy"] == "llm"
    # without an LLM the default stays builtin, and asking for llm is still refused
    plain = Settings(_env_file=None, var_dir=tmp_path / "p", default_policy="llm")  # type: ignore[call-arg]
    assert plain.session_default_policy == "builtin"
    app = create_app(plain, embedder=embedder)
    async with _client(app) as client:
        builtin = await client.post("/v1/sessions", json={"instruction": "Go to the kitchen."})
        refused = await client.post("/v1/sessions", json={"instruction": "Go.", "config": {"policy": "llm"}})
    assert builtin.json()["config"]["policy"] == "builtin"
    assert refused.status_code == 422 and refused.json()["error"] == "PolicyUnavailable"


def _obs(vp: str, k: int) -> Observation:
    return Observation(
        viewpoint_id=vp,
        heading=0.3 * k,
        description=f"a room number {k} with a table",
        views=[
            View(heading=0.785 * i, text=f"sector {i} of room {k}: a wall with a painting") for i in range(8)
        ],
        objects=[SeenObject(name="chair", heading=0.2, distance=1.5)],
        candidates=[
            Candidate(viewpoint_id=f"v{k + 1}", heading=0.1, distance=2.0),
            Candidate(viewpoint_id=f"s{k}", heading=3.0, distance=1.0),
        ],
    )


def test_navgpt_builder_writes_every_observation_in_full_or_as_the_repository_does() -> None:
    steps = [
        navgpt_prompt.NavStep(_obs(f"v{k}", k), f"I think about room {k}.", f"v{k + 1}") for k in range(12)
    ]
    current = _obs("v12", 12)
    first = navgpt_prompt.build("Walk ahead.", [], _obs("v0", 0))
    assert first.startswith(navgpt_prompt.SYSTEM) and "Instruction: Walk ahead." in first
    assert "Front, range (left 22.50 to right 22.50)" in first and "Front Objects in 3m: {'chair'" in first
    assert "Front Navigable Viewpoints:{'v1': 'right" in first
    full = navgpt_prompt.build("Walk ahead.", steps, current, variant="full")
    repo = navgpt_prompt.build("Walk ahead.", steps, current, variant="repo")
    assert full.count("\tCurrent Viewpoint:") == 13  # the start and every place reached, in full
    assert full.count('Action: action_maker\nAction Input: "v') == 12
    assert repo.count("\tCurrent Viewpoint:") == 1 and "Scene from the viewpoint is a" in repo
    assert len(repo) <= len(navgpt_prompt.SYSTEM) + 2000 + navgpt_prompt.SCRATCHPAD_CHARS
    assert len(full) > 3 * len(repo) / 2


async def test_perf_prompt_sizes_compare_with_navgpt_and_measure_the_shared_prefix(
    world: SyntheticWorld, embedder: Any
) -> None:
    opts = PerfOptions(prompt_warmup=3, prompt_episodes=3)
    result = await prompt_sizes(opts, world, embedder, lambda _msg: None)
    rows = result["steps"]
    assert "1" in rows and "5" in rows
    assert rows["5"]["prefix_share_mean"] > 0.5 and result["prefix_share_from_step_2_mean"] > 0.5
    assert rows["5"]["navgpt_full_chars_mean"] > rows["1"]["navgpt_full_chars_mean"]
    assert rows["5"]["ratio_to_navgpt_full"] == pytest.approx(
        rows["5"]["chars_mean"] / rows["5"]["navgpt_full_chars_mean"], abs=1e-3
    )


def test_action_is_still_a_plain_decision_field() -> None:
    # Decision.usage is additive: a decision without it still validates (stored states from before).
    from app.core.decision import Decision

    old = Decision.model_validate(
        {"step_index": 0, "viewpoint_id": "a", "thinking": "t", "planning": "p", "action": {"type": "stop"}}
    )
    assert old.action == Action.stop() and old.usage.calls == 0


def test_serve_refuses_an_llm_default_without_an_llm(monkeypatch: pytest.MonkeyPatch) -> None:
    from typer.testing import CliRunner

    from app.cli import cli

    for key in ("SEVLN_LLM_BASE_URL", "SEVLN_LLM_MODEL", "SEVLN_DEFAULT_POLICY"):
        monkeypatch.delenv(key, raising=False)
    done = CliRunner().invoke(cli, ["serve", "--default-policy", "llm"])
    assert done.exit_code == 2 and "needs an LLM" in done.output
    wrong = CliRunner().invoke(cli, ["serve", "--default-policy", "gpt"])
    assert wrong.exit_code == 2 and "builtin or llm" in wrong.output
