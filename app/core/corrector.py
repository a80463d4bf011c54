"""ExperienceCorrector: find the first unreasonable decision and store the corrected one as new experience.

Three paths: the LLM (S_ref over Ψ(M_t) and E_metric), the algorithmic one for the built-in policy when
ground truth is known, and a feedback-only one (a person's verdict, no ground truth).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

from app.core.decision import Action, TokenUsage
from app.core.episode import EpisodeState, Feedback, StepRecord
from app.core.experience import (
    DecisionRecord,
    Experience,
    RevisedDecision,
    SceneRecord,
    experience_id,
)
from app.core.navgraph import NavigationGraph
from app.core.ports import ChatMessage, ChatModel, LLMError, as_completion
from app.core.prompts import S_REF, describe_outcome, reflection_schema, render_reflection_user
from app.core.topological_map import VerbalTopologicalMap

SUCCESS_DISTANCE = 3.0


def _records(state: EpisodeState) -> tuple[list[SceneRecord], list[DecisionRecord]]:
    scenes = [
        SceneRecord(step_index=s.step_index, viewpoint_id=s.viewpoint_id, description=s.description)
        for s in state.steps
    ]
    decisions = []
    for s in state.steps:
        chosen = _candidate(s, s.decision.action.viewpoint_id)
        decisions.append(
            DecisionRecord(
                step_index=s.step_index,
                viewpoint_id=s.viewpoint_id,
                thinking=s.decision.thinking,
                planning=s.decision.planning,
                action=s.decision.action,
                chosen_text=chosen.text if chosen else "",
                chosen_direction=chosen.direction if chosen else "",
            )
        )
    return scenes, decisions


def _candidate(step: StepRecord, viewpoint_id: str | None):  # noqa: ANN202 - small private helper
    return next((c for c in step.candidates if c.viewpoint_id == viewpoint_id), None)


class ExperienceCorrector:
    """Turns a finished episode into an Experience (with a revised decision when one was wrong)."""

    def __init__(self, llm: ChatModel | None = None, *, max_tokens: int = 400) -> None:
        self.llm = llm
        self.max_tokens = max_tokens

    def build_experience(
        self,
        state: EpisodeState,
        *,
        session_id: str,
        environment_id: str | None,
        revised: RevisedDecision | None,
        outcome: Mapping[str, float] | None,
        method: str,
    ) -> Experience:
        scenes, decisions = _records(state)
        return Experience(
            id=experience_id(session_id, None),
            landmarks=list(state.landmarks),
            instruction=state.instruction,
            scenes=scenes,
            decisions=decisions,
            revised=revised,
            outcome={k: float(v) for k, v in outcome.items()} if outcome else None,
            source_session_id=session_id,
            environment_id=environment_id,
            metadata={"reflection": method},
        )

    # -- algorithmic (ground truth known) ---------------------------------------------------------------
    def first_mistake(self, state: EpisodeState, graph: NavigationGraph, goal: str) -> RevisedDecision | None:
        """The first step that moved away from the goal, stopped ≥ 3 m from it, or walked past it."""
        for step in state.steps:
            here = step.viewpoint_id
            if here not in graph:
                return None
            d_here = graph.distance(here, goal)
            action = step.decision.action
            if action.type == "stop":
                if d_here < SUCCESS_DISTANCE:
                    return None
                return self._toward(step, graph, goal, f"it stopped {d_here:.1f} m from the goal")
            target = str(action.viewpoint_id)
            d_next = graph.distance(target, goal) if target in graph else math.inf
            if d_here < SUCCESS_DISTANCE and d_next >= d_here:
                chosen = _candidate(step, target)
                return RevisedDecision(
                    step_index=step.step_index,
                    thinking="The destination described by the instruction is here; going on walks past it.",
                    planning="Stop at this place: the instruction is complete.",
                    action=Action.stop(),
                    reason=f"it walked past the goal ({d_here:.1f} m away) instead of stopping",
                    wrong_text=chosen.text if chosen else "",
                )
            if d_next >= d_here - 1e-6:
                return self._toward(
                    step, graph, goal, f"it moved away from the goal ({d_here:.1f} m → {d_next:.1f} m)"
                )
        return None

    def _toward(self, step: StepRecord, graph: NavigationGraph, goal: str, reason: str) -> RevisedDecision:
        here = step.viewpoint_id
        listed = {c.viewpoint_id for c in step.candidates}
        best = min(
            (c for c in listed if c in graph), key=lambda c: (graph.distance(c, goal), c), default=None
        )
        chosen = _candidate(step, step.decision.action.viewpoint_id)
        if best is None or graph.distance(best, goal) >= graph.distance(here, goal):
            return RevisedDecision(
                step_index=step.step_index,
                thinking="No listed option brings me closer; this is the place.",
                planning="Stop here.",
                action=Action.stop(),
                reason=reason,
                wrong_text=chosen.text if chosen else "",
            )
        good = _candidate(step, best)
        assert good is not None
        return RevisedDecision(
            step_index=step.step_index,
            thinking=f"The route continues {good.direction}, toward {good.text[:120] or 'the next place'}.",
            planning=f"Move {good.direction} and keep following the instruction from there.",
            action=Action.move(best),
            reason=reason,
            wrong_text=chosen.text if chosen else "",
            correct_text=good.text,
            correct_direction=good.direction,
        )

    def from_ground_truth(
        self,
        state: EpisodeState,
        *,
        graph: NavigationGraph,
        reference_path: list[str],
        metrics: Mapping[str, float] | None,
        session_id: str,
        environment_id: str | None,
    ) -> Experience:
        revised = self.first_mistake(state, graph, reference_path[-1])
        return self.build_experience(
            state,
            session_id=session_id,
            environment_id=environment_id,
            revised=revised,
            outcome=metrics,
            method="ground_truth",
        )

    # -- feedback only ---------------------------------------------------------------------------------
    def from_feedback(
        self,
        state: EpisodeState,
        *,
        feedback: Feedback,
        session_id: str,
        environment_id: str | None,
    ) -> Experience | None:
        """Without ground truth we only know whether the end was right: a failure revises the final stop."""
        if not state.steps:
            return None
        outcome = None if feedback.success is None else {"sr": 1.0 if feedback.success else 0.0}
        revised = None
        last = state.steps[-1]
        if feedback.success is False:
            comment = (feedback.comment or "").strip()
            unvisited = [c for c in last.candidates if c.viewpoint_id not in state.trajectory()]
            reason = "a person reported that the episode failed" + (f": {comment}" if comment else "")
            if last.decision.action.type == "stop" and unvisited:
                nxt = unvisited[0]
                revised = RevisedDecision(
                    step_index=last.step_index,
                    thinking="A person said this is not the destination, so I should not stop here.",
                    planning="Keep exploring the unvisited places nearby for the destination.",
                    action=Action.move(nxt.viewpoint_id),
                    reason=reason,
                    correct_text=nxt.text,
                    correct_direction=nxt.direction,
                )
            else:
                revised = RevisedDecision(
                    step_index=last.step_index,
                    thinking="A person said the episode failed here.",
                    planning="Re-read the instruction before the last move.",
                    action=Action.stop(),
                    reason=reason,
                )
        return self.build_experience(
            state,
            session_id=session_id,
            environment_id=environment_id,
            revised=revised,
            outcome=outcome,
            method="feedback",
        )

    # -- LLM (S_ref) -------------------------------------------------------------------------------------
    async def with_llm(
        self,
        state: EpisodeState,
        *,
        metrics: Mapping[str, float] | None,
        feedback: Feedback | None,
        session_id: str,
        environment_id: str | None,
        usage_sink: Callable[[TokenUsage], None] | None = None,
    ) -> Experience | None:
        """Ask the LLM for the first unreasonable decision; None when it fails or answers nonsense.
        ``usage_sink`` receives what the call cost, whatever the answer was worth."""
        from app.core.decider import parse_json_object

        if self.llm is None or not state.steps:
            return None
        vmap = VerbalTopologicalMap.from_json(state.map)
        actions = ["stop"] + sorted({c.viewpoint_id for s in state.steps for c in s.candidates})
        user = render_reflection_user(
            instruction=state.instruction,
            map_text=vmap.encode(),
            decisions=self._decisions_text(state),
            outcome=describe_outcome(metrics, feedback.model_dump() if feedback else None),
        )
        messages = [ChatMessage("system", S_REF), ChatMessage("user", user)]
        try:
            result = as_completion(
                await self.llm.complete(
                    messages,
                    json_schema=reflection_schema(len(state.steps), actions),
                    max_tokens=self.max_tokens,
                )
            )
            if usage_sink is not None:
                usage_sink(result.usage)
            answer: dict[str, Any] = parse_json_object(result.text)
            index = int(answer["step_index"])
            if not 0 <= index < len(state.steps):
                return None
            step = state.steps[index]
            raw_action = str(answer["action"]).strip()
        except (LLMError, ValueError, KeyError, IndexError, TypeError):
            return None
        if raw_action.lower() == "stop":
            action = Action.stop()
        elif _candidate(step, raw_action) is not None:
            action = Action.move(raw_action)
        else:
            return None
        good = _candidate(step, action.viewpoint_id)
        chosen = _candidate(step, step.decision.action.viewpoint_id)
        revised = RevisedDecision(
            step_index=step.step_index,
            thinking=str(answer.get("thinking", "")),
            planning=str(answer.get("planning", "")),
            action=action,
            reason=str(answer.get("reason", "")),
            wrong_text=chosen.text if chosen else "",
            correct_text=good.text if good else "",
            correct_direction=good.direction if good else "",
        )
        outcome = metrics or (
            {"sr": 1.0 if feedback.success else 0.0} if feedback and feedback.success is not None else None
        )
        return self.build_experience(
            state,
            session_id=session_id,
            environment_id=environment_id,
            revised=revised,
            outcome=outcome,
            method="llm",
        )

    @staticmethod
    def _decisions_text(state: EpisodeState) -> str:
        blocks = []
        for s in state.steps:
            opts = "; ".join(f"{c.viewpoint_id} ({c.direction}: {c.text[:80]})" for c in s.candidates)
            act = s.decision.action
            blocks.append(
                f"Step {s.step_index} at {s.viewpoint_id}\n  thinking: {s.decision.thinking[:300]}\n"
                f"  planning: {s.decision.planning[:200]}\n  options: stop; {opts}\n"
                f"  action: {'stop' if act.type == 'stop' else act.viewpoint_id}"
            )
        return "\n".join(blocks)
