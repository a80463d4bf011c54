"""Plays episodes of a text world through a NavigationAgent in-process, with test-time self-evolution."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from app.core.agent import NavigationAgent
from app.core.episode import AgentConfig, EpisodeState, ReflectionInput
from app.core.judging import MAX_BEYOND
from app.core.metrics import EpisodeMetrics, OutcomeEvaluator, summarize
from app.core.retrieval import MAX_SHOTS
from app.core.stopping import BEYOND_POLICY_KEY
from app.core.walking_on import begin_walk, walk_on, walking_agent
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
        look_past_stop: int = 0,
    ) -> None:
        self.world = world
        self.agent = agent
        self.config = config
        self.experience_filter = experience_filter
        # Places to walk on to past the stop before reflecting (built-in policy only): a simulator can, a robot
        # cannot; the episode's trajectory and metrics stay those of its stop (docs/self-evolution.md).
        self.look_past_stop = min(max(look_past_stop, 0), MAX_BEYOND)
        self._walker: NavigationAgent | None = None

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
        before = state
        for index in range(self.config.max_steps):
            obs = world.observe(episode.scan, here, heading)
            t0 = time.perf_counter()
            before = state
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
        if self.config.reflection and self.look_past_stop and state.steps:
            last = state.steps[-1]
            walker = self._walking_agent()
            if last.decision.action.type == "stop" and self.config.policy == "builtin" and walker is not None:
                beyond = await self._past_stop(
                    walker, episode, before, last.step_index, last.viewpoint_id, heading
                )
                state.policy_state[BEYOND_POLICY_KEY] = beyond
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
                    server_truth=True,  # the simulator's own graph and path
                )
            )
            if exp is not None:
                exp.metadata["episode_id"] = episode.id
                agent.retriever.add([exp], fresh=True)  # a reflection's experience is new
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

    async def _past_stop(
        self,
        walker: NavigationAgent,
        episode: Episode,
        before: EpisodeState,
        index: int,
        here: str,
        heading: float,
    ) -> dict[str, dict[str, Any]]:
        """Walk on from the place the episode stopped at (app/core/walking_on.py: from the state before that
        step, with a policy that does not stop), recording at each place beyond it the policy's stop state and
        where it went next."""
        obs = self.world.observe(episode.scan, here, heading)
        walk = await begin_walk(
            walker.step, before, obs, index, places=self.look_past_stop, max_steps=self.config.max_steps
        )
        while walk is not None and walk.viewpoint_id is not None:
            heading = self.world.heading_after_move(episode.scan, here, walk.viewpoint_id)
            here = walk.viewpoint_id
            walk = await walk_on(walker.step, walk, self.world.observe(episode.scan, here, heading))
        return walk.beyond if walk is not None else {}

    def _walking_agent(self) -> NavigationAgent | None:
        """The runner's agent with a built-in policy that walks on; None where there is none to walk on with."""
        if self._walker is None:
            self._walker = walking_agent(self.agent)
        return self._walker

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
