"""The in-process backend: the same episodes through app.sim.runner.EpisodeRunner and the core agent directly."""

from __future__ import annotations

import asyncio
import contextvars
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from app.core.agent import NavigationAgent, StepResult
from app.core.decision import TokenUsage
from app.core.episode import AgentConfig, EpisodeState, ReflectionInput
from app.core.experience import Experience
from app.core.observation import Observation
from app.core.policy import LessonContext, Policy
from app.core.ports import ChatModel, Embedder, ExperienceIndex, LessonIndex
from app.core.retrieval import ExperienceRetriever
from app.sim.runner import EpisodeRunner
from app.sim.world import Episode, NavigationWorld
from bench.config import BenchConfig, LLMEndpoint, builtin_param_types
from bench.protocols import Origin, exclusion_for, is_leak, origin_of
from bench.records import EpisodeRecord, RetrievedRef, StepTiming

LOAD_BATCH = 256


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
    reflection_usage: dict[str, int] | None = None
    # Whether an experience of this origin is one the episode's protocol forbids (None: dataset order).
    leaks: Callable[[Origin], bool] | None = None


_PROBE: contextvars.ContextVar[_Probe | None] = contextvars.ContextVar("bench_probe", default=None)


class BenchAgent(NavigationAgent):
    """NavigationAgent that reports timings per episode, can reflect without the outcome evaluator, and keeps
    the experiences it wrote (a fill's experiences.jsonl)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.created: list[Experience] = []

    def _report_usage(self, call: str, usage: TokenUsage) -> None:
        super()._report_usage(call, usage)
        probe = _PROBE.get()
        if probe is not None and call == "reflect" and usage.calls:
            probe.reflection_usage = {
                "llm_calls": usage.calls,
                "prompt_tokens": usage.prompt_tokens,
                "completion_tokens": usage.completion_tokens,
                "cached_tokens": usage.cached_tokens,
            }

    async def start(
        self,
        instruction: str,
        config: AgentConfig | None = None,
        *,
        retriever: ExperienceRetriever | None = None,
    ) -> EpisodeState:
        t0 = time.perf_counter()
        state = await super().start(instruction, config, retriever=retriever)
        probe = _PROBE.get()
        if probe is not None:
            probe.start_ms = (time.perf_counter() - t0) * 1000.0
            probe.retrieval_ms = state.retrieval_ms
            probe.retrieved = [
                RetrievedRef(id=r.experience.id, similarity=r.similarity) for r in state.experiences
            ]
            probe.leaked = sum(
                1
                for r in state.experiences
                if probe.leaks is not None and probe.leaks(origin_of(r.experience))
            )
        return state

    async def step(
        self,
        state: EpisodeState,
        observation: Observation,
        step_index: int | None = None,
        *,
        retriever: ExperienceRetriever | None = None,
        lessons: LessonContext | None = None,
    ) -> StepResult:
        t0 = time.perf_counter()
        result = await super().step(state, observation, step_index, retriever=retriever, lessons=lessons)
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
                    llm_calls=result.decision.usage.calls,
                    prompt_tokens=result.decision.usage.prompt_tokens,
                    completion_tokens=result.decision.usage.completion_tokens,
                    cached_tokens=result.decision.usage.cached_tokens,
                    cached_estimated=result.decision.usage.cached_estimated,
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
        if exp is not None:
            self.created.append(exp)
        if probe is not None:
            probe.reflection_ms = (time.perf_counter() - t0) * 1000.0
        return exp


def make_llm(endpoint: LLMEndpoint) -> ChatModel:
    """The OpenAI-compatible client the service would use for this endpoint."""
    from app.adapters.openai_chat import OpenAIChatModel

    return OpenAIChatModel(
        endpoint.base_url, endpoint.model, api_key=endpoint.api_key, timeout=endpoint.timeout_s
    )


def make_index(embedder: Embedder, store_dir: Path) -> tuple[ExperienceIndex, LessonIndex]:
    """Chroma PersistentClient indexes under store_dir/chroma (experiences, lessons): the ones the service uses,
    so in-process and HTTP runs differ only by the service layer (in-memory ones would hide Chroma's cost)."""
    from app.adapters.chroma_index import ChromaExperienceIndex, make_client
    from app.adapters.chroma_lessons import ChromaLessonIndex

    client = make_client(path=store_dir / "chroma")
    name, dim = embedder.model_name, embedder.dimension
    return (
        ChromaExperienceIndex(client, model_name=name, dimension=dim),
        ChromaLessonIndex(client, model_name=name, dimension=dim),
    )


def build_agent(
    embedder: Embedder,
    indexes: tuple[ExperienceIndex, LessonIndex],
    llm: ChatModel | None,
    builtin_params: Mapping[str, float] | None = None,
) -> BenchAgent:
    """The agent the embedded service builds (app.bootstrap.build_agent) over these indexes; `builtin_params`
    overrides the built-in policy's weights and thresholds (tuning)."""
    from app.core.builtin_policy import BuiltinParams, BuiltinPolicy
    from app.core.corrector import ExperienceCorrector
    from app.core.landmarks import LandmarkMatcher
    from app.core.retrieval import ExperienceRetriever
    from app.core.scene import SceneDescriber

    types = builtin_param_types()
    params = BuiltinParams(**{k: types[k](v) for k, v in builtin_params.items()}) if builtin_params else None
    builtin = BuiltinPolicy(embedder, params)
    policies: dict[str, Policy] = {"builtin": builtin}
    if llm is not None:
        from app.core.decider import MultiStepDecider
        from app.core.prompting import PromptGenerator

        policies["llm"] = MultiStepDecider(llm, PromptGenerator(), advisor=builtin)
    return BenchAgent(
        retriever=ExperienceRetriever(embedder, *indexes),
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

    async def load(self, experiences: list[Experience]) -> int:
        """Index experiences (and their lessons) in batches, off the loop; then copy the option judgments into the
        process, as the service does when it opens a store (app.bootstrap.warm_in_background), here before the
        first episode."""
        for start in range(0, len(experiences), LOAD_BATCH):
            await asyncio.to_thread(self.agent.retriever.add, experiences[start : start + LOAD_BATCH])
        warm = getattr(self.agent.retriever.lessons, "warm", None)
        if warm is not None:
            await asyncio.to_thread(warm, "option")
        return len(experiences)

    async def created(self) -> list[Experience]:
        return list(self.agent.created)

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
        exclude = exclusion_for(cfg.protocol, episode)
        probe = _Probe(evaluator=cfg.evaluator)
        if exclude is not None:
            probe.leaks = lambda origin: is_leak(cfg.protocol, episode, origin)
        _PROBE.set(probe)
        # The protocol is the session's own exclusion: retrieval drops what it forbids before the top-N cut.
        runner = EpisodeRunner(
            self.world, self.agent, cfg.agent_config(exclude), look_past_stop=cfg.look_past_stop
        )
        started_at = time.time()
        t0 = time.perf_counter()
        report = await runner.run_episode(episode)
        wall = (time.perf_counter() - t0) * 1000.0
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
            reflection_usage=probe.reflection_usage,
            wall_ms=wall,
            step_timings=probe.steps,
            started_at=started_at,
            ended_at=time.time(),
        )
