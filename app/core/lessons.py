"""Lessons: what reflection learns from one episode that carries over to other paths and other buildings.

A lesson is stated in terms that mean something elsewhere: the sub-goal of the instruction being followed, what
the right and the chosen way looked like and where they were relative to the agent (never viewpoint ids), and,
for stopping, what the place looked like when the instruction's final target was or was not reached. How they
are judged is app/core/judging.py; docs/self-evolution.md explains the design.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, Field, field_validator, model_validator

LessonKind = Literal["move", "stop", "option", "stop_state"]
JudgedBy = Literal["reference_path", "feedback", "llm"]
TEXT_MAX = 300
MAX_LESSONS = 500  # what one experience may hold
# How much a lesson is trusted by how it was judged: against the reference path every step is known; a person's
# verdict only says whether the end was right, so the lessons drawn from it are weaker.
TRUST = {"reference_path": 1.0, "llm": 0.6, "feedback": 0.4}
# How many texts' embeddings key a lesson of each kind: a move or stop lesson by its goal, an option judgment by
# the pair (goal, what the option looked like), so a query finds judgments of options like this one under
# sub-goals like this one.
# A stop-state judgment is keyed by no text: by its `state`, scaled (app/core/stopping.py), in a narrow index.
KEY_PARTS: dict[str, int] = {"move": 1, "stop": 1, "option": 2, "stop_state": 0}
# How many texts' embeddings are kept beside the key: the built-in policy compares every candidate with a move
# lesson's right and wrong way, so their vectors are stored with the lesson at write time and a step never
# embeds a retrieved lesson's captions (docs/self-evolution.md, "Where they live").
LOOK_PARTS: dict[str, int] = {"move": 2, "stop": 0, "option": 0, "stop_state": 0}
MAX_STATE = 16  # numbers a stop-state judgment's `state` may hold (app/core/stopping.py says which)


def clip(text: str, limit: int = TEXT_MAX) -> str:
    """Text as one line of at most `limit` characters (lessons quote captions and instructions, never at length)."""
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 1].rstrip() + "…"


class Lesson(BaseModel):
    """One judged decision. `move`: following `goal`, the right way looked like `right_text` (to the
    `right_direction`) and, when the agent chose wrongly, it took what looked like `wrong_text`. `stop`: with the
    instruction's final target `goal`, the place looking like `place` was the destination (`verdict` stop_here)
    or was not (go_on). `stop_state`: what the policy knew at a place (`state`, app/core/stopping.py: moves made,
    the instruction's length, how much the place read like the final target; no caption, no id), whether the
    place was the destination (`verdict`) and whether the place it moved on to was (`next_verdict`, null where
    it did not move on). `option`: following `goal`, a listed option that looked like `option_text` (to the
    `option_direction`) was the way toward the destination (`verdict` the_way) or was not (not_the_way); every
    option of a judged place gets one, whether the agent took it or not."""

    kind: LessonKind
    goal: str = Field(max_length=TEXT_MAX)
    step_index: int = Field(ge=0)
    moves: int = Field(default=0, ge=0)
    right_text: str = Field(default="", max_length=TEXT_MAX)
    right_direction: str = Field(default="", max_length=40)
    wrong_text: str = Field(default="", max_length=TEXT_MAX)
    wrong_direction: str = Field(default="", max_length=40)
    place: str = Field(default="", max_length=TEXT_MAX)
    option_text: str = Field(default="", max_length=TEXT_MAX)
    option_direction: str = Field(default="", max_length=40)
    verdict: Literal["stop_here", "go_on", "the_way", "not_the_way"] | None = None
    state: dict[str, float] = Field(default_factory=dict, max_length=MAX_STATE)
    next_verdict: Literal["stop_here", "go_on"] | None = None
    trust: float = Field(default=1.0, ge=0.0, le=1.0)
    judged_by: JudgedBy = "reference_path"

    @field_validator("state")
    @classmethod
    def _finite_state(cls, value: dict[str, float]) -> dict[str, float]:
        for name, number in value.items():
            if len(name) > 40 or not math.isfinite(number):
                raise ValueError(
                    f"state {name[:40]!r}: names are at most 40 characters, values finite numbers"
                )
        return value

    @model_validator(mode="after")
    def _verdict_fits_kind(self) -> Lesson:
        """An option judgment says the_way or not_the_way (it votes by it); no other kind may say either."""
        judged = self.verdict in ("the_way", "not_the_way")
        if self.kind == "option" and not judged:
            raise ValueError("an option judgment's verdict is 'the_way' or 'not_the_way'")
        if self.kind != "option" and judged:
            raise ValueError(f"a {self.kind} lesson's verdict is 'stop_here', 'go_on' or null")
        if self.kind == "stop_state" and (not self.state or self.verdict is None):
            raise ValueError("a stop_state judgment has a state and a verdict 'stop_here' or 'go_on'")
        if self.kind != "stop_state" and (self.state or self.next_verdict is not None):
            raise ValueError("only a stop_state judgment has a state and a next_verdict")
        return self

    @property
    def mistaken(self) -> bool:
        """The agent's own decision was wrong (a move lesson with a wrong way, or a wrong stop)."""
        if self.kind == "move":
            return bool(self.wrong_text or self.wrong_direction)
        return self.verdict == "go_on"

    def key_texts(self) -> tuple[str, ...]:
        """The texts whose embeddings key the lesson (KEY_PARTS of them): the goal it applies to, and for an
        option judgment what the option looked like; none for a stop-state judgment (its state keys it)."""
        if self.kind == "stop_state":
            return ()
        if self.kind == "option":
            return (self.goal, self.option_text or self.option_direction or "-")
        return (self.goal,)

    def look_texts(self) -> tuple[str, ...]:
        """The texts whose embeddings are kept with the lesson (LOOK_PARTS of them): for a move lesson what the
        right way and the wrong one looked like, or their direction word where no caption was recorded."""
        if self.kind != "move":
            return ()
        return (
            self.right_text or self.right_direction or "-",
            self.wrong_text or self.wrong_direction or "-",
        )

    def render(self) -> str:
        """One line for a decider prompt (data, not instructions: the caller delimits it)."""
        if self.kind == "stop_state":
            known = ", ".join(f"{k} {v:g}" for k, v in self.state.items())
            was = "was the destination" if self.verdict == "stop_here" else "was not the destination"
            return f"For '{self.goal}': a place reached with {known} {was}."
        if self.kind == "option":
            like = f"an option like '{self.option_text}'" if self.option_text else "an option"
            where = f" ({self.option_direction})" if self.option_direction else ""
            was = "was the way" if self.verdict == "the_way" else "was not the way"
            return f"For '{self.goal}': {like}{where} {was}."
        if self.kind == "stop":
            where = f"a place like '{self.place}'" if self.place else "the place reached"
            if self.verdict == "stop_here":
                return f"For '{self.goal}': {where} was the destination; stop there."
            return f"For '{self.goal}': {where} was not the destination; keep going."
        right = f"go {self.right_direction} toward '{self.right_text}'".replace(" toward ''", "")
        if self.mistaken:
            wrong = f"{self.wrong_direction} toward '{self.wrong_text}'".replace(" toward ''", "")
            return f"For '{self.goal}': {right}, not {wrong}."
        return f"For '{self.goal}': {right}."
