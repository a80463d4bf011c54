"""EpisodeRunner on the SyntheticWorld: exact trajectories, recomputable metrics, self-evolution of the store."""

from __future__ import annotations

import asyncio
import dataclasses

import pytest

from app.adapters.memory_index import InMemoryExperienceIndex
from app.core.agent import NavigationAgent
from app.core.builtin_policy import BuiltinPolicy
from app.core.episode import AgentConfig
from app.core.experience import experience_id
from app.core.metrics import EpisodeMetrics, OutcomeEvaluator, summarize
from app.core.retrieval import ExperienceRetriever
from app.sim.runner import EpisodeReport, EpisodeRunner, evaluate_episode, summary
from app.sim.synthetic import SyntheticWorld
from app.sim.world import Episode

METRIC_KEYS = {"ne", "sr", "osr", "spl", "tl", "ndtw", "sdtw", "cls"}


@pytest.fixture(scope="module")
def world() -> SyntheticWorld:
    return SyntheticWorld(seed=0, houses=2)


@pytest.fixture(scope="module")
def episodes(world: SyntheticWorld) -> list[Episode]:
    eps = world.episodes("synthetic:test", limit=4)
    assert len({e.scan for e in eps}) >= 1
    return eps


def _agent(embedder) -> NavigationAgent:
    return NavigationAgent(
        retriever=ExperienceRetriever(embedder, InMemoryExperienceIndex()),
        policies={"builtin": BuiltinPolicy(embedder)},
    )


@pytest.fixture(scope="module")
def with_reflection(embedder, world, episodes) -> tuple[NavigationAgent, list[EpisodeReport], list[str]]:
    agent = _agent(embedder)
    seen: list[str] = []
    runner = EpisodeRunner(world, agent, AgentConfig(reflection=True, shots=2))
    reports = asyncio.run(runner.run(episodes, progress=lambda r: seen.append(r.id)))
    return agent, reports, seen


@pytest.fixture(scope="module")
def without_reflection(embedder, world, episodes) -> tuple[NavigationAgent, list[EpisodeReport]]:
    agent = _agent(embedder)
    runner = EpisodeRunner(world, agent, AgentConfig(reflection=False))
    return agent, asyncio.run(runner.run(episodes[:2]))


def test_reports_follow_the_episodes_in_order(with_reflection, episodes) -> None:
    _, reports, seen = with_reflection
    assert [r.id for r in reports] == [e.id for e in episodes] == seen
    for r, e in zip(reports, episodes, strict=True):
        assert r.scan == e.scan and r.instruction == e.instruction
        assert r.reference_path == e.path


def test_trajectories_are_exact_walks_from_the_start(with_reflection, world, episodes) -> None:
    _, reports, _ = with_reflection
    for r, e in zip(reports, episodes, strict=True):
        graph = world.graph(e.scan)
        assert r.trajectory[0] == e.start
        assert all(b in graph.neighbours(a) for a, b in zip(r.trajectory, r.trajectory[1:], strict=False))
        # one viewpoint per step, plus the last move's target when max_steps cut the episode on a move
        assert len(r.trajectory) in (r.steps, r.steps + 1)
        assert 1 <= r.steps <= AgentConfig().max_steps
        assert len(r.step_ms) == r.steps == len(r.policy_ms)
        assert all(ms >= 0.0 for ms in r.step_ms + r.policy_ms)


def test_metrics_are_recomputable_from_the_trajectory(with_reflection, world, episodes) -> None:
    _, reports, _ = with_reflection
    for r, e in zip(reports, episodes, strict=True):
        assert set(r.metrics) == METRIC_KEYS
        again = OutcomeEvaluator(world.graph(e.scan)).evaluate(r.trajectory, e.path).as_dict()
        assert r.metrics == pytest.approx(again)
        assert r.metrics == evaluate_episode(world, e, r.trajectory).as_dict()
        assert r.metrics["sr"] == (1.0 if r.metrics["ne"] < 3.0 else 0.0)


def test_reflection_grows_the_store_by_one_per_episode(with_reflection, episodes) -> None:
    agent, reports, _ = with_reflection
    assert [r.experiences_in_store for r in reports] == list(range(1, len(episodes) + 1))
    assert agent.retriever.index.count() == len(episodes)
    for r, e in zip(reports, episodes, strict=True):
        assert r.experience_id == experience_id(f"{e.dataset}:{e.id}", None)
    assert len({r.experience_id for r in reports}) == len(reports)


def test_later_episodes_retrieve_earlier_experience(with_reflection) -> None:
    _, reports, _ = with_reflection
    assert reports[0].retrieved == []
    assert reports[1].retrieved == [reports[0].experience_id]
    for i, r in enumerate(reports):
        assert len(r.retrieved) == min(i, 2)  # shots=2
        assert set(r.retrieved) <= {p.experience_id for p in reports[:i]}


def test_stored_experiences_carry_episode_metadata(with_reflection, episodes) -> None:
    agent, reports, _ = with_reflection
    hits = agent.retriever.retrieve_sync([], episodes[0].instruction, 10)
    by_id = {e.id: e for e, _ in hits}
    assert set(by_id) == {r.experience_id for r in reports}
    for r, e in zip(reports, episodes, strict=True):
        exp = by_id[r.experience_id]
        assert exp.metadata["episode_id"] == e.id
        assert exp.metadata["path_id"] == str(e.path_id)
        assert exp.metadata["reflection"] == "ground_truth"
        assert exp.environment_id == e.scan
        assert exp.outcome == pytest.approx(r.metrics)
        assert [s.viewpoint_id for s in exp.scenes] == r.trajectory[: r.steps]
        if r.metrics["sr"] == 0.0 and exp.decisions[-1].action.type == "stop":
            assert exp.revised is not None  # a failed stop always has a first mistake


def test_without_reflection_the_store_stays_empty(without_reflection, episodes) -> None:
    agent, reports = without_reflection
    assert [r.experiences_in_store for r in reports] == [0, 0]
    assert all(r.experience_id is None and r.retrieved == [] for r in reports)
    assert agent.retriever.index.count() == 0


def test_reflection_does_not_change_the_first_episode(with_reflection, without_reflection) -> None:
    _, on, _ = with_reflection
    _, off = without_reflection
    assert on[0].trajectory == off[0].trajectory  # nothing was stored before episode 1
    assert on[0].metrics == off[0].metrics


def test_summary_keys_and_values(with_reflection) -> None:
    _, reports, _ = with_reflection
    s = summary(reports)
    assert set(s) == METRIC_KEYS | {"episodes"}
    n = len(reports)
    assert s["episodes"] == float(n)
    assert s["sr"] == pytest.approx(100.0 * sum(r.metrics["sr"] for r in reports) / n)
    assert s["spl"] == pytest.approx(100.0 * sum(r.metrics["spl"] for r in reports) / n)
    assert s["ne"] == pytest.approx(sum(r.metrics["ne"] for r in reports) / n)
    assert s["tl"] == pytest.approx(sum(r.metrics["tl"] for r in reports) / n)
    assert s == summarize([EpisodeMetrics(**r.metrics) for r in reports])
    with pytest.raises(ValueError):
        summary([])


async def test_experience_filter_hides_experiences(embedder, world, episodes) -> None:
    agent = _agent(embedder)
    first = await EpisodeRunner(world, agent, AgentConfig()).run_episode(episodes[0])
    assert agent.retriever.index.count() == 1
    blocked: list[str] = []

    def no_same_scan(ep: Episode):  # noqa: ANN202
        blocked.append(ep.id)
        return lambda exp: exp.environment_id != ep.scan

    runner = EpisodeRunner(world, agent, AgentConfig(), experience_filter=no_same_scan)
    report = await runner.run_episode(episodes[1])
    assert blocked == [episodes[1].id]
    if episodes[1].scan == episodes[0].scan:
        assert report.retrieved == []
    else:
        assert report.retrieved == [first.experience_id]
    assert report.experiences_in_store == 2


async def test_reverie_style_episode_is_scored_by_target_viewpoints(embedder, world, episodes) -> None:
    base = episodes[0]
    graph = world.graph(base.scan)
    # success anywhere next to the start: the agent's final viewpoint decides, not the goal distance
    targets = frozenset([base.start, *graph.neighbours(base.start)])
    ep = dataclasses.replace(base, id="rev_0", dataset="reverie:test", target_viewpoints=targets)
    report = await EpisodeRunner(world, _agent(embedder), AgentConfig(reflection=False)).run_episode(ep)
    want = OutcomeEvaluator(graph).evaluate_reverie(report.trajectory, ep.path, set(targets)).as_dict()
    assert report.metrics == want
    assert report.metrics["sr"] == (1.0 if report.trajectory[-1] in targets else 0.0)
    assert report.metrics["osr"] == 1.0  # the start is a target viewpoint


async def test_max_steps_bounds_the_episode(embedder, world, episodes) -> None:
    agent = _agent(embedder)
    report = await EpisodeRunner(world, agent, AgentConfig(max_steps=2, reflection=False)).run_episode(
        episodes[0]
    )
    assert report.steps <= 2 and len(report.trajectory) <= 3
    assert report.trajectory[0] == episodes[0].start


def test_looking_past_the_stop_judges_the_places_beyond_it_and_leaves_the_episode_as_it_was(
    embedder, world, episodes
) -> None:
    """A fill may walk on past each stop (the simulator can; a robot cannot): reflection then judges the stop
    states of the places beyond it, while the episode's trajectory and metrics are those of its stop."""

    def run(look: int) -> tuple[list[EpisodeReport], list]:
        agent = _agent(embedder)
        kept: list = []
        add = agent.retriever.add
        agent.retriever.add = lambda exps, **kw: (kept.extend(exps), add(exps, **kw))[1]  # type: ignore[method-assign]
        runner = EpisodeRunner(world, agent, AgentConfig(reflection=True, shots=2), look_past_stop=look)
        return asyncio.run(runner.run(episodes)), kept

    plain, plain_exps = run(0)
    looked, looked_exps = run(2)
    assert [r.trajectory for r in looked] == [r.trajectory for r in plain]
    assert [r.metrics for r in looked] == [r.metrics for r in plain]
    beyond_any = False
    for report, exp in zip(looked, looked_exps, strict=True):
        last = report.steps - 1
        judged = [ls for ls in exp.lessons if ls.kind == "stop_state"]
        beyond = [ls for ls in judged if ls.step_index > last]
        plain_judged = [
            ls for ls in next(e for e in plain_exps if e.id == exp.id).lessons if ls.kind == "stop_state"
        ]
        assert judged[: len(plain_judged)] == plain_judged  # the episode's own steps judged as before
        assert [ls.step_index for ls in beyond] == list(range(last + 1, last + 1 + len(beyond)))
        assert len(beyond) <= 2 and all(ls.next_verdict is not None for ls in beyond)
        assert all(ls.state["moves"] > judged[len(plain_judged) - 1].state["moves"] for ls in beyond)
        beyond_any |= bool(beyond)
    assert beyond_any
