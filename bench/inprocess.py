"""The in-process backend: the same episodes through app.sim.runner.EpisodeRunner and the core agent directly."""

from __future__ import annotations

import contextvars
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from app.core.agent import NavigationAgent, StepResult
from app.core.episode import AgentConfig, EpisodeState, ReflectionInput
from app.core.experience import Experience
from app.core.observation import Observation
from app.core.policy import Policy
from app.core.ports import ChatModel, Embedder, ExperienceIndex
from app.sim.runner import EpisodeRunner
from app.sim.world import Episode, NavigationWorld
from bench.config import BenchConfig, LLMEndpoint, builtin_param_types
from bench.protocols import CURRENT_EXCLUDE, FilteringIndex, exclusion
from bench.records import EpisodeRecord, RetrievedRef, StepTiming


@dataclass
class _Probe:
    """What the agent saw of one episode, collected through the subclass hooks below."""

    evaluator: bool = True
    retrieval_ms: float = 0.0
    start_ms: float = 0.0
    retrieved: list[RetrievedRef] = field(default_factory=list)
    leaked: int = 0
    steps: list[StepTiming] = field(default_factory=list)
    stopped: bool = False
    reflection_ms: float = 0.0


_PROBE: contextvars.ContextVar[_Probe | None] = contextvars.ContextVar("bench_probe", default=None)


class BenchAgent(NavigationAgent):
    """NavigationAgent that reports timings per episode and can reflect without the outcome evaluator."""

    async def start(self, instruction: str, config: AgentConfig | None = None) -> EpisodeState:
        t0 = time.perf_counter()
        state = await super().start(instruction, config)
        probe = _PROBE.get()
        if probe is not None:
            probe.start_ms = (time.perf_counter() - t0) * 1000.0
            exclude = CURRENT_EXCLUDE.get()
            probe.retrieval_ms = state.retrieval_ms
            probe.retrieved = [
                RetrievedRef(id=r.experience.id, similarity=r.similarity) for r in state.experiences
            ]
            probe.leaked = sum(1 for r in state.experiences if exclude is not None and exclude(r.experience))
        return state

    async def step(
        self, state: EpisodeState, observation: Observation, step_index: int | None = None
    ) -> StepResult:
        t0 = time.perf_counter()
        result = await super().step(state, observation, step_index)
        wall = (time.perf_counter() - t0) * 1000.0
        probe = _PROBE.get()
        if probe is not None:
            probe.steps.append(
                StepTiming(
                    wall_ms=wall,
                    server_ms=wall,
                    agent_ms=result.timing.total_ms,
                    llm_ms=result.timing.llm_ms,
                    fallback=result.decision.fallback,
                )
            )
            probe.stopped = result.decision.action.type == "stop"
        return result

    async def reflect(self, inputs: ReflectionInput) -> Experience | None:
        probe = _PROBE.get()
        if probe is not None and not probe.evaluator:
            inputs = replace(inputs, graph=None, reference_path=None, metrics=None)
        t0 = time.perf_counter()
        exp = await super().reflect(inputs)
        if probe is not None:
            probe.reflection_ms = (time.perf_counter() - t0) * 1000.0
        return exp


def make_llm(endpoint: LLMEndpoint) -> ChatModel:
    """The OpenAI-compatible client the service would use for this endpoint."""
    from app.adapters.openai_chat import OpenAIChatModel

    return OpenAIChatModel(
        endpoint.base_url, endpoint.model, api_key=endpoint.api_key, timeout=endpoint.timeout_s
    )


def make_index(embedder: Embedder, store_dir: Path) -> ExperienceIndex:
    """A Chroma PersistentClient under store_dir/chroma: the index the service uses, so in-process and HTTP
    runs differ only by the service layer (an in-memory index would hide Chroma's ~20 ms per episode)."""
    from app.adapters.chroma_index import ChromaExperienceIndex, make_client

    client = make_client(path=store_dir / "chroma")
    return ChromaExperienceIndex(client, model_name=embedder.model_name, dimension=embedder.dimension)


def build_agent(
    embedder: Embedder,
    index: ExperienceIndex,
    llm: ChatModel | None,
    builtin_params: Mapping[str, float] | None = None,
) -> BenchAgent:
    """The agent the embedded service builds (app.bootstrap.build_agent), over a filtering index; `builtin_params`
    overrides the built-in policy's weights and thresholds (tuning)."""
    from app.core.builtin_policy import BuiltinParams, BuiltinPolicy
    from app.core.corrector import ExperienceCorrector
    from app.core.landmarks import LandmarkMatcher
    from app.core.retrieval import ExperienceRetriever
    from app.core.scene import SceneDescriber

    types = builtin_param_types()
    params = BuiltinParams(**{k: types[k](v) for k, v in builtin_params.items()}) if builtin_params else None
    policies: dict[str, Policy] = {"builtin": BuiltinPolicy(embedder, params)}
    if llm is not None:
        from app.core.decider import MultiStepDecider
        from app.core.prompting import PromptGenerator

        policies["llm"] = MultiStepDecider(llm, PromptGenerator())
    return BenchAgent(
        retriever=ExperienceRetriever(embedder, FilteringIndex(index)),
        policies=policies,
        landmarks=LandmarkMatcher(),
        corrector=ExperienceCorrector(llm),
        describer=SceneDescriber(llm),
    )


class InProcessBackend:
    """Plays episodes with EpisodeRunner against one in-process agent and experience store."""

    mode = "in-process"

    def __init__(
        self,
        world: NavigationWorld,
        agent: BenchAgent,
        *,
        llm: ChatModel | None = None,
        scratch: tempfile.TemporaryDirectory[str] | None = None,
    ) -> None:
        self.world = world
        self.agent = agent
        self.llm = llm
        self.scratch = scratch

    @classmethod
    def create(cls, world: NavigationWorld, cfg: BenchConfig, embedder: Embedder) -> InProcessBackend:
        """A fresh store lives in a temporary folder removed at the end; a kept one in cfg.store_dir."""
        llm = make_llm(cfg.llm) if cfg.llm is not None else None
        scratch = None
        if cfg.fresh_store or cfg.store_dir is None:
            scratch = tempfile.TemporaryDirectory(prefix="sevln-bench-store-")
            store = Path(scratch.name)
        else:
            store = cfg.store_dir
        agent = build_agent(embedder, make_index(embedder, store), llm, cfg.builtin_params)
        return cls(world, agent, llm=llm, scratch=scratch)

    async def prepare(self, cfg: BenchConfig) -> None:
        if cfg.fresh_store and self.agent.retriever.index.count() > 0:
            raise RuntimeError("the in-process store is not empty, so this is not a fresh store")

    async def store_size(self) -> int:
        return self.agent.retriever.index.count()

    async def indexed_count(self) -> int | None:
        return self.agent.retriever.index.count()

    async def aclose(self) -> None:
        aclose: Any = getattr(self.llm, "aclose", None)
        if aclose is not None:
            await aclose()
        if self.scratch is not None:
            self.scratch.cleanup()
            self.scratch = None

    async def run_episode(self, index: int, episode: Episode, cfg: BenchConfig, before: int) -> EpisodeRecord:
        """One episode through EpisodeRunner (reflection stores the experience before the next one starts)."""
        exclude = exclusion(cfg.protocol, episode)
        probe = _Probe(evaluator=cfg.evaluator)
        CURRENT_EXCLUDE.set(exclude)
        _PROBE.set(probe)

        # The protocol filter sits in the index (FilteringIndex: unbounded over-fetch before the top-N cut), not
        # in EpisodeRunner's experience_filter hook, whose over-fetch stops at 10 and so could return fewer shots.
        runner = EpisodeRunner(self.world, self.agent, cfg.agent_config())
        started_at = time.time()
        t0 = time.perf_counter()
        report = await runner.run_episode(episode)
        wall = (time.perf_counter() - t0) * 1000.0
        CURRENT_EXCLUDE.set(None)
        _PROBE.set(None)
        return EpisodeRecord(
            index=index,
            id=episode.id,
            dataset=episode.dataset,
            scan=episode.scan,
            path_id=str(episode.path_id),
            instruction=episode.instruction,
            trajectory=report.trajectory,
            reference_path=report.reference_path,
            target_viewpoints=sorted(episode.target_viewpoints),
            metrics=report.metrics,
            steps=report.steps,
            stopped=probe.stopped,
            experiences_before=before,
            retrieved=probe.retrieved,
            leaked=probe.leaked,
            experience_ids=[report.experience_id] if report.experience_id else [],
            session_id=f"{episode.dataset}:{episode.id}",
            job_status=None,
            retrieval_ms=probe.retrieval_ms,
            start_ms=probe.start_ms,
            reflection_ms=probe.reflection_ms,
            wall_ms=wall,
            step_timings=probe.steps,
            started_at=started_at,
            ended_at=time.time(),
        )
