"""Plays episodes of a text world through a NavigationAgent in-process, with test-time self-evolution."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from app.core.agent import NavigationAgent
from app.core.episode import AgentConfig, ReflectionInput
from app.core.metrics import EpisodeMetrics, OutcomeEvaluator, summarize
from app.core.retrieval import MAX_SHOTS
from app.sim.world import Episode, NavigationWorld


@dataclass
class EpisodeReport:
    """What one episode did: exact trajectory, metrics and timings (recomputable from the trajectory)."""

    id: str
    scan: str
    instruction: str
    trajectory: list[str]
    reference_path: list[str]
    metrics: dict[str, float]
    steps: int
    experiences_in_store: int
    retrieved: list[str]
    step_ms: list[float] = field(default_factory=list)
    policy_ms: list[float] = field(default_factory=list)
    experience_id: str | None = None


def evaluate_episode(world: NavigationWorld, episode: Episode, trajectory: list[str]) -> EpisodeMetrics:
    """R2R metrics, or REVERIE's object-based success when the episode names target viewpoints."""
    evaluator = OutcomeEvaluator(world.graph(episode.scan))
    if episode.target_viewpoints:
        return evaluator.evaluate_reverie(trajectory, episode.path, set(episode.target_viewpoints))
    return evaluator.evaluate(trajectory, episode.path)


class EpisodeRunner:
    """Runs episodes in dataset order; with reflection on, each new experience is stored before the next."""

    def __init__(
        self,
        world: NavigationWorld,
        agent: NavigationAgent,
        config: AgentConfig,
        *,
        experience_filter: Callable[[Episode], Callable[[Any], bool]] | None = None,
    ) -> None:
        self.world = world
        self.agent = agent
        self.config = config
        self.experience_filter = experience_filter

    async def run_episode(self, episode: Episode) -> EpisodeReport:
        world, agent = self.world, self.agent
        if self.experience_filter is None:
            state = await agent.start(episode.instruction, self.config)
        else:
            # Over-fetch, drop what the protocol forbids, keep the best `shots` of the rest.
            wide = self.config.model_copy(update={"shots": min(MAX_SHOTS, self.config.shots + 8)})
            state = await agent.start(episode.instruction, wide)
            keep = self.experience_filter(episode)
            allowed = [r for r in state.experiences if keep(r.experience)]
            state.experiences = allowed[: self.config.shots]
            state.config = self.config
        heading = episode.heading
        here = episode.start
        step_ms: list[float] = []
        policy_ms: list[float] = []
        for index in range(self.config.max_steps):
            obs = world.observe(episode.scan, here, heading)
            t0 = time.perf_counter()
            result = await agent.step(state, obs, index)
            step_ms.append((time.perf_counter() - t0) * 1000.0)
            policy_ms.append(result.timing.total_ms)
            state = result.state
            action = result.decision.action
            if action.type == "move":
                nxt = str(action.viewpoint_id)
                heading = world.heading_after_move(episode.scan, here, nxt)
                here = nxt
            if result.done:
                break
        trajectory = state.trajectory()
        metrics = evaluate_episode(world, episode, trajectory).as_dict()
        exp_id = None
        if self.config.reflection:
            exp = await agent.reflect(
                ReflectionInput(
                    state,
                    session_id=f"{episode.dataset}:{episode.id}",
                    environment_id=episode.scan,
                    graph=world.graph(episode.scan),
                    reference_path=episode.path,
                    metrics=metrics,
                    path_id=str(episode.path_id),
                )
            )
            if exp is not None:
                exp.metadata["episode_id"] = episode.id
                agent.retriever.add([exp])
                exp_id = exp.id
        return EpisodeReport(
            id=episode.id,
            scan=episode.scan,
            instruction=episode.instruction,
            trajectory=trajectory,
            reference_path=list(episode.path),
            metrics=metrics,
            steps=len(state.steps),
            experiences_in_store=agent.retriever.index.count(),
            retrieved=[r.experience.id for r in state.experiences],
            step_ms=step_ms,
            policy_ms=policy_ms,
            experience_id=exp_id,
        )

    async def run(
        self, episodes: Sequence[Episode], *, progress: Callable[[EpisodeReport], None] | None = None
    ) -> list[EpisodeReport]:
        reports = []
        for episode in episodes:
            report = await self.run_episode(episode)
            reports.append(report)
            if progress is not None:
                progress(report)
        return reports


def summary(reports: Sequence[EpisodeReport]) -> dict[str, float]:
    """Means over episodes (rates ×100, distances in metres)."""
    return summarize([EpisodeMetrics(**r.metrics) for r in reports])
