"""Small factories for the core models, so a test states only what matters to it.

Every factory returns a valid object from its defaults alone, and any field can be overridden by keyword.
Actions follow one rule everywhere: pass a viewpoint id to move there, an `Action`, or None to stop.
Import as `from tests import factories as make` from any folder of the suite.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from app.core.decision import Action, Decision
from app.core.episode import AgentConfig, CandidateRecord, EpisodeState, StepRecord
from app.core.experience import DecisionRecord, Experience, RevisedDecision, SceneRecord
from app.core.observation import Candidate, Observation, SeenObject, View

ActionLike = Action | str | None


def action(target: ActionLike = None) -> Action:
    """A viewpoint id moves there, None stops, an Action is kept."""
    if isinstance(target, Action):
        return target
    return Action.stop() if target is None else Action.move(target)


# -- what the robot reports ----------------------------------------------------------------------------------


def candidate(viewpoint_id: str = "vp1", heading: float = 0.0, **overrides: Any) -> Candidate:
    """A navigable neighbour straight ahead (no distance, caption or image unless given)."""
    return Candidate(viewpoint_id=viewpoint_id, heading=heading, **overrides)


def view(heading: float = 0.0, text: str | None = "a hallway", **overrides: Any) -> View:
    """One captioned view of the panorama."""
    return View(heading=heading, text=text, **overrides)


def seen_object(name: str = "sofa", **overrides: Any) -> SeenObject:
    return SeenObject(name=name, **overrides)


def observation(
    viewpoint_id: str = "vp0",
    *,
    heading: float = 0.0,
    candidates: Sequence[Candidate] = (),
    views: Sequence[View] = (),
    objects: Sequence[SeenObject] = (),
    **overrides: Any,
) -> Observation:
    """An observation at `viewpoint_id`: no description, views, objects or candidates unless given."""
    return Observation(
        viewpoint_id=viewpoint_id,
        heading=heading,
        candidates=list(candidates),
        views=list(views),
        objects=list(objects),
        **overrides,
    )


# -- decisions -------------------------------------------------------------------------------------------------


def decision(
    step_index: int = 0, viewpoint_id: str = "vp0", target: ActionLike = None, **overrides: Any
) -> Decision:
    """The decision <T, P, A> taken at `viewpoint_id` (a stop unless `target` says where to move)."""
    fields: dict[str, Any] = {
        "thinking": f"thinking {step_index}",
        "planning": f"planning {step_index}",
        **overrides,
    }
    return Decision(step_index=step_index, viewpoint_id=viewpoint_id, action=action(target), **fields)


def decision_record(
    step_index: int = 0, viewpoint_id: str = "vp0", target: ActionLike = None, **overrides: Any
) -> DecisionRecord:
    """A decision as an experience stores it (`chosen_text` empty unless given)."""
    fields: dict[str, Any] = {"thinking": "t", "planning": "p", **overrides}
    return DecisionRecord(step_index=step_index, viewpoint_id=viewpoint_id, action=action(target), **fields)


def revised_decision(step_index: int = 0, target: ActionLike = None, **overrides: Any) -> RevisedDecision:
    """The corrected decision <T', P', A'> at `step_index` (a stop unless `target` says where to move)."""
    fields: dict[str, Any] = {
        "thinking": "The route went another way.",
        "planning": "Take the other option.",
        **overrides,
    }
    return RevisedDecision(step_index=step_index, action=action(target), **fields)


def scene(step_index: int = 0, viewpoint_id: str = "vp0", description: str = "a hallway") -> SceneRecord:
    return SceneRecord(step_index=step_index, viewpoint_id=viewpoint_id, description=description)


def experience(
    id: str = "exp_1",
    landmarks: Sequence[str] = ("kitchen",),
    instruction: str | None = None,
    *,
    scenes: Sequence[SceneRecord] = (),
    decisions: Sequence[DecisionRecord] = (),
    revised: RevisedDecision | None = None,
    outcome: dict[str, float] | None = None,
    **overrides: Any,
) -> Experience:
    """An active experience; the instruction defaults to 'Go to the <first landmark>.'."""
    if instruction is None:
        instruction = f"Go to the {landmarks[0]}." if landmarks else "Walk forward."
    return Experience(
        id=id,
        landmarks=list(landmarks),
        instruction=instruction,
        scenes=list(scenes),
        decisions=list(decisions),
        revised=revised,
        outcome=outcome,
        **overrides,
    )


# -- episode state ---------------------------------------------------------------------------------------------


def candidate_record(viewpoint_id: str = "vp1", text: str = "", direction: str = "front") -> CandidateRecord:
    return CandidateRecord(viewpoint_id=viewpoint_id, direction=direction, text=text)


def step(
    step_index: int = 0,
    viewpoint_id: str = "vp0",
    target: ActionLike = None,
    *,
    description: str | None = None,
    candidates: Sequence[CandidateRecord] | None = None,
    **decision_overrides: Any,
) -> StepRecord:
    """One step of an episode: what was seen at `viewpoint_id` and the decision taken there. Without
    `candidates`, the only one offered is the move's target (none for a stop), as the agent would have it."""
    dec = decision(step_index, viewpoint_id, target, **decision_overrides)
    if candidates is None:
        moved_to = dec.action.viewpoint_id
        candidates = [candidate_record(moved_to)] if moved_to is not None else []
    return StepRecord(
        step_index=step_index,
        viewpoint_id=viewpoint_id,
        description=description if description is not None else f"the place {viewpoint_id}",
        candidates=list(candidates),
        decision=dec,
    )


def episode_state(
    instruction: str = "Walk to the kitchen.",
    *,
    steps: Sequence[StepRecord] = (),
    landmarks: Sequence[str] = (),
    config: AgentConfig | None = None,
    **overrides: Any,
) -> EpisodeState:
    """An episode with the given steps (none by default) and the default AgentConfig; like the agent leaves
    it, it is "stopped" when its last step was a stop and "active" otherwise."""
    steps = list(steps)
    stopped = bool(steps) and steps[-1].decision.action.type == "stop"
    fields: dict[str, Any] = {"status": "stopped" if stopped else "active", **overrides}
    return EpisodeState(
        instruction=instruction,
        steps=steps,
        landmarks=list(landmarks),
        config=config or AgentConfig(),
        **fields,
    )
