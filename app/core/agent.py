"""NavigationAgent: the episode loop. start → landmarks + retrieval; step → decision into the map;
evaluate and reflect → metrics and a new experience."""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Mapping

from pydantic import BaseModel

from app.core.admission import provenance_of
from app.core.corrector import ExperienceCorrector
from app.core.decision import Decision, TokenUsage
from app.core.episode import (
    AgentConfig,
    CandidateRecord,
    EpisodeState,
    ReflectionInput,
    RetrievedExperience,
    StepRecord,
)
from app.core.experience import Experience
from app.core.instruction import split_instruction
from app.core.judging import judge_steps, lessons_from_feedback
from app.core.landmarks import LandmarkMatcher
from app.core.metrics import OutcomeEvaluator
from app.core.navgraph import NavigationGraph
from app.core.observation import Observation
from app.core.perception import candidate_lines
from app.core.policy import DecisionContext, LessonContext, Policy
from app.core.ports import UsageSink
from app.core.retrieval import ExperienceRetriever, SessionOptionJudgments, SessionStopStates
from app.core.scene import SceneDescriber
from app.core.topological_map import VerbalTopologicalMap

log = logging.getLogger(__name__)
# Lessons retrieved per sub-instruction (the built-in policy weighs the best of them by how alike they read).
LESSON_SHOTS = 48


class EpisodeStopped(Exception):
    """A step was sent for an episode that has already stopped."""


class StepOutOfOrder(ValueError):
    """A step index that is not the next one."""


class InvalidDecision(ValueError):
    """A policy chose an action that names no listed candidate."""


class StepTiming(BaseModel):
    total_ms: float
    llm_ms: float
    retrieval_ms: float


class StepResult(BaseModel):
    decision: Decision
    done: bool
    state: EpisodeState
    timing: StepTiming


class NavigationAgent:
    """Runs SE-VLN episodes against a retriever, a set of policies and a corrector."""

    def __init__(
        self,
        *,
        retriever: ExperienceRetriever,
        policies: Mapping[str, Policy],
        landmarks: LandmarkMatcher | None = None,
        corrector: ExperienceCorrector | None = None,
        describer: SceneDescriber | None = None,
        landmark_llm: object | None = None,
    ) -> None:
        self.retriever = retriever
        self.policies = dict(policies)
        self.landmarks = landmarks or LandmarkMatcher()
        self.corrector = corrector or ExperienceCorrector()
        self.describer = describer or SceneDescriber()
        self.landmark_llm = landmark_llm
        # Called with (call, usage) after every LLM call: call is decide, landmarks, describe or reflect.
        self.usage_listeners: list[UsageSink] = []

    def _report_usage(self, call: str, usage: TokenUsage) -> None:
        if usage.calls:
            for listener in self.usage_listeners:
                listener(call, usage)

    async def extract_landmarks(self, instruction: str) -> list[str]:
        """L = F(I): the LLM extractor when configured (constrained to V_landmark), else the matcher."""
        if self.landmark_llm is not None:
            counted = getattr(self.landmark_llm, "extract_counted", None)
            if counted is not None:
                found, usage = await counted(instruction)
                self._report_usage("landmarks", usage)
            else:
                found = await self.landmark_llm.extract(instruction)  # type: ignore[attr-defined]
            if found:
                return list(found)
        return self.landmarks.extract(instruction)

    async def start(
        self,
        instruction: str,
        config: AgentConfig | None = None,
        *,
        retriever: ExperienceRetriever | None = None,
    ) -> EpisodeState:
        """Begin an episode: extract landmarks, retrieve N experiences (zero-shot if the index fails) from
        `retriever` (a fleet's; default: the agent's own)."""
        config = config or AgentConfig()
        retriever = retriever or self.retriever
        if not instruction.strip():
            raise ValueError("the instruction is empty")
        if config.policy not in self.policies:
            raise ValueError(f"policy '{config.policy}' is not available on this server")
        landmarks = await self.extract_landmarks(instruction)
        t0 = time.perf_counter()
        note = None
        try:
            hits = await retriever.retrieve(landmarks, instruction, config.shots, config.exclude)
        except Exception as exc:  # noqa: BLE001 - any index failure degrades to zero-shot, and says so
            hits = []
            note = f"experience retrieval failed ({type(exc).__name__}: {exc}); running zero-shot"
        retrieval_ms = (time.perf_counter() - t0) * 1000.0
        return EpisodeState(
            instruction=instruction,
            config=config,
            landmarks=landmarks,
            experiences=[RetrievedExperience(experience=e, similarity=s) for e, s in hits],
            map=VerbalTopologicalMap().to_json(),
            retrieval_ms=retrieval_ms,
            retrieval_note=note,
        )

    async def lessons_for(
        self, state: EpisodeState, retriever: ExperienceRetriever | None = None
    ) -> LessonContext:
        """Lessons for each sub-instruction of the episode's instruction and for its final target (none when the
        session asked for no experience, or when the lesson index fails: the step then decides without)."""
        retriever = retriever or self.retriever
        if state.config.shots == 0 or retriever.lessons is None:
            return LessonContext()
        subs = split_instruction(state.instruction)
        exclude = state.config.exclude

        def find() -> LessonContext:
            move = retriever.lessons_for([s.text for s in subs], "move", LESSON_SHOTS, exclude)
            stop = retriever.lessons_for([subs[-1].target_text], "stop", LESSON_SHOTS, exclude)[0]
            return LessonContext(
                move=move,
                stop=stop,
                options=SessionOptionJudgments(retriever, exclude),
                stop_states=SessionStopStates(retriever, exclude),
            )

        try:
            return await asyncio.to_thread(find)
        except Exception:  # noqa: BLE001 - a lesson index that cannot answer must not stop the robot
            log.warning("lesson retrieval failed; deciding without lessons", exc_info=True)
            return LessonContext()

    async def step(
        self,
        state: EpisodeState,
        observation: Observation,
        step_index: int | None = None,
        *,
        retriever: ExperienceRetriever | None = None,
        lessons: LessonContext | None = None,
    ) -> StepResult:
        """Decide one step (lessons from `retriever`, a fleet's; default the agent's own, unless the caller
        fetched the session's `lessons` at its start); the state passed in is not modified (a new one is
        returned)."""
        t0 = time.perf_counter()
        if state.status != "active":
            raise EpisodeStopped("the episode has stopped; no further steps are accepted")
        expected = len(state.steps)
        if step_index is not None and step_index != expected:
            raise StepOutOfOrder(f"step_index {step_index} is not the next step ({expected})")
        state = state.model_copy(deep=True)
        vmap = VerbalTopologicalMap.from_json(state.map)
        description, describe_usage = await self.describer.describe_counted(observation)
        self._report_usage("describe", describe_usage)
        vmap.observe(observation, description)
        if lessons is None:
            lessons = await self.lessons_for(state, retriever)
        ctx = DecisionContext(
            step_index=expected,
            instruction=state.instruction,
            landmarks=state.landmarks,
            observation=observation,
            map=vmap,
            experiences=[(r.experience, r.similarity) for r in state.experiences],
            cot=state.config.cot,
            max_steps=state.config.max_steps,
            policy_state=state.policy_state,
            lessons=lessons,
        )
        decision = await self.policies[state.config.policy].decide(ctx)
        self._report_usage("decide", decision.usage)
        if describe_usage.calls:  # the step's usage: its scene description and its decision
            decision = decision.model_copy(update={"usage": describe_usage + decision.usage})
        if (
            decision.action.type == "move"
            and observation.candidate(str(decision.action.viewpoint_id)) is None
        ):
            raise InvalidDecision(
                f"the policy chose {decision.action.viewpoint_id}, which is not a listed candidate"
            )
        vmap.record(decision)
        lines = candidate_lines(observation)
        state.steps.append(
            StepRecord(
                step_index=expected,
                viewpoint_id=observation.viewpoint_id,
                description=description,
                candidates=[
                    CandidateRecord(viewpoint_id=ln.viewpoint_id, direction=ln.direction, text=ln.text)
                    for ln in lines
                ],
                decision=decision,
            )
        )
        state.map = vmap.to_json()
        state.policy_state = ctx.policy_state
        done = decision.action.type == "stop" or expected + 1 >= state.config.max_steps
        if done:
            state.status = "stopped"
        timing = StepTiming(
            total_ms=(time.perf_counter() - t0) * 1000.0,
            llm_ms=decision.llm_ms,
            retrieval_ms=state.retrieval_ms if expected == 0 else 0.0,
        )
        return StepResult(decision=decision, done=done, state=state, timing=timing)

    @staticmethod
    def evaluate(state: EpisodeState, graph: NavigationGraph, reference_path: list[str]) -> dict[str, float]:
        """Metrics of the trajectory against the reference path on the environment graph."""
        return OutcomeEvaluator(graph).evaluate(state.trajectory(), reference_path).as_dict()

    async def reflect(self, inputs: ReflectionInput) -> Experience | None:
        """The reflection module: evaluate, find the first wrong decision and correct it (the paper's
        experience), and judge every step it can for the lessons that carry over to other paths and buildings."""
        state = inputs.state
        if not state.config.reflection or not state.steps:
            return None
        metrics = inputs.metrics
        if inputs.scored:
            assert inputs.graph is not None and inputs.reference_path is not None
            metrics = metrics or self.evaluate(state, inputs.graph, inputs.reference_path)
        exp = await self._correct(inputs, metrics)
        if exp is None:
            return None
        if inputs.scored:
            assert inputs.graph is not None and inputs.reference_path is not None
            exp.lessons = judge_steps(state, inputs.graph, inputs.reference_path)
        elif inputs.feedback is not None:
            exp.lessons = lessons_from_feedback(state, inputs.feedback)
        if inputs.path_id is not None:
            exp.metadata["path_id"] = inputs.path_id
        exp.metadata["provenance"] = provenance_of(inputs).model_dump()
        return exp

    async def _correct(
        self, inputs: ReflectionInput, metrics: Mapping[str, float] | None
    ) -> Experience | None:
        """The experience with its corrected decision: by the LLM (S_ref) for LLM episodes, else against the
        reference path, else from a person's feedback, else the metrics alone."""
        state = inputs.state
        graph, reference_path = inputs.graph, inputs.reference_path
        sid, env = inputs.session_id, inputs.environment_id
        if self.corrector.llm is not None and state.config.policy == "llm":
            exp = await self.corrector.with_llm(
                state,
                metrics=metrics,
                feedback=inputs.feedback,
                session_id=sid,
                environment_id=env,
                usage_sink=lambda usage: self._report_usage("reflect", usage),
            )
            if exp is not None:
                return exp
        if graph is not None and reference_path:
            return self.corrector.from_ground_truth(
                state,
                graph=graph,
                reference_path=reference_path,
                metrics=metrics,
                session_id=sid,
                environment_id=env,
            )
        if inputs.feedback is not None:
            return self.corrector.from_feedback(
                state, feedback=inputs.feedback, session_id=sid, environment_id=env
            )
        if metrics:
            return self.corrector.build_experience(
                state,
                session_id=sid,
                environment_id=env,
                revised=None,
                outcome=metrics,
                method="metrics_only",
            )
        return None
