"""An experience e = <L, D, <T,P,A>, <T',P',A'>> with provenance, and Template(e) for few-shot text."""

from __future__ import annotations

import hashlib
from datetime import UTC, datetime
from typing import Any, Literal

from pydantic import BaseModel, Field

from app.core.decision import Action
from app.core.lessons import MAX_LESSONS, Lesson

ExperienceStatus = Literal["active", "quarantined", "archived"]


def _now() -> datetime:
    return datetime.now(UTC)


class SceneRecord(BaseModel):
    """The description D of one visited place, in visit order."""

    step_index: int
    viewpoint_id: str
    description: str


class DecisionRecord(BaseModel):
    """A decision as taken during the episode."""

    step_index: int
    viewpoint_id: str
    thinking: str
    planning: str
    action: Action
    # Text of the candidate that was chosen (empty for stop); lets the built-in policy match similar choices.
    chosen_text: str = ""
    chosen_direction: str = ""


class RevisedDecision(BaseModel):
    """The corrected decision <T', P', A'> at the first unreasonable step."""

    step_index: int
    thinking: str
    planning: str
    action: Action
    # What was wrong with the original decision, in a sentence.
    reason: str = ""
    # Texts of the wrongly chosen and the correct candidate at that step (for the built-in policy's votes).
    wrong_text: str = ""
    correct_text: str = ""
    correct_direction: str = ""
    # Sub-instruction that was being followed at that step, when known.
    sub_instruction: str = ""


class Experience(BaseModel):
    """One entry of the experience repository E_DB."""

    id: str
    landmarks: list[str]
    instruction: str
    scenes: list[SceneRecord] = Field(default_factory=list)
    decisions: list[DecisionRecord] = Field(default_factory=list)
    revised: RevisedDecision | None = None
    outcome: dict[str, float] | None = None
    # What reflection judged that carries over to other paths and buildings (app/core/lessons.py).
    lessons: list[Lesson] = Field(default_factory=list, max_length=MAX_LESSONS)
    source_session_id: str | None = None
    environment_id: str | None = None
    status: ExperienceStatus = "active"
    version: int = 1
    created_at: datetime = Field(default_factory=_now)
    updated_at: datetime = Field(default_factory=_now)
    metadata: dict[str, Any] = Field(default_factory=dict)

    def key_text(self) -> str:
        """The text whose embedding keys this experience: its landmarks joined (l_1 ‖ … ‖ l_m)."""
        return landmark_query_text(self.landmarks, self.instruction)

    def retrieval_view(self, scene_chars: int = 300) -> Experience:
        """What a retrieving episode uses, compact enough to keep in the vector index and in the episode's state:
        each scene's first line, the decisions without their reasoning text, no lessons (indexed on their own).
        SQL keeps the whole record; a vector store's write cost grows with the size of what it holds."""
        return self.model_copy(
            update={
                "scenes": [
                    sc.model_copy(
                        update={"description": sc.description.strip().split("\n", 1)[0][:scene_chars]}
                    )
                    for sc in self.scenes
                ],
                "decisions": [d.model_copy(update={"thinking": "", "planning": ""}) for d in self.decisions],
                "lessons": [],
            }
        )


def landmark_query_text(landmarks: list[str], instruction: str) -> str:
    """q-text for SBERT: the landmarks in instruction order, or the instruction itself when none were found."""
    return ", ".join(landmarks) if landmarks else instruction.strip().lower()


def experience_id(source_session_id: str, step_index: int | None) -> str:
    """Deterministic id, so a re-run reflection job upserts instead of duplicating."""
    digest = hashlib.sha256(f"{source_session_id}:{step_index}".encode()).hexdigest()[:24]
    return f"exp_{digest}"


def render_experience(exp: Experience, similarity: float | None = None) -> str:
    """Template(e): one few-shot block that tells the decider what went wrong before and what was right."""
    lines = [f"Past instruction: {exp.instruction.strip()}"]
    if exp.landmarks:
        lines.append(f"Landmarks: {', '.join(exp.landmarks)}")
    if similarity is not None:
        lines.append(f"Similarity to the current task: {similarity:.2f}")
    if exp.outcome:
        shown = ", ".join(f"{k}={v:.2f}" for k, v in exp.outcome.items() if k in ("ne", "sr", "spl", "osr"))
        lines.append(f"Outcome: {shown}")
    rev = exp.revised
    if rev is None:
        lines.append("Every decision of that episode was judged reasonable.")
        return "\n".join(lines)
    original = next((d for d in exp.decisions if d.step_index == rev.step_index), None)
    if original is not None:
        lines.append(
            f"At step {rev.step_index} the agent chose: {_describe(original.action, original.chosen_text)}"
        )
    if rev.reason:
        lines.append(f"Why that was wrong: {rev.reason}")
    lines.append(f"Corrected thinking: {rev.thinking}")
    lines.append(f"Corrected planning: {rev.planning}")
    lines.append(f"Corrected action: {_describe(rev.action, rev.correct_text)}")
    return "\n".join(lines)


def _describe(action: Action, text: str) -> str:
    if action.type == "stop":
        return "stop"
    return f"move to {action.viewpoint_id}" + (f" ({text})" if text else "")
